// The catalog: opening the store, finding and loading scenes, evicting, deleting, and a
// scene's default precision. Loading is store/scene_load.cc, uploads store/scene_commit.cc,
// polls store/store_poll.cc.
#include "store/scene_store.h"

#include <malloc.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <filesystem>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/bvh/tree_file.h"
#include "core/rays/ray_io.h"
#include "store/load_budget.h"

namespace srdh::service {
namespace fs = std::filesystem;

uint64_t SceneStore::MemoryInUse() const {
  std::lock_guard<std::mutex> lock(mu_);
  uint64_t total = 0;
  for (const auto& [id, e] : scenes_) total += SnapshotBytes(*e->Snapshot()) + e->LocalRaySetSize() * sizeof(Ray);
  return total;
}

uint64_t SceneStore::Reserved() const {
  std::lock_guard<std::mutex> lock(mu_);
  return reserved_;
}

LoadCancel SceneStore::CancelOf(const LoadCancel& cancelled) const {
  return [this, cancelled] { return stopping_.load() || (cancelled && cancelled()); };
}

LoadLimits SceneStore::LoadLimitsFor(uint64_t reserved, const LoadCancel& cancelled, uint64_t upload_bytes) const {
  LoadLimits l;
  l.max_load_bytes = reserved;
  l.max_triangles = limits_.TriangleAllowance(upload_bytes);
  if (l.max_triangles < limits_.max_triangles)
    l.triangle_limit_flag = absl::StrCat("what ", upload_bytes, " bytes uploaded may expand to (--max-triangles-per-byte ", limits_.max_triangles_per_byte,
                                         ", at least ", ServerLimits::kMinTriangleAllowance, ")");
  l.max_node_visits = limits_.max_node_instances;
  l.max_texture_texels = limits_.max_texture_texels;
  l.cancelled = CancelOf(cancelled);
  return l;
}

std::shared_ptr<SceneEntry> SceneStore::NewEntry(const std::string& id, const std::string& name, SceneContent content) const {
  return std::make_shared<SceneEntry>(id, name, layout_.Scene(id), std::move(content), options_.replica, limits_.ray_set_cap);
}

absl::StatusOr<SceneStore::LoadGuard> SceneStore::LockLoad(const std::string& id, const LoadCancel& cancelled) {
  std::shared_ptr<LoadSlot> slot;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (loading_.size() > 64) std::erase_if(loading_, [](const auto& kv) { return kv.second.expired(); });
    std::weak_ptr<LoadSlot>& w = loading_[id];
    slot = w.lock();
    if (!slot) w = slot = std::make_shared<LoadSlot>();
  }
  LoadCancel stop = CancelOf(cancelled);
  {
    std::unique_lock<std::mutex> lock(slot->mu);
    while (slot->busy) {
      if (stop()) return LoadCancelled(id);
      slot->freed.wait_for(lock, std::chrono::milliseconds(100));
    }
    slot->busy = true;
  }
  return LoadGuard(std::move(slot));
}

absl::StatusOr<size_t> SceneStore::Open() {
  if (!ValidReplicaName(options_.replica))
    return absl::InvalidArgumentError(absl::StrCat("replica name '", options_.replica, "': use 1-64 of A-Z a-z 0-9 . _ -"));
  std::error_code ec;
  fs::create_directories(layout_.Scenes(), ec);
  if (ec) return absl::InternalError(absl::StrCat(layout_.root(), ": cannot create: ", ec.message()));
  // One running server per replica name in a data directory: two would write the same ray
  // set parts and clean each other's uploads away.
  fs::create_directories(layout_.Replicas(), ec);
  absl::StatusOr<std::optional<FileLock>> name = FileLock::TryAcquire(layout_.ReplicaLock(options_.replica), absl::StrCat("pid ", ::getpid(), "\n"));
  if (!name.ok()) return name.status();
  if (!*name)
    return absl::FailedPreconditionError(absl::StrCat("replica name '", options_.replica, "' is in use in ", layout_.root(),
                                                      " by a running server: give each replica sharing a data directory its own --replica-name"));
  name_lease_.emplace(std::move(**name));
  // Torn uploads from before a crash: this replica's own, and those of a server from before
  // replicas (staging/upload-*, staging/deleted-*). Other replicas' staging areas are theirs.
  fs::remove_all(layout_.StagingOf(options_.replica), ec);
  for (const auto& e : fs::directory_iterator(layout_.Staging(), ec)) {
    std::string name = e.path().filename().string();
    if (absl::StartsWith(name, "upload-") || absl::StartsWith(name, "deleted-")) fs::remove_all(e.path(), ec);
  }
  fs::create_directories(layout_.StagingOf(options_.replica), ec);
  if (ec) return absl::InternalError(absl::StrCat(layout_.root(), ": cannot create the staging directory: ", ec.message()));
  std::vector<std::string> ids;
  for (const auto& e : fs::directory_iterator(layout_.Scenes(), ec)) {
    if (!e.is_directory()) continue;
    std::string id = e.path().filename().string();
    absl::StatusOr<Manifest> manifest = IsSceneIdName(id) ? ReadManifest(layout_.Scene(id), id)
                                                          : absl::DataLossError("not a scene id (64 hex digits)");
    if (!manifest.ok()) {
      std::fprintf(stderr, "srdh-server: skipping stored scene %s: %s\n", id.c_str(), std::string(manifest.status().message()).c_str());
      continue;
    }
    std::lock_guard<std::mutex> lock(mu_);
    known_[id] = manifest->name;
    ids.push_back(id);
  }
  size_t loaded = 0;
  if (!options_.preload) return loaded;
  for (const std::string& id : ids) {
    absl::StatusOr<LoadGuard> one_load = LockLoad(id, nullptr);
    if (!one_load.ok()) break;  // stopping
    absl::StatusOr<std::shared_ptr<SceneEntry>> entry = LoadLazily(id, /*may_evict=*/false);
    if (entry.ok()) {
      ++loaded;
    } else if (entry.status().code() == absl::StatusCode::kResourceExhausted) {
      std::fprintf(stderr, "srdh-server: stored scene %s not loaded now (it loads on its first query): %s\n", id.c_str(),
                   std::string(entry.status().message()).c_str());
    }
  }
  return loaded;
}

bool SceneStore::EvictOne(const std::string& keep) {
  std::shared_ptr<SceneEntry> victim;
  // The victim's load lock is held until its ray set part is written: a query that reloads
  // it meanwhile waits, and reads the part with every ray sampled into it.
  LoadGuard slot_held;
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<std::map<std::string, std::shared_ptr<SceneEntry>>::iterator> candidates;
    for (auto it = scenes_.begin(); it != scenes_.end(); ++it) {
      // use_count 1: only this map holds it; a call or a rebuild in flight keeps its scene.
      if (it->first == keep || it->second.use_count() != 1) continue;
      candidates.push_back(it);
    }
    std::sort(candidates.begin(), candidates.end(), [](auto a, auto b) { return a->second->LastUsed() < b->second->LastUsed(); });
    for (auto it : candidates) {
      std::weak_ptr<LoadSlot>& w = loading_[it->first];
      std::shared_ptr<LoadSlot> s = w.lock();
      if (!s) w = s = std::make_shared<LoadSlot>();
      if (!s->TryTake()) continue;  // being loaded: not a victim now
      slot_held = LoadGuard(std::move(s));
      victim = it->second;
      scenes_.erase(it);
      break;
    }
    if (!victim) return false;
  }
  if (absl::Status s = victim->PersistRaySet(); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: ray set not saved at eviction: %s\n", victim->id().c_str(), std::string(s.message()).c_str());
  std::fprintf(stderr, "srdh-server: scene %s evicted (least recently used; it reloads on its next query)\n", victim->id().c_str());
  ++evictions_;
  victim.reset();
  ::malloc_trim(0);
  return true;
}

void SceneStore::DropStale(const std::shared_ptr<SceneEntry>& e) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(e->id()); it != scenes_.end() && it->second == e) scenes_.erase(it);
  }
  e->MarkDeleted();  // its ray set and trees belong to the deleted generation: never written
  std::fprintf(stderr, "srdh-server: scene %s was deleted and stored again elsewhere: the old copy in memory is dropped\n", e->id().c_str());
}

std::vector<SceneStore::Listed> SceneStore::Catalog() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<Listed> out;
  for (const auto& [id, name] : known_) {
    auto it = scenes_.find(id);
    out.push_back({id, name, it == scenes_.end() ? nullptr : it->second});
  }
  return out;
}

size_t SceneStore::Stored() const {
  std::lock_guard<std::mutex> lock(mu_);
  return known_.size();
}

absl::Status SceneStore::SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p) {
  std::lock_guard<std::mutex> one_writer(manifest_mu_);
  std::string path = entry.paths().Manifest();
  auto text = ReadFileBytes(path);
  if (!text.ok()) return text.status();
  absl::StatusOr<std::string> out = WithPrecision(std::string(text->begin(), text->end()), p);
  if (!out.ok()) return absl::DataLossError(absl::StrCat("scene ", entry.id(), ": manifest unreadable"));
  if (absl::Status s = WriteTextAtomically(path, *out); !s.ok()) return s;
  SyncDir(entry.dir());
  entry.SetDefaultPrecisionInMemory(p);
  entry.SetManifestStamp(StampOf(path));
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::Get(const std::string& id, const LoadCancel& cancelled) {
  if (id.empty()) return absl::InvalidArgumentError("scene_id: empty (the id UploadScene returned, 64 hex digits)");
  std::shared_ptr<SceneEntry> held;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(id); it != scenes_.end()) held = it->second;
  }
  if (held) {
    // A changed manifest may be another generation: the scene deleted and stored again by
    // another replica since this one loaded it. A stale copy is dropped and the stored one
    // loaded, so that no replica serves, or writes rays into, what was deleted.
    // One stat per call (about 3 us here); a ray set part is checked again before it is written.
    std::string manifest = held->paths().Manifest();
    FileStamp now = StampOf(manifest);
    if (now == held->ManifestStamp()) {
      held->Touch();
      return held;
    }
    absl::StatusOr<Manifest> m = ReadManifest(held->paths(), id);
    // Deleted: the manifest and the scene's directory are gone (not a stat that failed).
    bool gone = now == FileStamp{} && !fs::exists(manifest) && !fs::exists(held->dir());
    bool stale = gone || (m.ok() && m->generation != held->generation());
    if (!stale) {
      held->SetManifestStamp(now);  // read once per change, even when it cannot be parsed
      if (m.ok()) held->SetDefaultPrecisionInMemory(m->precision);  // another replica's new default
      held->Touch();
      return held;
    }
    DropStale(held);
    if (gone) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found (it was deleted)"));
  }
  // Stored but not in memory: evicted, or stored by another replica since the last poll. An
  // id that is not stored is answered without waiting for a load in progress.
  if (!IsSceneIdName(id) || !fs::exists(layout_.Scene(id).Manifest()))
    return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  absl::StatusOr<LoadGuard> one_load = LockLoad(id, cancelled);
  if (!one_load.ok()) return one_load.status();
  return LoadLazily(id, /*may_evict=*/true, cancelled);
}

std::shared_ptr<SceneEntry> SceneStore::Find(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = scenes_.find(id);
  return it == scenes_.end() ? nullptr : it->second;
}

bool SceneStore::Has(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  return scenes_.count(id) || known_.count(id);
}

std::vector<std::shared_ptr<SceneEntry>> SceneStore::List() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<std::shared_ptr<SceneEntry>> out;
  for (const auto& [id, e] : scenes_) out.push_back(e);
  return out;
}

absl::Status SceneStore::Delete(const std::string& id, const LoadCancel& cancelled) {
  if (id.empty()) return absl::InvalidArgumentError("scene_id: empty (the id UploadScene returned, 64 hex digits)");
  if (!IsSceneIdName(id)) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  // Under the id's load lock: no load, upload or repair of it runs while it goes.
  absl::StatusOr<LoadGuard> one = LockLoad(id, cancelled);
  if (!one.ok()) return one.status();
  std::shared_ptr<SceneEntry> e;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = scenes_.find(id);
    if (it == scenes_.end() && !known_.count(id)) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
    if (it != scenes_.end()) e = it->second, scenes_.erase(it);
    known_.erase(id);
    broken_.erase(id);
  }
  if (e) e->MarkDeleted();
  // The highest version this scene served, kept past the delete: the same content stored
  // again starts above it, so that a version never names two trees.
  const ScenePaths scene = layout_.Scene(id);
  uint64_t highest = e ? e->Snapshot()->version : 0;
  highest = std::max(highest, HighestTreeVersion(scene.SrdhTree()));
  if (absl::StatusOr<Manifest> m = ReadManifest(scene, id); m.ok()) highest = std::max(highest, m->first_version);
  highest = std::max(highest, TombstoneVersion(layout_, id));
  if (highest > 0 && fs::exists(scene.dir())) {
    if (absl::Status w = WriteTombstone(layout_, id, highest); !w.ok())
      std::fprintf(stderr, "srdh-server: scene %s: highest version not kept past its delete: %s\n", id.c_str(), std::string(w.message()).c_str());
  }
  // Rename first (atomic: the scene is gone from disk in one step), then remove.
  std::string trash = layout_.Trash(options_.replica, id, upload_counter_++);
  if (::rename(scene.dir().c_str(), trash.c_str()) != 0) {
    if (errno == ENOENT) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (another replica deleted it)"));
    return Errno("remove from the store");
  }
  SyncDir(layout_.Scenes());
  std::error_code ec;
  fs::remove_all(trash, ec);
  e.reset();
  ::malloc_trim(0);  // hand the scene's pages back, so RSS follows what is stored (glibc keeps them otherwise)
  return absl::OkStatus();
}

}  // namespace srdh::service
