// Scenes, their ray sets and their trees: content-addressed on disk (store/layout.h names
// every path), immutable snapshots in memory. The catalog: every stored scene, those in
// memory loaded lazily within a memory budget and evicted least recently used; uploads,
// deletes, default precisions, and what a poll finds that other replicas did.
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

class SceneStore {
 public:
  SceneStore(std::string data_dir, ServerLimits limits, StoreOptions options = {})
      : layout_(std::move(data_dir)), limits_(limits), options_(std::move(options)) {}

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
  const std::string& replica() const { return options_.replica; }
  const std::string& data_dir() const { return layout_.root(); }
  /// Every path in the data directory.
  const StoreLayout& layout() const { return layout_; }
  uint64_t Loads() const { return loads_.load(); }
  uint64_t Evictions() const { return evictions_.load(); }
  absl::Status Delete(const std::string& id, const LoadCancel& cancelled = nullptr);
  /// Replaces the scene's default precision, durably (its manifest is rewritten atomically)
  /// before in memory.
  absl::Status SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p);

  const ServerLimits& limits() const { return limits_; }
  /// Bytes of every stored scene's snapshot (scene and trees) and ray set: what
  /// --memory-budget-mib bounds.
  uint64_t MemoryInUse() const;
  /// Bytes reserved now by loads in progress (part of the budget, not yet in MemoryInUse).
  uint64_t Reserved() const;
  /// Stops every load in progress and every later one (CANCELLED): the server is stopping.
  void CancelLoads() { stopping_ = true; }

 private:
  class Reservation;
  struct LoadSlot;
  struct LoadGuard;
  /// Waits (until `cancelled`) to be the one loader of `id`.
  absl::StatusOr<LoadGuard> LockLoad(const std::string& id, const LoadCancel& cancelled);
  /// `cancelled`, or the server stopping.
  LoadCancel CancelOf(const LoadCancel& cancelled) const;
  /// What a loader may use: the bytes it reserved, the triangle, node and texture limits.
  /// The loader's limits for a load holding `reserved` bytes of the budget, of a scene whose
  /// upload is `upload_bytes` long (what it may expand to: ServerLimits::TriangleAllowance).
  LoadLimits LoadLimitsFor(uint64_t reserved, const LoadCancel& cancelled, uint64_t upload_bytes) const;
  /// `phases`, if given, receives where the time went ("hash 88, parse 216, ...", ms).
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadEntry(const std::string& id, const Manifest& manifest, double* ms, const LoadLimits& limits,
                                                        std::string* phases = nullptr);
  /// A new entry for a scene of this store.
  std::shared_ptr<SceneEntry> NewEntry(const std::string& id, const std::string& name, SceneContent content) const;
  /// Drops `e` from memory if it is still the entry held for its id (a stale generation).
  void DropStale(const std::shared_ptr<SceneEntry>& e);
  /// Makes the stored copy of `id` whole again from an upload of the same content: a
  /// damaged or missing manifest is rewritten, damaged files are replaced.
  absl::Status RepairStored(const std::string& id, PendingUpload& up, const StoredIdentity& who);
  /// Loads a stored scene into memory (its LockLoad held), evicting for it if need be.
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadLazily(const std::string& id, bool may_evict, const LoadCancel& cancelled = nullptr);
  /// Drops the least recently used scene in memory that no call holds, other than `keep`,
  /// its ray set part written first; false when there is none.
  bool EvictOne(const std::string& keep);
  const StoreLayout layout_;
  ServerLimits limits_;
  const StoreOptions options_;
  mutable std::mutex mu_;
  std::map<std::string, std::weak_ptr<LoadSlot>> loading_;  // under mu_: scenes being loaded or uploaded
  uint64_t reserved_ = 0;                                   // under mu_: bytes reserved by loads in progress
  std::condition_variable released_;                        // a reservation was given back
  std::mutex manifest_mu_;  // one writer of a manifest at a time
  std::atomic<bool> stopping_{false};
  std::map<std::string, std::shared_ptr<SceneEntry>> scenes_;  // in memory
  std::map<std::string, std::string> known_;   // id -> name: every stored scene as of the last scan
  struct Broken {
    std::string why;
    FileStamp manifest;  ///< a changed manifest (a repair, another generation) is tried again
  };
  std::map<std::string, Broken> broken_;  // stored scenes that failed to load
  std::atomic<uint64_t> loads_{0}, evictions_{0};
  std::optional<FileLock> name_lease_;  // replicas/<replica>.lock: one running server per name
  std::atomic<uint64_t> upload_counter_{0};
};

}  // namespace srdh::service
