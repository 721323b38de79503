#include "store/scene_commit.h"

#include <malloc.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "core/bvh/tree_file.h"
#include "core/rays/ray_io.h"
#include "core/scene/frame.h"
#include "core/scene/loaders.h"
#include "engine/next_snapshot.h"
#include "store/content_hash.h"
#include "store/scene_files.h"

namespace srdh::service {
namespace fs = std::filesystem;

absl::StatusOr<std::unique_ptr<PendingUpload>> SceneWriter::StartUpload() {
  if (size_t stored = catalog_.Stored(); stored >= ctx_.limits.max_scenes)
    return absl::ResourceExhaustedError(absl::StrCat("scene count limit: ", stored, " scenes stored, --max-scenes is ", ctx_.limits.max_scenes));
  ScenePaths staging = ctx_.layout.Upload(ctx_.options.replica, ctx_.staging_counter++);
  std::error_code ec;
  fs::create_directories(staging.Files(), ec);
  if (ec) {
    fs::remove_all(staging.dir(), ec);
    return absl::InternalError(absl::StrCat("staging directory: ", ec.message()));
  }
  std::unique_ptr<PendingUpload> up(new PendingUpload(std::move(staging), ctx_.limits));
  return up;
}

absl::Status SceneWriter::RepairStored(const std::string& id, PendingUpload& up, const StoredIdentity& who) {
  const ScenePaths scene = ctx_.layout.Scene(id);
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

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneWriter::Commit(std::unique_ptr<PendingUpload> up, bool* already_stored,
                                                                 const LoadCancel& cancelled) {
  *already_stored = false;
  if (absl::Status s = up->Finish(); !s.ok()) return s;
  absl::StatusOr<std::string> id = HashFiles(up->paths(), up->files(), up->main_file());
  if (!id.ok()) return id.status();
  if (auto existing = loader_.Get(*id, cancelled); existing.ok()) {
    *already_stored = true;
    return CommitAgain(*id, *up, std::move(*existing), cancelled);
  }
  // One upload or load of this content at a time; other scenes load and upload meanwhile.
  const LoadCancel stop = ctx_.CancelOf(cancelled);
  absl::StatusOr<SceneCatalog::LoadGuard> one_load = catalog_.LockLoad(*id, stop);
  if (!one_load.ok()) return one_load.status();
  LoadBudget::Reservation reserved(budget_, *id, stop, [&] { return catalog_.EvictOne(*id); });
  absl::StatusOr<Scene> scene = ParseUpload(*up, *id, reserved, cancelled);
  if (!scene.ok()) return scene.status();
  // A new generation; its versions continue above a deleted earlier one's.
  StoredIdentity who{up->name(), up->precision(), NewGeneration(), TombstoneVersion(ctx_.layout, *id) + 1};
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> snap = BuildFirst(std::move(*scene), *up, *id, who.first_version, reserved, cancelled);
  if (!snap.ok()) return snap.status();
  if (absl::Status s = WriteStaged(*up, *id, who); !s.ok()) return s;
  absl::StatusOr<std::shared_ptr<SceneEntry>> entry = MoveIntoStore(*up, *id, std::move(who), *snap, already_stored);
  if (!entry.ok()) return entry.status();
  (*entry)->SetManifestStamp(StampOf(ctx_.layout.Scene(*id).Manifest()));
  bool placed = false;
  std::shared_ptr<SceneEntry> held = catalog_.Place(*entry, reserved, &placed);
  if (!placed) {  // loaded meanwhile (a poll, before this upload took the lock)
    *already_stored = true;
    return held;
  }
  SyncDir(ctx_.layout.Scenes());  // durable before we answer
  return held;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneWriter::CommitAgain(const std::string& id, PendingUpload& up, std::shared_ptr<SceneEntry> existing,
                                                                     const LoadCancel& cancelled) {
  // Under the id's load lock: a delete of it waits.
  absl::StatusOr<SceneCatalog::LoadGuard> one = catalog_.LockLoad(id, ctx_.CancelOf(cancelled));
  if (!one.ok()) return one.status();
  if (absl::Status s = RepairStored(id, up, {existing->name(), existing->DefaultPrecision(), existing->generation(), existing->first_version()}); !s.ok())
    return s;
  if (up.precision() && existing->DefaultPrecision() != up.precision())
    if (absl::Status s = SetDefaultPrecision(*existing, up.precision()); !s.ok()) return s;
  return existing;
}

absl::StatusOr<Scene> SceneWriter::ParseUpload(PendingUpload& up, const std::string& id, LoadBudget::Reservation& reserved,
                                               const LoadCancel& cancelled) {
  const ScenePaths& staged = up.paths();
  uint64_t upload_bytes = 0;
  for (const StoredFile& f : up.files()) upload_bytes += f.size;
  // A first estimate only: taken from what is free (queued while other loads hold it), never
  // evicting; a parse that needs more says so, and then room is made as for the trees.
  if (absl::Status r = reserved.Take(FirstReservation(upload_bytes)); !r.ok()) return r;
  absl::StatusOr<Scene> scene;
  auto parse = [&] {
    scene = up.raw() ? LoadRaw(staged) : LoadScene(SourceOf(staged, up.files()), up.main_file(), ctx_.LoadLimitsFor(reserved.bytes(), cancelled, upload_bytes));
    return scene.status();
  };
  if (absl::Status r = reserved.Retry(parse, "parsing this upload"); !r.ok()) return r;
  if (!scene.ok() && scene.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(id);
  if (!scene.ok()) {
    // Name the file as the client knows it, not our staging path.
    std::string msg(scene.status().message());
    size_t at = msg.find(staged.Files() + "/");
    if (at != std::string::npos) msg.erase(at, staged.Files().size() + 1);
    return absl::Status(scene.status().code() == absl::StatusCode::kResourceExhausted ? absl::StatusCode::kResourceExhausted
                                                                                       : absl::StatusCode::kInvalidArgument, msg);
  }
  const ServerLimits& limits = ctx_.limits;
  if (scene->TriangleCount() > limits.max_triangles)
    return absl::ResourceExhaustedError(absl::StrCat("triangle limit: ", scene->TriangleCount(), " triangles exceeds --max-triangles ", limits.max_triangles));
  if (scene->TriangleCount() > upload_bytes)  // instancing at work: say how far it expanded
    scene->warnings.push_back(absl::StrCat("instancing: ", upload_bytes, " bytes uploaded expand to ", scene->TriangleCount(), " triangles (",
                                           scene->TriangleCount() / std::max<uint64_t>(upload_bytes, 1), " per byte; --max-triangles-per-byte ",
                                           limits.max_triangles_per_byte, " allows ", limits.TriangleAllowance(upload_bytes), ")"));
  std::vector<Vec3>().swap(scene->base_colour);  // shading only: the server never reads it
  ApplySceneFrame(*scene);  // tiny or huge scenes: scaled by a power of two (core/scene/frame.h)
  return scene;
}

absl::StatusOr<std::shared_ptr<SceneSnapshot>> SceneWriter::BuildFirst(Scene scene, PendingUpload& up, const std::string& id, uint64_t version,
                                                                       LoadBudget::Reservation& reserved, const LoadCancel& cancelled) {
  // The budget is held until the scene counts in MemoryInUse. Room for it: the least recently
  // used scenes that no call holds are evicted (they reload on their next query).
  auto room = [&](uint64_t need, const char* about) { return reserved.Ensure(need, absl::StrCat("this scene (", about, "its trees included)")); };
  if (absl::Status r = room(EstimateFirstSnapshotBytes(scene), "an estimate, "); !r.ok()) return r;
  // The SAH tree is stored with the upload (staging, then renamed in with it).
  auto snap = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(scene)), up.paths().SahTree(), id, ctx_.CancelOf(cancelled), version);
  if (!snap.ok() && snap.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(id);
  if (!snap.ok()) return snap.status();
  if (absl::Status r = room(SnapshotBytes(**snap), ""); !r.ok()) return r;
  return snap;
}

absl::Status SceneWriter::WriteStaged(PendingUpload& up, const std::string& id, const StoredIdentity& who) {
  const ScenePaths& staged = up.paths();
  std::string text = ManifestText(id, {up.name(), up.main_file(), &up.files(), up.precision(), who.generation, who.first_version});
  if (absl::Status s = WriteTextAtomically(staged.Manifest(), text); !s.ok()) return s;
  for (const StoredFile& f : up.files()) SyncDir(fs::path(staged.File(f.path)).parent_path().string());
  SyncDir(staged.dir());
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneWriter::MoveIntoStore(PendingUpload& up, const std::string& id, StoredIdentity who,
                                                                       const std::shared_ptr<SceneSnapshot>& snap, bool* already_stored) {
  const ScenePaths& staged = up.paths();
  const ScenePaths final_dir = ctx_.layout.Scene(id);
  std::vector<std::string> warnings = CleanWarnings(*snap->scene, staged.Files());
  // Under this id's load lock: no other upload or load of it in this process runs now.
  const bool renamed = ::rename(staged.dir().c_str(), final_dir.dir().c_str()) == 0;
  if (!renamed) {
    // Stored already: by another replica first (the same bytes, so the same scene), or a
    // damaged copy that failed to load, which this upload repairs.
    if (errno != EEXIST && errno != ENOTEMPTY) return Errno("rename into the store");
    *already_stored = true;
    if (absl::StatusOr<Manifest> stored = ReadManifest(final_dir, id); stored.ok())
      who = {stored->name, stored->precision, stored->generation, stored->first_version};
    else
      RecoverIdentity(final_dir, &who);  // a damaged manifest: keep what of it can be read
    if (absl::Status s = RepairStored(id, up, who); !s.ok()) return s;
    SetVersion(*snap, who.first_version);
  } else {
    up.Kept();  // nothing left to clean up
    // The new manifest carries the version floor now; a later delete writes a new tombstone.
    RemoveTombstone(ctx_.layout, id);
  }
  std::shared_ptr<SceneEntry> entry = ctx_.NewEntry(id, up.name(), {up.files(), up.main_file(), who.generation, who.first_version, std::move(warnings)});
  entry->SetDefaultPrecisionInMemory(up.precision());
  entry->Publish(snap);
  if (!renamed) PublishStoredTreeOrAbove(*entry, snap, ctx_.options.wide_for_rays);
  return entry;
}

absl::Status SceneWriter::Delete(const std::string& id, const LoadCancel& cancelled) {
  if (id.empty()) return absl::InvalidArgumentError("scene_id: empty (the id UploadScene returned, 64 hex digits)");
  if (!IsSceneIdName(id)) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  // Under the id's load lock: no load, upload or repair of it runs while it goes.
  absl::StatusOr<SceneCatalog::LoadGuard> one = catalog_.LockLoad(id, ctx_.CancelOf(cancelled));
  if (!one.ok()) return one.status();
  absl::StatusOr<std::shared_ptr<SceneEntry>> forgotten = catalog_.Forget(id);
  if (!forgotten.ok()) return forgotten.status();
  std::shared_ptr<SceneEntry> e = std::move(*forgotten);
  if (e) e->MarkDeleted();
  // The highest version this scene served, kept past the delete: the same content stored
  // again starts above it, so that a version never names two trees.
  const StoreLayout& layout = ctx_.layout;
  const ScenePaths scene = layout.Scene(id);
  uint64_t highest = e ? e->Snapshot()->version : 0;
  highest = std::max(highest, HighestTreeVersion(scene.SrdhTree()));
  if (absl::StatusOr<Manifest> m = ReadManifest(scene, id); m.ok()) highest = std::max(highest, m->first_version);
  highest = std::max(highest, TombstoneVersion(layout, id));
  if (highest > 0 && fs::exists(scene.dir())) {
    if (absl::Status w = WriteTombstone(layout, id, highest); !w.ok())
      std::fprintf(stderr, "srdh-server: scene %s: highest version not kept past its delete: %s\n", id.c_str(), std::string(w.message()).c_str());
  }
  // Rename first (atomic: the scene is gone from disk in one step), then remove.
  std::string trash = layout.Trash(ctx_.options.replica, id, ctx_.staging_counter++);
  if (::rename(scene.dir().c_str(), trash.c_str()) != 0) {
    if (errno == ENOENT) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (another replica deleted it)"));
    return Errno("remove from the store");
  }
  SyncDir(layout.Scenes());
  std::error_code ec;
  fs::remove_all(trash, ec);
  e.reset();
  ::malloc_trim(0);  // hand the scene's pages back, so RSS follows what is stored (glibc keeps them otherwise)
  return absl::OkStatus();
}

absl::Status SceneWriter::SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p) {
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

}  // namespace srdh::service
