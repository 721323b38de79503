// Scenes, their ray sets and their trees: content-addressed on disk (store/layout.h names
// every path), immutable snapshots in memory. SceneStore is the one face the server calls;
// its parts, each owning its state: the catalog with eviction (store/scene_catalog.h), the
// load budget (store/load_budget.h), loading (store/scene_load.h), what changes a stored copy
// (store/scene_commit.h: uploads, repairs, deletes, default precisions), the poll of what
// other replicas did (store/store_poll.h), and here the replica's name lease.
#pragma once

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/bvh/node.h"
#include "core/embree/embree_scene.h"
#include "core/ray.h"
#include "core/scene/file_source.h"
#include "core/scene/scene.h"
#include "core/trace/trace.h"
#include "engine/snapshot.h"
#include "engine/stats.h"
#include "store/file_lock.h"
#include "store/layout.h"
#include "store/limits.h"
#include "store/manifest.h"
#include "store/posix_file.h"
#include "store/scene_entry.h"
#include "store/upload.h"

namespace srdh::service {

/// The replicas that share a data directory: what one replica calls itself there,
/// and whether it loads stored scenes before it serves.
struct StoreOptions {
  /// This replica's name in the store: its part of each ray set is rays/<replica>.rays, its
  /// staging area staging/<replica>/. Replicas sharing a directory need different names
  /// (srdh-server's default is the host name, which a StatefulSet keeps per pod).
  std::string replica = "local";
  /// At Open, load every stored scene that fits in the memory budget; the rest (and all
  /// of them without it) load on their first query.
  bool preload = true;
  /// A stored SRDH tree is collapsed to its wide layout for the scene's ray set (the
  /// ray-aware collapse, as its rebuild collapsed it); false: greedily by area.
  bool wide_for_rays = true;
};

/// What a poll of the store found (SceneStore::Poll).
struct PollResult {
  std::vector<std::string> added;    ///< scenes another replica stored
  std::vector<std::string> removed;  ///< scenes another replica deleted (dropped here)
  std::vector<std::pair<std::string, uint64_t>> new_versions;  ///< stored trees now serving here
  /// Every scene in the store now, sorted (what the replicas' rebuild requests are looked
  /// for in: server/replica/rebuild_claim.h).
  std::vector<std::string> stored;
};

class SceneCatalog;
class LoadBudget;
class SceneLoader;
class SceneWriter;
class StorePoller;
struct StoreContext;

class SceneStore {
 public:
  SceneStore(std::string data_dir, ServerLimits limits, StoreOptions options = {});
  ~SceneStore();
  SceneStore(const SceneStore&) = delete;
  SceneStore& operator=(const SceneStore&) = delete;

  /// Creates the layout, removes this replica's torn uploads, lists every stored scene, and
  /// (with preload) loads those that fit in the memory budget, each checked against its
  /// content hash. Returns how many scenes were loaded; Stored() says how many there are.
  absl::StatusOr<size_t> Open();
  /// Scans the store for what other replicas did: new scenes (loaded if they fit in the
  /// budget without evicting another), deleted scenes, newer stored trees, changed default
  /// precisions and the other parts of each ray set.
  PollResult Poll();
  /// Loads the scene's stored SRDH tree and publishes it if it is newer than the serving
  /// version; returns the version serving afterwards.
  absl::StatusOr<uint64_t> LoadStoredTree(SceneEntry& entry);

  absl::StatusOr<std::unique_ptr<PendingUpload>> StartUpload();
  /// Hashes, loads and validates the upload, builds its trees, and makes it durable (fsync,
  /// rename). The same content again returns the stored entry with `already_stored`.
  absl::StatusOr<std::shared_ptr<SceneEntry>> Commit(std::unique_ptr<PendingUpload> upload, bool* already_stored,
                                                      const LoadCancel& cancelled = nullptr);

  /// A stored scene, loaded now if it is not in memory (evicting the least recently used
  /// scenes that no call holds, when the budget asks). NOT_FOUND for an id not stored.
  /// Loads of different scenes run side by side, each within the memory it reserved from
  /// the budget; a second load of the same scene waits for the first. `cancelled` stops the
  /// wait and the load (CANCELLED).
  absl::StatusOr<std::shared_ptr<SceneEntry>> Get(const std::string& id, const LoadCancel& cancelled = nullptr);
  /// The scene if it is in memory now, never loading it; nullptr otherwise.
  std::shared_ptr<SceneEntry> Find(const std::string& id) const;
  /// Whether the scene is stored (as of the last scan) or in memory.
  bool Has(const std::string& id) const;
  /// The scenes in memory.
  std::vector<std::shared_ptr<SceneEntry>> List() const;
  /// Every stored scene as of the last scan: id, name, and its entry if in memory.
  struct Listed {
    std::string id, name;
    std::shared_ptr<SceneEntry> loaded;
  };
  std::vector<Listed> Catalog() const;
  size_t Stored() const;
  const std::string& replica() const;
  const std::string& data_dir() const { return layout().root(); }
  /// Every path in the data directory.
  const StoreLayout& layout() const;
  uint64_t Loads() const;
  uint64_t Evictions() const;
  absl::Status Delete(const std::string& id, const LoadCancel& cancelled = nullptr);
  /// Replaces the scene's default precision, durably (its manifest is rewritten atomically)
  /// before in memory.
  absl::Status SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p);

  const ServerLimits& limits() const;
  /// Bytes of every stored scene's snapshot (scene and trees) and ray set: what
  /// --memory-budget-mib bounds.
  uint64_t MemoryInUse() const;
  /// Bytes reserved now by loads in progress (part of the budget, not yet in MemoryInUse).
  uint64_t Reserved() const;
  /// Stops every load in progress and every later one (CANCELLED): the server is stopping.
  void CancelLoads();

 private:
  /// Takes this replica's name in the data directory (replicas/<replica>.lock) and clears its
  /// staging area of uploads torn by a crash.
  absl::Status TakeReplicaName();
  /// Every stored scene with a readable manifest, listed in the catalog.
  std::vector<std::string> ScanStored();
  const std::unique_ptr<StoreContext> ctx_;
  const std::unique_ptr<SceneCatalog> catalog_;
  const std::unique_ptr<LoadBudget> budget_;
  const std::unique_ptr<SceneLoader> loader_;
  const std::unique_ptr<SceneWriter> writer_;
  const std::unique_ptr<StorePoller> poller_;
  std::optional<FileLock> name_lease_;  // replicas/<replica>.lock: one running server per name
};

}  // namespace srdh::service
