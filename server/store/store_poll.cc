#include "store/store_poll.h"

#include <cstdio>
#include <filesystem>
#include <set>

namespace srdh::service {
namespace fs = std::filesystem;

PollResult StorePoller::Poll() {
  PollResult r;
  std::set<std::string> on_disk;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(ctx_.layout.Scenes(), ec)) {
    std::string id = e.path().filename().string();
    if (IsSceneIdName(id) && fs::exists(ctx_.layout.Scene(id).Manifest())) on_disk.insert(id);
  }
  if (ec) return r;  // the store is unreachable now: change nothing
  SceneCatalog::Reconciled found = catalog_.Reconcile(on_disk);
  r.removed = std::move(found.removed);
  for (const std::string& id : found.fresh) {
    absl::StatusOr<Manifest> m = ReadManifest(ctx_.layout.Scene(id), id);
    if (!m.ok()) continue;  // an upload being renamed in, or damaged: the next poll sees
    catalog_.NoteStored(id, m->name);
    r.added.push_back(id);
    if (ctx_.options.preload) {  // warm, when it fits beside what is loaded
      if (auto one_load = catalog_.LockLoad(id, ctx_.CancelOf(nullptr)); one_load.ok()) loader_.LoadLazily(id, /*may_evict=*/false).IgnoreError();
    }
  }
  for (const auto& e : found.loaded) Refresh(e, r);
  r.stored.assign(on_disk.begin(), on_disk.end());
  return r;
}

void StorePoller::Refresh(const std::shared_ptr<SceneEntry>& e, PollResult& r) {
  if (e->Deleted()) return;
  if (StampOf(e->paths().Manifest()) != e->ManifestStamp()) {
    // Another replica set a default precision, or deleted the scene and stored the same
    // content again (another generation: what this replica holds of it is stale).
    FileStamp stamp;
    absl::StatusOr<Manifest> m = ReadManifest(e->paths(), e->id(), &stamp);
    if (m.ok() && m->generation != e->generation()) {
      catalog_.DropStale(e);
      r.removed.push_back(e->id());
      r.added.push_back(e->id());
      return;
    }
    if (m.ok()) {
      e->SetManifestStamp(stamp);
      e->SetDefaultPrecisionInMemory(m->precision);
    }
  }
  uint64_t before = e->Snapshot()->version;
  absl::StatusOr<uint64_t> v = loader_.LoadStoredTree(*e);
  if (!v.ok())
    std::fprintf(stderr, "srdh-server: scene %s: stored SRDH tree not loaded: %s\n", e->id().c_str(), std::string(v.status().message()).c_str());
  else if (*v > before)
    r.new_versions.emplace_back(e->id(), *v);
  e->CountOtherParts();
}

}  // namespace srdh::service
