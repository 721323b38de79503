// Loading a stored scene into memory: within the memory budget (evicting for it when a call
// asks), checked against its content hash, with its stored trees and ray set part.
#include <cstdio>
#include <filesystem>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/bvh/tree_file.h"
#include "core/scene/frame.h"
#include "core/scene/loaders.h"
#include "core/util/timer.h"
#include "engine/query_engine.h"
#include "store/content_hash.h"
#include "store/load_budget.h"
#include "store/scene_files.h"
#include "store/scene_store.h"

namespace srdh::service {
namespace fs = std::filesystem;

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::LoadLazily(const std::string& id, bool may_evict, const LoadCancel& cancelled) {
  const ScenePaths scene = layout_.Scene(id);
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(id); it != scenes_.end()) return it->second;
    // A scene that failed to load stays refused until its manifest changes (a repair, or
    // another generation stored under its id).
    if (auto it = broken_.find(id); it != broken_.end()) {
      if (StampOf(scene.Manifest()) == it->second.manifest)
        return absl::DataLossError(absl::StrCat("stored scene '", id, "' cannot be loaded: ", it->second.why));
      broken_.erase(it);
    }
  }
  if (!fs::exists(scene.Manifest())) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found"));
  FileStamp stamp;
  absl::StatusOr<Manifest> manifest = ReadManifest(scene, id, &stamp);
  // Room first, from the files' size (a scene in memory is about its files' size, plus its
  // trees); LoadEntry's own limit then refuses a scene that is larger than estimated.
  uint64_t bytes = 0;
  if (manifest.ok())
    for (const StoredFile& f : manifest->files) bytes += f.size;
  if (manifest.ok() && may_evict) {
    while (MemoryInUse() + 2 * bytes > limits_.memory_budget_bytes && EvictOne(id)) {
    }
  }
  LoadCancel stop = CancelOf(cancelled);
  Reservation reserved(*this);
  std::function<bool()> evict;  // what a lazy load may evict; the start's loads evict nothing
  if (may_evict) evict = [&] { return EvictOne(id); };
  // A first estimate only (see Commit): free bytes, never an eviction.
  if (absl::Status r = reserved.Take(FirstReservation(bytes), id, stop); !r.ok()) return r;
  for (;;) {
    double ms = 0;
    std::string phases;
    absl::StatusOr<std::shared_ptr<SceneEntry>> entry;
    try {
      entry = manifest.ok() ? LoadEntry(id, *manifest, &ms, LoadLimitsFor(reserved.bytes(), cancelled, bytes), &phases)
                            : absl::StatusOr<std::shared_ptr<SceneEntry>>(manifest.status());
    } catch (const std::bad_alloc&) {
      entry = absl::ResourceExhaustedError(absl::StrCat("scene ", id, ": out of memory while loading"));
    } catch (const std::exception& ex) {
      entry = absl::DataLossError(absl::StrCat("cannot load: ", ex.what()));
    }
    if (!entry.ok()) {
      if (entry.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(id);
      if (entry.status().code() == absl::StatusCode::kResourceExhausted &&
          absl::StrContains(entry.status().message(), "--memory-budget-mib") && reserved.bytes() < limits_.memory_budget_bytes) {
        // More than reserved: room made as for any load (free, evicted, or queued for).
        if (absl::Status r = reserved.Ensure(reserved.Doubled(), id, stop, evict, absl::StrCat("loading scene ", id)); !r.ok()) return r;
        continue;
      }
      if (entry.status().code() == absl::StatusCode::kResourceExhausted) return entry.status();
      std::fprintf(stderr, "srdh-server: skipping stored scene %s: %s\n", id.c_str(), std::string(entry.status().message()).c_str());
      std::lock_guard<std::mutex> lock(mu_);
      broken_[id] = {std::string(entry.status().message()), stamp};
      known_.erase(id);  // not listed: it cannot answer
      return absl::DataLossError(absl::StrCat("stored scene '", id, "' cannot be loaded: ", entry.status().message()));
    }
    // What the scene holds stays reserved until it counts in MemoryInUse.
    uint64_t need = SnapshotBytes(*(*entry)->Snapshot()) + (*entry)->LocalRaySetSize() * sizeof(Ray);
    if (absl::Status r = reserved.Ensure(need, id, stop, evict, absl::StrCat("scene ", id)); !r.ok()) return r;
    if (!fs::exists(scene.dir())) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (it was deleted)"));
    (*entry)->SetManifestStamp(stamp);
    {
      std::lock_guard<std::mutex> lock(mu_);
      scenes_[id] = *entry;
      known_[id] = (*entry)->name();
      reserved.HandOverLocked();
      ++loads_;
    }
    released_.notify_all();
    std::fprintf(stderr, "srdh-server: scene %s loaded in %.0f ms (v%llu; ms: %s)\n", id.c_str(), ms,
                 (unsigned long long)(*entry)->Snapshot()->version, phases.c_str());
    return *entry;
  }
}

absl::StatusOr<uint64_t> SceneStore::LoadStoredTree(SceneEntry& entry) {
  std::shared_ptr<const SceneSnapshot> base = entry.Snapshot();
  std::string path = entry.paths().SrdhTree();
  absl::StatusOr<uint64_t> stored = ReadTreeFileVersion(path);
  if (!stored.ok() || *stored <= base->version) return base->version;
  std::vector<Ray> rays = entry.MergedRaySet();
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> next =
      WithStoredTree(*base, path, entry.id(), options_.wide_for_rays ? std::span<const Ray>(rays) : std::span<const Ray>());
  if (!next.ok()) return next.status();
  ChooseAutoTree(**next, rays);
  entry.PublishIfNewer(*next);
  entry.MarkBuilt();
  return entry.Snapshot()->version;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::LoadEntry(const std::string& id, const Manifest& manifest, double* ms, const LoadLimits& limits,
                                                                   std::string* phases) {
  auto t0 = std::chrono::steady_clock::now(), t = t0;
  auto lap = [&](const char* what) {  // where a load's time goes, for the log line
    if (phases) *phases += absl::StrFormat("%s%s %.0f", phases->empty() ? "" : ", ", what, MsSince(t));
    t = std::chrono::steady_clock::now();
  };
  const ScenePaths scene = layout_.Scene(id);
  const std::vector<StoredFile>& files = manifest.files;
  std::string legacy;
  absl::StatusOr<std::string> hash = HashFiles(scene, files, manifest.main_file, &legacy);
  if (!hash.ok()) return hash.status();
  if (*hash != id && legacy != id) return absl::DataLossError(absl::StrCat("content hash ", *hash, " does not match"));
  lap("hash");
  const std::string& main = manifest.main_file;
  absl::StatusOr<Scene> loaded = main.empty() ? LoadRaw(scene) : LoadScene(SourceOf(scene, files), main, limits);
  if (!loaded.ok()) return loaded.status();
  std::vector<Vec3>().swap(loaded->base_colour);  // shading only: the server never reads it
  ApplySceneFrame(*loaded);  // tiny or huge scenes: scaled by a power of two (core/scene/frame.h)
  auto entry = NewEntry(id, manifest.name, {files, main, manifest.generation, manifest.first_version, CleanWarnings(*loaded, scene.Files())});
  entry->SetDefaultPrecisionInMemory(manifest.precision);
  lap("parse");
  if (limits.Cancelled()) return absl::CancelledError("load cancelled");
  auto snap = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(*loaded)), scene.SahTree(), id, limits.cancelled);
  if (!snap.ok()) return snap.status();
  (*snap)->version = manifest.first_version;
  (*snap)->stats = std::make_shared<VersionStats>(manifest.first_version);
  lap("SAH and Embree trees");
  entry->Publish(*snap);
  if (absl::Status s = entry->LoadRaySet(); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: ray set dropped: %s\n", id.c_str(), std::string(s.message()).c_str());
  lap("ray set");
  // The stored SRDH tree, if any: loaded instead of rebuilt, its version continued.
  PublishStoredTreeOrAbove(*entry, *snap, options_.wide_for_rays);
  lap("stored SRDH tree");
  *ms = MsSince(t0);
  return entry;
}

}  // namespace srdh::service
