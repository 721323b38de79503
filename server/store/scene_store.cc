// The facade: opening the store, and every call the server makes, each handed to the part
// that owns what it reads or changes.
#include "store/scene_store.h"

#include <unistd.h>

#include <cstdio>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "store/load_budget.h"
#include "store/scene_catalog.h"
#include "store/scene_commit.h"
#include "store/scene_load.h"
#include "store/store_context.h"
#include "store/store_poll.h"

namespace srdh::service {
namespace fs = std::filesystem;

LoadCancel StoreContext::CancelOf(const LoadCancel& cancelled) const {
  return [this, cancelled] { return stopping.load() || (cancelled && cancelled()); };
}

LoadLimits StoreContext::LoadLimitsFor(uint64_t reserved, const LoadCancel& cancelled, uint64_t upload_bytes) const {
  LoadLimits l;
  l.max_load_bytes = reserved;
  l.max_triangles = limits.TriangleAllowance(upload_bytes);
  if (l.max_triangles < limits.max_triangles)
    l.triangle_limit_flag = absl::StrCat("what ", upload_bytes, " bytes uploaded may expand to (--max-triangles-per-byte ", limits.max_triangles_per_byte,
                                         ", at least ", ServerLimits::kMinTriangleAllowance, ")");
  l.max_node_visits = limits.max_node_instances;
  l.max_texture_texels = limits.max_texture_texels;
  l.cancelled = CancelOf(cancelled);
  return l;
}

std::shared_ptr<SceneEntry> StoreContext::NewEntry(const std::string& id, const std::string& name, SceneContent content) const {
  return std::make_shared<SceneEntry>(id, name, layout.Scene(id), std::move(content), options.replica, limits.ray_set_cap);
}

SceneStore::SceneStore(std::string data_dir, ServerLimits limits, StoreOptions options)
    : ctx_(std::make_unique<StoreContext>(std::move(data_dir), limits, std::move(options))),
      catalog_(std::make_unique<SceneCatalog>()),
      budget_(std::make_unique<LoadBudget>(limits.memory_budget_bytes, [c = catalog_.get()] { return c->MemoryInUse(); })),
      loader_(std::make_unique<SceneLoader>(*ctx_, *catalog_, *budget_)),
      writer_(std::make_unique<SceneWriter>(*ctx_, *catalog_, *budget_, *loader_)),
      poller_(std::make_unique<StorePoller>(*ctx_, *catalog_, *loader_)) {}

SceneStore::~SceneStore() = default;

const std::string& SceneStore::replica() const { return ctx_->options.replica; }
const StoreLayout& SceneStore::layout() const { return ctx_->layout; }
const ServerLimits& SceneStore::limits() const { return ctx_->limits; }
uint64_t SceneStore::Loads() const { return catalog_->Loads(); }
uint64_t SceneStore::Evictions() const { return catalog_->Evictions(); }
uint64_t SceneStore::MemoryInUse() const { return catalog_->MemoryInUse(); }
uint64_t SceneStore::Reserved() const { return budget_->Reserved(); }
void SceneStore::CancelLoads() { ctx_->stopping = true; }
size_t SceneStore::Stored() const { return catalog_->Stored(); }
std::vector<SceneStore::Listed> SceneStore::Catalog() const { return catalog_->Listing(); }
std::shared_ptr<SceneEntry> SceneStore::Find(const std::string& id) const { return catalog_->Find(id); }
bool SceneStore::Has(const std::string& id) const { return catalog_->Has(id); }
std::vector<std::shared_ptr<SceneEntry>> SceneStore::List() const { return catalog_->List(); }

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::Get(const std::string& id, const LoadCancel& cancelled) { return loader_->Get(id, cancelled); }
absl::StatusOr<uint64_t> SceneStore::LoadStoredTree(SceneEntry& entry) { return loader_->LoadStoredTree(entry); }
PollResult SceneStore::Poll() { return poller_->Poll(); }
absl::StatusOr<std::unique_ptr<PendingUpload>> SceneStore::StartUpload() { return writer_->StartUpload(); }
absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::Commit(std::unique_ptr<PendingUpload> upload, bool* already_stored,
                                                                const LoadCancel& cancelled) {
  return writer_->Commit(std::move(upload), already_stored, cancelled);
}
absl::Status SceneStore::Delete(const std::string& id, const LoadCancel& cancelled) { return writer_->Delete(id, cancelled); }
absl::Status SceneStore::SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p) { return writer_->SetDefaultPrecision(entry, p); }

absl::Status SceneStore::TakeReplicaName() {
  const StoreLayout& layout = ctx_->layout;
  const std::string& replica = ctx_->options.replica;
  if (!ValidReplicaName(replica)) return absl::InvalidArgumentError(absl::StrCat("replica name '", replica, "': use 1-64 of A-Z a-z 0-9 . _ -"));
  std::error_code ec;
  fs::create_directories(layout.Scenes(), ec);
  if (ec) return absl::InternalError(absl::StrCat(layout.root(), ": cannot create: ", ec.message()));
  // One running server per replica name in a data directory: two would write the same ray
  // set parts and clean each other's uploads away.
  fs::create_directories(layout.Replicas(), ec);
  absl::StatusOr<std::optional<FileLock>> name = FileLock::TryAcquire(layout.ReplicaLock(replica), absl::StrCat("pid ", ::getpid(), "\n"));
  if (!name.ok()) return name.status();
  if (!*name)
    return absl::FailedPreconditionError(absl::StrCat("replica name '", replica, "' is in use in ", layout.root(),
                                                      " by a running server: give each replica sharing a data directory its own --replica-name"));
  name_lease_.emplace(std::move(**name));
  // Torn uploads from before a crash: this replica's own (other replicas' staging areas are theirs).
  fs::remove_all(layout.StagingOf(replica), ec);
  fs::create_directories(layout.StagingOf(replica), ec);
  if (ec) return absl::InternalError(absl::StrCat(layout.root(), ": cannot create the staging directory: ", ec.message()));
  return absl::OkStatus();
}

std::vector<std::string> SceneStore::ScanStored() {
  const StoreLayout& layout = ctx_->layout;
  std::vector<std::string> ids;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(layout.Scenes(), ec)) {
    if (!e.is_directory()) continue;
    std::string id = e.path().filename().string();
    absl::StatusOr<Manifest> manifest = IsSceneIdName(id) ? ReadManifest(layout.Scene(id), id)
                                                          : absl::DataLossError("not a scene id (64 hex digits)");
    if (!manifest.ok()) {
      std::fprintf(stderr, "srdh-server: skipping stored scene %s: %s\n", id.c_str(), std::string(manifest.status().message()).c_str());
      continue;
    }
    catalog_->NoteStored(id, manifest->name);
    ids.push_back(id);
  }
  return ids;
}

absl::StatusOr<size_t> SceneStore::Open() {
  if (absl::Status s = TakeReplicaName(); !s.ok()) return s;
  std::vector<std::string> ids = ScanStored();
  size_t loaded = 0;
  if (!ctx_->options.preload) return loaded;
  for (const std::string& id : ids) {
    absl::StatusOr<SceneCatalog::LoadGuard> one_load = catalog_->LockLoad(id, ctx_->CancelOf(nullptr));
    if (!one_load.ok()) break;  // stopping
    absl::StatusOr<std::shared_ptr<SceneEntry>> entry = loader_->LoadLazily(id, /*may_evict=*/false);
    if (entry.ok()) {
      ++loaded;
    } else if (entry.status().code() == absl::StatusCode::kResourceExhausted) {
      std::fprintf(stderr, "srdh-server: stored scene %s not loaded now (it loads on its first query): %s\n", id.c_str(),
                   std::string(entry.status().message()).c_str());
    }
  }
  return loaded;
}

}  // namespace srdh::service
