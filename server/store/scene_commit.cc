// Uploads into the store: staged (store/upload.h), then hashed, loaded, validated and built,
// and made durable by one rename; the same content again repairs a damaged stored copy.
#include <cerrno>
#include <cstdio>
#include <filesystem>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/scene/frame.h"
#include "core/scene/loaders.h"
#include "store/content_hash.h"
#include "store/load_budget.h"
#include "store/scene_files.h"
#include "store/scene_store.h"

namespace srdh::service {
namespace fs = std::filesystem;

absl::StatusOr<std::unique_ptr<PendingUpload>> SceneStore::StartUpload() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (known_.size() >= limits_.max_scenes)
      return absl::ResourceExhaustedError(absl::StrCat("scene count limit: ", known_.size(), " scenes stored, --max-scenes is ", limits_.max_scenes));
  }
  ScenePaths staging = layout_.Upload(options_.replica, upload_counter_++);
  std::error_code ec;
  fs::create_directories(staging.Files(), ec);
  if (ec) {
    fs::remove_all(staging.dir(), ec);
    return absl::InternalError(absl::StrCat("staging directory: ", ec.message()));
  }
  std::unique_ptr<PendingUpload> up(new PendingUpload(std::move(staging), limits_));
  return up;
}

absl::Status SceneStore::RepairStored(const std::string& id, PendingUpload& up, const StoredIdentity& who) {
  const ScenePaths scene = layout_.Scene(id);
  if (!fs::is_directory(scene.Files())) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (it was deleted)"));
  absl::StatusOr<Manifest> stored = ReadManifest(scene, id);
  bool sizes_ok = stored.ok() && stored->files.size() == up.files().size();
  for (size_t i = 0; sizes_ok && i < stored->files.size(); ++i) {
    std::error_code ec;
    sizes_ok = fs::file_size(scene.File(stored->files[i].path), ec) == stored->files[i].size && !ec;
  }
  absl::StatusOr<std::string> hash = sizes_ok ? HashFiles(scene, stored->files, stored->main_file)
                                              : absl::StatusOr<std::string>(absl::DataLossError("sizes differ"));
  bool files_ok = hash.ok() && *hash == id;
  if (stored.ok() && files_ok) return absl::OkStatus();
  std::lock_guard<std::mutex> one_writer(manifest_mu_);
  if (!files_ok) {  // each file of the upload renamed over the stored one (same content: the same name and bytes)
    absl::StatusOr<std::string> mine = HashFiles(up.paths(), up.files(), up.main_file());
    if (!mine.ok() || *mine != id) return absl::InternalError("repair: the upload's files do not hash to the scene id");
    for (const StoredFile& f : up.files()) {
      fs::path to = scene.File(f.path);
      std::error_code ec;
      fs::create_directories(to.parent_path(), ec);  // below files/, which exists
      if (::rename(up.paths().File(f.path).c_str(), to.c_str()) != 0) return Errno("repair: replace a stored file");
      SyncDir(to.parent_path().string());
    }
  }
  std::string text = ManifestText(id, {who.name, up.main_file(), &up.files(), who.precision, who.generation, who.first_version});
  if (absl::Status s = WriteTextAtomically(scene.Manifest(), text); !s.ok()) return s;
  SyncDir(scene.dir());
  std::fprintf(stderr, "srdh-server: scene %s repaired from an upload of the same content (%s)\n", id.c_str(),
               !files_ok ? "its files were damaged" : "its manifest was damaged");
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::Commit(std::unique_ptr<PendingUpload> up, bool* already_stored,
                                                                const LoadCancel& cancelled) {
  *already_stored = false;
  if (absl::Status s = up->Finish(); !s.ok()) return s;
  const ScenePaths& staged = up->paths();
  absl::StatusOr<std::string> id = HashFiles(staged, up->files(), up->main_file());
  if (!id.ok()) return id.status();
  if (auto existing = Get(*id, cancelled); existing.ok()) {
    *already_stored = true;
    // The same content again repairs a stored copy whose manifest or files were damaged
    // (under the id's load lock: a delete of it waits).
    absl::StatusOr<LoadGuard> one = LockLoad(*id, cancelled);
    if (!one.ok()) return one.status();
    if (absl::Status s = RepairStored(*id, *up, {(*existing)->name(), (*existing)->DefaultPrecision(), (*existing)->generation(), (*existing)->first_version()});
        !s.ok())
      return s;
    if (up->precision() && (*existing)->DefaultPrecision() != up->precision())
      if (absl::Status s = SetDefaultPrecision(**existing, up->precision()); !s.ok()) return s;
    return existing;
  }
  // One upload or load of this content at a time; other scenes load and upload meanwhile.
  absl::StatusOr<LoadGuard> one_load = LockLoad(*id, cancelled);
  if (!one_load.ok()) return one_load.status();
  uint64_t upload_bytes = 0;
  for (const StoredFile& f : up->files()) upload_bytes += f.size;
  LoadCancel stop = CancelOf(cancelled);
  Reservation reserved(*this);
  auto evict = [&] { return EvictOne(*id); };
  // A first estimate only: taken from what is free (queued while other loads hold it), never
  // evicting; a parse that needs more says so, and then room is made as for the trees.
  if (absl::Status r = reserved.Take(FirstReservation(upload_bytes), *id, stop); !r.ok()) return r;
  auto parse = [&] {
    return up->raw() ? LoadRaw(staged) : LoadScene(SourceOf(staged, up->files()), up->main_file(), LoadLimitsFor(reserved.bytes(), cancelled, upload_bytes));
  };
  absl::StatusOr<Scene> scene = parse();
  // Over what it holds: take what is free, then evict the least recently used scenes no
  // call holds, and try again.
  // Only the load budget grows: a triangle or instance limit stays what it is, and must not
  // evict other scenes on its way to the same refusal.
  auto over_budget = [&] {
    return !scene.ok() && scene.status().code() == absl::StatusCode::kResourceExhausted &&
           absl::StrContains(scene.status().message(), "--memory-budget-mib");
  };
  while (over_budget() && !up->raw() && reserved.bytes() < limits_.memory_budget_bytes) {
    if (absl::Status r = reserved.Ensure(reserved.Doubled(), *id, stop, evict, "parsing this upload"); !r.ok()) return r;
    scene = parse();
  }
  if (!scene.ok() && scene.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(*id);
  if (!scene.ok()) {
    // Name the file as the client knows it, not our staging path.
    std::string msg(scene.status().message());
    size_t at = msg.find(staged.Files() + "/");
    if (at != std::string::npos) msg.erase(at, staged.Files().size() + 1);
    return absl::Status(scene.status().code() == absl::StatusCode::kResourceExhausted ? absl::StatusCode::kResourceExhausted
                                                                                       : absl::StatusCode::kInvalidArgument, msg);
  }
  if (scene->TriangleCount() > limits_.max_triangles)
    return absl::ResourceExhaustedError(absl::StrCat("triangle limit: ", scene->TriangleCount(), " triangles exceeds --max-triangles ", limits_.max_triangles));
  if (scene->TriangleCount() > upload_bytes)  // instancing at work: say how far it expanded
    scene->warnings.push_back(absl::StrCat("instancing: ", upload_bytes, " bytes uploaded expand to ", scene->TriangleCount(), " triangles (",
                                           scene->TriangleCount() / std::max<uint64_t>(upload_bytes, 1), " per byte; --max-triangles-per-byte ",
                                           limits_.max_triangles_per_byte, " allows ", limits_.TriangleAllowance(upload_bytes), ")"));
  std::vector<Vec3>().swap(scene->base_colour);  // shading only: the server never reads it
  ApplySceneFrame(*scene);  // tiny or huge scenes: scaled by a power of two (core/scene/frame.h)
  // The budget is reserved before the trees are built, and again for their real size, and
  // held until the scene counts in MemoryInUse. Room for it: the least recently used scenes
  // that no call holds are evicted (they reload on their next query); what is held stays.
  auto room = [&](uint64_t need, const char* about) -> absl::Status {
    return reserved.Ensure(need, *id, stop, evict, absl::StrCat("this scene (", about, "its trees included)"));
  };
  if (absl::Status r = room(EstimateFirstSnapshotBytes(*scene), "an estimate, "); !r.ok()) return r;
  // The SAH tree is stored with the upload (staging, then renamed in with it).
  auto snap = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(*scene)), staged.SahTree(), *id, stop);
  if (!snap.ok() && snap.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(*id);
  if (!snap.ok()) return snap.status();
  // A new generation; its versions continue above a deleted earlier one's.
  StoredIdentity who{up->name(), up->precision(), NewGeneration(), TombstoneVersion(layout_, *id) + 1};
  (*snap)->version = who.first_version;
  (*snap)->stats = std::make_shared<VersionStats>(who.first_version);
  if (absl::Status r = room(SnapshotBytes(**snap), ""); !r.ok()) return r;
  // Durable: manifest written and synced, then the staging directory renamed into place.
  std::string text = ManifestText(*id, {up->name(), up->main_file(), &up->files(), up->precision(), who.generation, who.first_version});
  if (absl::Status s = WriteTextAtomically(staged.Manifest(), text); !s.ok()) return s;
  for (const StoredFile& f : up->files()) SyncDir(fs::path(staged.File(f.path)).parent_path().string());
  SyncDir(staged.dir());
  const ScenePaths final_dir = layout_.Scene(*id);
  std::vector<std::string> warnings = CleanWarnings(*(*snap)->scene, staged.Files());
  std::shared_ptr<SceneEntry> entry;
  // Under this id's load lock: no other upload or load of it in this process runs now.
  if (::rename(staged.dir().c_str(), final_dir.dir().c_str()) != 0) {
    // Stored already: by another replica first (the same bytes, so the same scene), or a
    // damaged copy that failed to load, which this upload repairs.
    if (errno != EEXIST && errno != ENOTEMPTY) return Errno("rename into the store");
    *already_stored = true;
    if (absl::StatusOr<Manifest> stored = ReadManifest(final_dir, *id); stored.ok())
      who = {stored->name, stored->precision, stored->generation, stored->first_version};
    else
      RecoverIdentity(final_dir, &who);  // a damaged manifest: keep what of it can be read
    if (absl::Status s = RepairStored(*id, *up, who); !s.ok()) return s;
    (*snap)->version = who.first_version;
    (*snap)->stats = std::make_shared<VersionStats>(who.first_version);
    entry = NewEntry(*id, up->name(), {up->files(), up->main_file(), who.generation, who.first_version, std::move(warnings)});
    entry->SetDefaultPrecisionInMemory(up->precision());
    entry->Publish(*snap);
    PublishStoredTreeOrAbove(*entry, *snap, options_.wide_for_rays);
  } else {
    up->Kept();  // nothing left to clean up
    // The new manifest carries the version floor now; a later delete writes a new tombstone.
    RemoveTombstone(layout_, *id);
    entry = NewEntry(*id, up->name(), {up->files(), up->main_file(), who.generation, who.first_version, std::move(warnings)});
    entry->SetDefaultPrecisionInMemory(up->precision());
    entry->Publish(*snap);
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(*id); it != scenes_.end()) {  // loaded meanwhile (a poll, before this upload took the lock)
      *already_stored = true;
      return it->second;
    }
    entry->SetManifestStamp(StampOf(final_dir.Manifest()));
    scenes_[*id] = entry;
    known_[*id] = up->name();
    broken_.erase(*id);
    reserved.HandOverLocked();
    ++loads_;
  }
  released_.notify_all();
  SyncDir(layout_.Scenes());  // durable before we answer; not under mu_
  return entry;
}

}  // namespace srdh::service
