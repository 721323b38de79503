// Inside the store (server/store/*.cc only): finding a scene and loading a stored one into
// memory, within the memory budget (evicting for it when a call asks), checked against its
// content hash, with its stored trees and ray set part.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "store/load_budget.h"
#include "store/manifest.h"
#include "store/scene_catalog.h"
#include "store/scene_entry.h"
#include "store/store_context.h"

namespace srdh::service {

class SceneLoader {
 public:
  SceneLoader(StoreContext& ctx, SceneCatalog& catalog, LoadBudget& budget) : ctx_(ctx), catalog_(catalog), budget_(budget) {}

  /// SceneStore::Get: the scene in memory (a stale generation dropped first), or loaded now.
  absl::StatusOr<std::shared_ptr<SceneEntry>> Get(const std::string& id, const LoadCancel& cancelled);
  /// Loads a stored scene into memory, its load lock held by the caller. With `may_evict`, the
  /// least recently used scenes no call holds are evicted for it; without, it loads only into
  /// what is free.
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadLazily(const std::string& id, bool may_evict, const LoadCancel& cancelled = nullptr);
  /// SceneStore::LoadStoredTree.
  absl::StatusOr<uint64_t> LoadStoredTree(SceneEntry& entry);

 private:
  /// The entry held for `id` if its manifest still names its generation; nullptr when it was
  /// stale (dropped) or is not in memory; NOT_FOUND when the scene was deleted.
  absl::StatusOr<std::shared_ptr<SceneEntry>> Current(const std::shared_ptr<SceneEntry>& held, const std::string& id);
  /// One try at loading: the loader's limits for `reserved` bytes; bad_alloc and loader
  /// exceptions as statuses. `phases` receives where the time went ("hash 88, parse 216", ms).
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadEntry(const std::string& id, const Manifest& manifest, double* ms, const LoadLimits& limits,
                                                        std::string* phases);
  absl::StatusOr<std::shared_ptr<SceneEntry>> TryLoad(const std::string& id, const absl::StatusOr<Manifest>& manifest, uint64_t bytes,
                                                      uint64_t reserved, const LoadCancel& cancelled, double* ms, std::string* phases);
  StoreContext& ctx_;
  SceneCatalog& catalog_;
  LoadBudget& budget_;
};

}  // namespace srdh::service
