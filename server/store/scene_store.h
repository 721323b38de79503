// Scenes, their ray sets and their trees: content-addressed on disk, immutable snapshots in
// memory.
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
#include <random>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/bvh/node.h"
#include "core/embree/embree_scene.h"
#include "core/trace.h"
#include "core/ray.h"
#include "core/scene/file_source.h"
#include "core/scene/scene.h"
#include "engine/snapshot.h"
#include "store/limits.h"
#include "engine/stats.h"
#include "store/store_lease.h"

namespace srdh::service {

/// A file of an upload, as stored.
struct StoredFile {
  std::string path;
  uint64_t size = 0;
};

/// A stored scene's manifest.json: its name, main file and files.
struct Manifest {
  std::string name, main_file;
  std::vector<StoredFile> files;
  std::optional<Precision> precision;  ///< the scene's default precision, when its upload set one
  /// Which upload stored it: a random token made when the content is stored anew, so that a
  /// delete followed by an upload of the same content is seen by every replica as both.
  /// Empty in manifests written before it existed.
  std::string generation;
  /// The version its first tree serves as: above every version a deleted earlier
  /// generation of the same id served, so that a version never names two trees.
  uint64_t first_version = 1;
};
/// Parses a manifest, checking every field's type and every path; DATA_LOSS naming the
/// fault otherwise. `id` is the directory it was found in.
absl::StatusOr<Manifest> ParseManifest(const std::string& text, const std::string& id);

/// A finished rebuild, for GetStats' history.
struct RebuildRecord {
  std::string job_id;
  uint64_t version = 0;
  int phase = 0;  ///< srdh.v1.Phase
  uint64_t ray_set_size = 0;
  double build_ms = 0;
  double predicted_step_reduction = 0;
  std::string error;
};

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
};

/// Whether `name` may name a replica: 1-64 of [A-Za-z0-9._-], not starting with '.'.
bool ValidReplicaName(const std::string& name);

/// A file's modification time and size, to notice another replica's write.
struct FileStamp {
  int64_t mtime_ns = -1;
  uint64_t size = 0;
  uint64_t inode = 0, device = 0;  ///< an atomic rename gives the file a new inode
  bool operator==(const FileStamp&) const = default;
};
FileStamp StampOf(const std::string& path);

class SceneEntry {
 public:
  SceneEntry(std::string id, std::string name, std::string dir, std::string replica = "local", uint64_t ray_cap = 65536)
      : id_(std::move(id)), name_(std::move(name)), dir_(std::move(dir)), replica_(std::move(replica)), ray_cap_(ray_cap) {
    Touch();
  }

  const std::string& id() const { return id_; }
  const std::string& name() const { return name_; }
  const std::string& dir() const { return dir_; }

  /// The precision of this scene's queries that do not say; nullopt: the server's --precision.
  std::optional<Precision> DefaultPrecision() const {
    int p = default_precision_.load(std::memory_order_relaxed);
    return p < 0 ? std::nullopt : std::optional<Precision>(static_cast<Precision>(p));
  }
  void SetDefaultPrecisionInMemory(std::optional<Precision> p) {
    default_precision_.store(p ? static_cast<int>(*p) : -1, std::memory_order_relaxed);
  }

  std::shared_ptr<const SceneSnapshot> Snapshot() const {
    std::lock_guard<std::mutex> lock(snapshot_mu_);
    return snapshot_;
  }
  void Publish(std::shared_ptr<const SceneSnapshot> s);
  /// Publishes `s` only if its version is newer than the one serving (a tree another replica
  /// stored, met by a poll, never replaces a newer one); returns whether it did.
  bool PublishIfNewer(std::shared_ptr<const SceneSnapshot> s);
  /// Marks the scene used now (least recently used scenes are evicted first).
  void Touch() { last_used_.store(std::chrono::steady_clock::now().time_since_epoch().count(), std::memory_order_relaxed); }
  int64_t LastUsed() const { return last_used_.load(std::memory_order_relaxed); }
  /// Every version's counters, oldest first.
  std::vector<std::shared_ptr<VersionStats>> History() const;

  /// Reservoir sampling (Vitter's algorithm R) into a set of at most `cap` rays; returns the
  /// set's size. In memory only: PersistRaySet writes it. NOT_FOUND once deleted.
  absl::StatusOr<uint64_t> AddRays(std::span<const Ray> rays, uint64_t cap);
  /// All or nothing: the rays are sampled into a copy of the set, the copy is written
  /// (temp file, fsync, rename), and only then does it replace the set in memory.
  absl::StatusOr<uint64_t> AddRaysDurably(std::span<const Ray> rays, uint64_t cap);
  /// Marks the entry deleted: later AddRays and PersistRaySet answer NOT_FOUND and write
  /// nothing (a stream left open across a delete must not bring its rays back).
  void MarkDeleted();
  bool Deleted() const;
  /// Writes the ray set atomically (temp file, fsync, rename) if it changed since last time.
  absl::Status PersistRaySet();
  /// This replica's part of the ray set.
  std::vector<Ray> RaySetCopy() const;
  /// The ray set across replicas: this replica's part and the others' as of the last count
  /// (CountOtherParts), at most the cap.
  uint64_t RaySetSize() const;
  /// This replica's part only (what its memory holds).
  uint64_t LocalRaySetSize() const;
  /// Counts the rays of the other replicas' parts in the store now.
  uint64_t CountOtherParts();
  /// The merged ray set: this replica's part and every other replica's part in the store,
  /// each a uniform sample of what its replica was sent; over the cap, each part gives rays
  /// in proportion to the rays its replica was sent, so the result is a uniform sample of
  /// all of them. Parts that cannot be read are skipped and named in `skipped`.
  std::vector<Ray> MergedRaySet(std::vector<std::string>* skipped = nullptr);
  /// Rays offered since the last successful rebuild.
  uint64_t RaysSinceBuild() const { return rays_since_build_.load(); }
  void MarkBuilt() { rays_since_build_ = 0; }
  absl::Status LoadRaySet();

  void AddRebuildRecord(RebuildRecord r);
  std::vector<RebuildRecord> Rebuilds() const;

  std::vector<std::string> warnings;
  std::vector<StoredFile> files;
  std::string main_file;
  /// The manifest's generation this entry was loaded from, and the version its first
  /// snapshot serves as (both set before it is shared).
  std::string generation;
  uint64_t first_version = 1;
  /// manifest.json's stamp when it was last read (a change is another replica's new default
  /// precision, or a delete and a new upload of the same content: another generation).
  FileStamp ManifestStamp() const {
    std::lock_guard<std::mutex> lock(stamp_mu_);
    return manifest_stamp_;
  }
  void SetManifestStamp(FileStamp s) {
    std::lock_guard<std::mutex> lock(stamp_mu_);
    manifest_stamp_ = s;
  }
  /// Whether the scene's directory still holds this entry's generation.
  bool SameGeneration() const;

 private:
  /// Writes this replica's part and its count of rays sent (rays/<replica>.rays, .seen).
  absl::Status WritePart(std::span<const Ray> set, uint64_t seen);
  std::string PartPath(const std::string& replica, const char* ext) const;
  const std::string id_, name_, dir_, replica_;
  const uint64_t ray_cap_;
  std::atomic<int64_t> last_used_{0};
  std::atomic<uint64_t> other_rays_{0};  // rays in other replicas' parts at the last count
  std::mutex publish_mu_;                // PublishIfNewer's compare and swap
  // The published snapshot. A mutex held only for the pointer copy, not std::atomic<shared_ptr>:
  // libstdc++ 12's atomic<shared_ptr> load releases its lock bit with relaxed order, which
  // ThreadSanitizer reports as a race with the next store (concurrency_test, --tsan).
  mutable std::mutex snapshot_mu_;
  std::shared_ptr<const SceneSnapshot> snapshot_;
  mutable std::mutex mu_;  // guards everything below
  std::vector<std::shared_ptr<VersionStats>> history_;
  std::vector<Ray> ray_set_;
  uint64_t rays_seen_ = 0;
  std::mt19937_64 rng_{0x5eed};
  std::atomic<uint64_t> rays_since_build_{0};
  std::atomic<int> default_precision_{-1};  // -1: the server's
  bool dirty_ = false;
  std::vector<RebuildRecord> rebuilds_;
  bool deleted_ = false;
  mutable std::mutex stamp_mu_;  // guards manifest_stamp_ only (never held with mu_)
  FileStamp manifest_stamp_;
  int durable_writes_ = 0;                   // AddRaysDurably writes in progress
  std::vector<Ray> traffic_during_write_;    // rays sampled by AddRays meanwhile
  std::mutex persist_mu_;  // one writer of rayset.rays at a time, in order
};

/// Versions whose counters GetStats and /metrics keep per scene (older ones are dropped,
/// so a rebuild loop cannot grow the tables or the Prometheus label set without bound).
inline constexpr size_t kStatsVersionsKept = 8;

/// An upload in progress: files stream into a private staging directory; nothing is visible
/// until Commit, which renames the finished directory into place.
class PendingUpload {
 public:
  ~PendingUpload();
  /// The header: which files follow (checked against the limits first).
  absl::Status Begin(const std::string& main_file, std::vector<StoredFile> files, const std::string& name);
  absl::Status BeginRaw(std::string positions, std::string indices, const std::string& name);
  /// The scene's default precision (UploadHeader.default_precision); for content already
  /// stored, it replaces the stored default.
  void SetDefaultPrecision(std::optional<Precision> p) { precision_ = p; }
  /// The next bytes of `path`, which must be the current or the next file of the header.
  absl::Status Append(const std::string& path, const std::string& data);

 private:
  friend class SceneStore;
  PendingUpload(std::string root, const ServerLimits& limits)
      : staging_(root + "/files"), root_(std::move(root)), limits_(limits) {}
  absl::Status CloseCurrent();
  /// Empty files need no data chunk: creates them and moves past them.
  void SkipEmptyFiles();
  std::string staging_;  ///< the files/ directory the upload writes into
  std::string root_;     ///< its parent, removed whole when the upload fails
  const ServerLimits& limits_;
  std::string name_, main_file_;
  std::vector<StoredFile> files_;
  size_t current_ = 0;      ///< index of the file being written
  uint64_t written_ = 0;    ///< bytes of the current file so far
  int fd_ = -1;
  bool raw_ = false, begun_ = false;
  std::optional<Precision> precision_;
};

/// What a poll of the store found (SceneStore::Poll).
struct PollResult {
  std::vector<std::string> added;    ///< scenes another replica stored
  std::vector<std::string> removed;  ///< scenes another replica deleted (dropped here)
  std::vector<std::pair<std::string, uint64_t>> new_versions;  ///< stored trees now serving here
  /// Scenes with a rebuild asked for (rebuild.wanted) whose lease no one holds: the replica
  /// that asked died or stopped before it finished.
  std::vector<std::string> orphaned_rebuilds;
};

/// In a scene's directory: a rebuild asked for and not finished, and the lease of its builder.
inline constexpr const char* kRebuildWanted = "rebuild.wanted";
inline constexpr const char* kRebuildLease = "rebuild.lease";

/// What a repaired manifest keeps of the stored scene: its name, default precision,
/// generation and first version.
struct StoredIdentity {
  std::string name;
  std::optional<Precision> precision;
  std::string generation;
  uint64_t first_version = 1;
};


class SceneStore {
 public:
  SceneStore(std::string data_dir, ServerLimits limits, StoreOptions options = {})
      : data_dir_(std::move(data_dir)), limits_(limits), options_(std::move(options)) {}

  /// Creates the layout, removes this replica's torn uploads, lists every stored scene, and
  /// (with preload) loads those that fit in the memory budget, each checked against its
  /// content hash. Returns how many scenes were loaded; Stored() says how many there are.
  absl::StatusOr<size_t> Open();
  /// Scans the store for what other replicas did: new scenes (loaded if they fit in the
  /// budget without evicting another), deleted scenes, newer stored trees, changed default
  /// precisions, the other parts of each ray set, and rebuilds left without a builder.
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
  const std::string& data_dir() const { return data_dir_; }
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
  LoadLimits LoadLimitsFor(uint64_t reserved, const LoadCancel& cancelled) const;
  /// `phases`, if given, receives where the time went ("hash 88, parse 216, ...", ms).
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadEntry(const std::string& id, const std::string& dir, const Manifest& manifest, double* ms,
                                                        const LoadLimits& limits, std::string* phases = nullptr);
  /// Drops `e` from memory if it is still the entry held for its id (a stale generation).
  void DropStale(const std::shared_ptr<SceneEntry>& e);
  /// Makes the stored copy of `id` whole again from an upload of the same content: a
  /// damaged or missing manifest is rewritten, damaged files are replaced.
  absl::Status RepairStored(const std::string& id, PendingUpload& up, const struct StoredIdentity& who);
  /// Loads a stored scene into memory (its LockLoad held), evicting for it if need be.
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadLazily(const std::string& id, bool may_evict, const LoadCancel& cancelled = nullptr);
  /// Drops the least recently used scene in memory that no call holds, other than `keep`,
  /// its ray set part written first; false when there is none.
  bool EvictOne(const std::string& keep);
  std::string SceneDir(const std::string& id) const;
  std::string StagingDir() const;
  std::string data_dir_;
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
  std::optional<StoreLease> name_lease_;  // replicas/<replica>.lock: one running server per name
  std::atomic<uint64_t> upload_counter_{0};
};

/// Where a scene's newest SRDH tree is stored (core/bvh/tree_file.h), in its directory.
inline constexpr const char* kTreeFile = "srdh.tree";
/// Its SAH tree, in the same format (version 1).
inline constexpr const char* kSahTreeFile = "sah.tree";
/// Writes the snapshot's SRDH tree with its version into the scene's directory.
absl::Status StoreTree(const SceneEntry& entry, const SceneSnapshot& snap);

/// Where a deleted scene's highest version is kept (data/tombstones/<id>), so that the
/// same content stored again continues above it.
inline constexpr const char* kTombstones = "tombstones";

/// Most files in one upload.
inline constexpr size_t kMaxUploadFiles = 4096;

}  // namespace srdh::service
