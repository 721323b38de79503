#include "store/scene_load.h"

#include <cstdio>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/bvh/tree_file.h"
#include "core/scene/frame.h"
#include "core/scene/loaders.h"
#include "core/util/timer.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "store/content_hash.h"
#include "store/scene_files.h"

namespace srdh::service {
namespace fs = std::filesystem;

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneLoader::Get(const std::string& id, const LoadCancel& cancelled) {
  if (id.empty()) return absl::InvalidArgumentError("scene_id: empty (the id UploadScene returned, 64 hex digits)");
  if (std::shared_ptr<SceneEntry> held = catalog_.Find(id)) {
    absl::StatusOr<std::shared_ptr<SceneEntry>> current = Current(held, id);
    if (!current.ok() || *current) return current;
  }
  // Stored but not in memory: evicted, or stored by another replica since the last poll. An
  // id that is not stored is answered without waiting for a load in progress.
  if (!IsSceneIdName(id) || !fs::exists(ctx_.layout.Scene(id).Manifest()))
    return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  absl::StatusOr<SceneCatalog::LoadGuard> one_load = catalog_.LockLoad(id, ctx_.CancelOf(cancelled));
  if (!one_load.ok()) return one_load.status();
  return LoadLazily(id, /*may_evict=*/true, cancelled);
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneLoader::Current(const std::shared_ptr<SceneEntry>& held, const std::string& id) {
  // A changed manifest may be another generation: the scene deleted and stored again by
  // another replica since this one loaded it. A stale copy is dropped and the stored one
  // loaded, so that no replica serves, or writes rays into, what was deleted.
  // One stat per call; a ray set part is checked again before it is written.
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
  catalog_.DropStale(held);
  if (gone) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found (it was deleted)"));
  return nullptr;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneLoader::TryLoad(const std::string& id, const absl::StatusOr<Manifest>& manifest, uint64_t bytes,
                                                                 uint64_t reserved, const LoadCancel& cancelled, double* ms, std::string* phases) {
  if (!manifest.ok()) return manifest.status();
  phases->clear();
  try {
    return LoadEntry(id, *manifest, ms, ctx_.LoadLimitsFor(reserved, cancelled, bytes), phases);
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(absl::StrCat("scene ", id, ": out of memory while loading"));
  } catch (const std::exception& ex) {
    return absl::DataLossError(absl::StrCat("cannot load: ", ex.what()));
  }
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneLoader::LoadLazily(const std::string& id, bool may_evict, const LoadCancel& cancelled) {
  const ScenePaths scene = ctx_.layout.Scene(id);
  if (std::shared_ptr<SceneEntry> e = catalog_.Find(id)) return e;
  // A scene that failed to load stays refused until its manifest changes.
  if (std::optional<std::string> why = catalog_.Refusal(id, StampOf(scene.Manifest())))
    return absl::DataLossError(absl::StrCat("stored scene '", id, "' cannot be loaded: ", *why));
  if (!fs::exists(scene.Manifest())) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found"));
  FileStamp stamp;
  absl::StatusOr<Manifest> manifest = ReadManifest(scene, id, &stamp);
  // Room first, from the files' size (a scene in memory is about its files' size, plus its
  // trees); LoadEntry's own limit then refuses a scene that is larger than estimated.
  uint64_t bytes = 0;
  if (manifest.ok())
    for (const StoredFile& f : manifest->files) bytes += f.size;
  if (manifest.ok() && may_evict) {
    while (catalog_.MemoryInUse() + 2 * bytes > ctx_.limits.memory_budget_bytes && catalog_.EvictOne(id)) {
    }
  }
  std::function<bool()> evict;  // what a lazy load may evict; the start's loads evict nothing
  if (may_evict) evict = [&] { return catalog_.EvictOne(id); };
  LoadBudget::Reservation reserved(budget_, id, ctx_.CancelOf(cancelled), evict);
  // A first estimate only: free bytes, never an eviction.
  if (absl::Status r = reserved.Take(FirstReservation(bytes)); !r.ok()) return r;
  double ms = 0;
  std::string phases;
  absl::StatusOr<std::shared_ptr<SceneEntry>> entry;
  auto load = [&] {
    entry = TryLoad(id, manifest, bytes, reserved.bytes(), cancelled, &ms, &phases);
    return entry.status();
  };
  if (absl::Status r = reserved.Retry(load, absl::StrCat("loading scene ", id)); !r.ok()) return r;
  if (!entry.ok()) {
    if (entry.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(id);
    if (entry.status().code() == absl::StatusCode::kResourceExhausted) return entry.status();
    std::fprintf(stderr, "srdh-server: skipping stored scene %s: %s\n", id.c_str(), std::string(entry.status().message()).c_str());
    catalog_.MarkBroken(id, std::string(entry.status().message()), stamp);
    return absl::DataLossError(absl::StrCat("stored scene '", id, "' cannot be loaded: ", entry.status().message()));
  }
  // What the scene holds stays reserved until it counts in MemoryInUse.
  uint64_t need = SnapshotBytes(*(*entry)->Snapshot()) + (*entry)->LocalRaySetSize() * sizeof(Ray);
  if (absl::Status r = reserved.Ensure(need, absl::StrCat("scene ", id)); !r.ok()) return r;
  if (!fs::exists(scene.dir())) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (it was deleted)"));
  (*entry)->SetManifestStamp(stamp);
  catalog_.Place(*entry, reserved);
  std::fprintf(stderr, "srdh-server: scene %s loaded in %.0f ms (v%llu; ms: %s)\n", id.c_str(), ms,
               (unsigned long long)(*entry)->Snapshot()->version, phases.c_str());
  return *entry;
}

absl::StatusOr<uint64_t> SceneLoader::LoadStoredTree(SceneEntry& entry) {
  std::shared_ptr<const SceneSnapshot> base = entry.Snapshot();
  std::string path = entry.paths().SrdhTree();
  absl::StatusOr<uint64_t> stored = ReadTreeFileVersion(path);
  if (!stored.ok() || *stored <= base->version) return base->version;
  std::vector<Ray> rays = entry.MergedRaySet();
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> next =
      WithStoredTree(*base, path, entry.id(), ctx_.options.wide_for_rays ? std::span<const Ray>(rays) : std::span<const Ray>());
  if (!next.ok()) return next.status();
  ChooseAutoTree(**next, rays);
  entry.PublishIfNewer(*next);
  entry.MarkBuilt();
  return entry.Snapshot()->version;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneLoader::LoadEntry(const std::string& id, const Manifest& manifest, double* ms, const LoadLimits& limits,
                                                                    std::string* phases) {
  auto t0 = std::chrono::steady_clock::now(), t = t0;
  auto lap = [&](const char* what) {  // where a load's time goes, for the log line
    *phases += absl::StrFormat("%s%s %.0f", phases->empty() ? "" : ", ", what, MsSince(t));
    t = std::chrono::steady_clock::now();
  };
  const ScenePaths scene = ctx_.layout.Scene(id);
  const std::vector<StoredFile>& files = manifest.files;
  absl::StatusOr<std::string> hash = HashFiles(scene, files, manifest.main_file);
  if (!hash.ok()) return hash.status();
  if (*hash != id) return absl::DataLossError(absl::StrCat("content hash ", *hash, " does not match"));
  lap("hash");
  const std::string& main = manifest.main_file;
  absl::StatusOr<Scene> loaded = main.empty() ? LoadRaw(scene) : LoadScene(SourceOf(scene, files), main, limits);
  if (!loaded.ok()) return loaded.status();
  std::vector<Vec3>().swap(loaded->base_colour);  // shading only: the server never reads it
  ApplySceneFrame(*loaded);  // tiny or huge scenes: scaled by a power of two (core/scene/frame.h)
  auto entry = ctx_.NewEntry(id, manifest.name, {files, main, manifest.generation, manifest.first_version, CleanWarnings(*loaded, scene.Files())});
  entry->SetDefaultPrecisionInMemory(manifest.precision);
  lap("parse");
  if (limits.Cancelled()) return absl::CancelledError("load cancelled");
  auto snap = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(*loaded)), scene.SahTree(), id, limits.cancelled, manifest.first_version);
  if (!snap.ok()) return snap.status();
  lap("SAH and Embree trees");
  entry->Publish(*snap);
  if (absl::Status s = entry->LoadRaySet(); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: ray set dropped: %s\n", id.c_str(), std::string(s.message()).c_str());
  lap("ray set");
  // The stored SRDH tree, if any: loaded instead of rebuilt, its version continued.
  PublishStoredTreeOrAbove(*entry, *snap, ctx_.options.wide_for_rays);
  lap("stored SRDH tree");
  *ms = MsSince(t0);
  return entry;
}

}  // namespace srdh::service
