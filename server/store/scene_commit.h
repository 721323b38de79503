// Inside the store (server/store/*.cc only): what changes a scene's stored copy. Uploads
// staged (store/upload.h), then hashed, parsed, built and made durable by one rename; the
// same content again repairs a damaged stored copy; deletes, which leave a tombstone with the
// highest version served; and rewrites of a manifest's default precision, one writer at a time.
#pragma once

#include <memory>
#include <mutex>
#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "core/scene/scene.h"
#include "store/load_budget.h"
#include "store/manifest.h"
#include "store/scene_catalog.h"
#include "store/scene_load.h"
#include "store/store_context.h"
#include "store/upload.h"

namespace srdh::service {

class SceneWriter {
 public:
  SceneWriter(StoreContext& ctx, SceneCatalog& catalog, LoadBudget& budget, SceneLoader& loader)
      : ctx_(ctx), catalog_(catalog), budget_(budget), loader_(loader) {}

  /// SceneStore::StartUpload, Commit, Delete and SetDefaultPrecision.
  absl::StatusOr<std::unique_ptr<PendingUpload>> StartUpload();
  absl::StatusOr<std::shared_ptr<SceneEntry>> Commit(std::unique_ptr<PendingUpload> up, bool* already_stored, const LoadCancel& cancelled);
  absl::Status Delete(const std::string& id, const LoadCancel& cancelled);
  absl::Status SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p);

 private:
  /// The same content as a scene in memory: its stored copy repaired, the upload's default
  /// precision (if it names one) made the scene's.
  absl::StatusOr<std::shared_ptr<SceneEntry>> CommitAgain(const std::string& id, PendingUpload& up, std::shared_ptr<SceneEntry> existing,
                                                          const LoadCancel& cancelled);
  /// The upload parsed within `reserved` (grown, evicting, while the parse asks for more) and
  /// checked against the triangle limit, framed as the server answers on it.
  absl::StatusOr<Scene> ParseUpload(PendingUpload& up, const std::string& id, LoadBudget::Reservation& reserved, const LoadCancel& cancelled);
  /// Its first snapshot at `version`, the budget reserved for an estimate before the trees
  /// are built and for their real size after; the SAH tree written into the staging area.
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> BuildFirst(Scene scene, PendingUpload& up, const std::string& id, uint64_t version,
                                                            LoadBudget::Reservation& reserved, const LoadCancel& cancelled);
  /// The staged manifest written and every staged directory synced.
  absl::Status WriteStaged(PendingUpload& up, const std::string& id, const StoredIdentity& who);
  /// The staging directory renamed into the store (or, stored already, the stored copy
  /// repaired from it and its identity kept), and the entry that serves it.
  absl::StatusOr<std::shared_ptr<SceneEntry>> MoveIntoStore(PendingUpload& up, const std::string& id, StoredIdentity who,
                                                            const std::shared_ptr<SceneSnapshot>& snap, bool* already_stored);
  /// Makes the stored copy of `id` whole again from an upload of the same content: a
  /// damaged or missing manifest is rewritten, damaged files are replaced.
  absl::Status RepairStored(const std::string& id, PendingUpload& up, const StoredIdentity& who);

  StoreContext& ctx_;
  SceneCatalog& catalog_;
  LoadBudget& budget_;
  SceneLoader& loader_;
  std::mutex manifest_mu_;  // one writer of a manifest at a time
};

}  // namespace srdh::service
