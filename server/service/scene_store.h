// Scenes, their ray sets and their trees: content-addressed on disk, immutable snapshots in
// memory.
#pragma once

#include <atomic>
#include <cstdint>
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
#include "core/rays/ray.h"
#include "core/scene/file_source.h"
#include "core/scene/scene.h"
#include "service/limits.h"
#include "service/stats.h"

namespace srdh::service {

/// One version of a scene's trees. Immutable once published: a query holds a shared_ptr to
/// it for its own duration; a rebuild publishes a new one with one atomic swap.
struct SceneSnapshot {
  std::shared_ptr<const Scene> scene;
  std::shared_ptr<const Bvh> sah;
  std::shared_ptr<const EmbreeScene> embree;
  std::shared_ptr<const Bvh> srdh;   ///< null until a rebuild has published one
  uint64_t version = 1;
  Kernel sah_kernel = Kernel::kFrontToBack;  ///< the SAH tree's best measured fixed order
  std::shared_ptr<const WideTree> sah_wide;   ///< the SAH tree collapsed under sah_kernel
  std::shared_ptr<const WideTree> srdh_wide;  ///< the SRDH tree collapsed (null until a rebuild)
  /// What TREE_AUTO answers with (a srdh.v1.Tree value): Embree until a rebuild has timed
  /// the trees on the ray set, then the fastest.
  int auto_tree = 3;
  std::string auto_reason = "no ray set timed yet: Embree answers until the first rebuild measures the trees";
  std::vector<TreeTiming> timings;   ///< the measurements behind auto_tree
  double sah_build_ms = 0;
  std::shared_ptr<VersionStats> stats;
};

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

class SceneEntry {
 public:
  SceneEntry(std::string id, std::string name, std::string dir) : id_(std::move(id)), name_(std::move(name)), dir_(std::move(dir)) {}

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
  std::vector<Ray> RaySetCopy() const;
  uint64_t RaySetSize() const;
  /// Rays offered since the last successful rebuild.
  uint64_t RaysSinceBuild() const { return rays_since_build_.load(); }
  void MarkBuilt() { rays_since_build_ = 0; }
  absl::Status LoadRaySet();

  void AddRebuildRecord(RebuildRecord r);
  std::vector<RebuildRecord> Rebuilds() const;

  std::vector<std::string> warnings;
  std::vector<StoredFile> files;
  std::string main_file;

 private:
  const std::string id_, name_, dir_;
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

class SceneStore {
 public:
  SceneStore(std::string data_dir, ServerLimits limits) : data_dir_(std::move(data_dir)), limits_(limits) {}

  /// Creates the layout, removes torn uploads, and loads every stored scene (each checked
  /// against its content hash). Returns how many scenes were loaded.
  absl::StatusOr<size_t> Open();

  absl::StatusOr<std::unique_ptr<PendingUpload>> StartUpload();
  /// Hashes, loads and validates the upload, builds its trees, and makes it durable (fsync,
  /// rename). The same content again returns the stored entry with `already_stored`.
  absl::StatusOr<std::shared_ptr<SceneEntry>> Commit(std::unique_ptr<PendingUpload> upload, bool* already_stored);

  absl::StatusOr<std::shared_ptr<SceneEntry>> Get(const std::string& id) const;
  std::vector<std::shared_ptr<SceneEntry>> List() const;
  absl::Status Delete(const std::string& id);
  /// Replaces the scene's default precision, durably (its manifest is rewritten atomically)
  /// before in memory.
  absl::Status SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p);

  const ServerLimits& limits() const { return limits_; }
  /// Bytes of every stored scene's snapshot (scene and trees) and ray set: what
  /// --memory-budget-mib bounds.
  uint64_t MemoryInUse() const;

 private:
  /// What a loader may use now: the memory budget left, the triangle and texture limits.
  LoadLimits LoadLimitsNow() const;
  absl::StatusOr<std::shared_ptr<SceneEntry>> LoadEntry(const std::string& id, const std::string& dir, double* ms);
  std::string data_dir_;
  ServerLimits limits_;
  mutable std::mutex mu_;
  std::mutex load_mu_;  // one upload loads and builds at a time: peak memory stays within the budget
  std::map<std::string, std::shared_ptr<SceneEntry>> scenes_;
  std::atomic<uint64_t> upload_counter_{0};
};

/// The snapshot of a freshly loaded scene: SAH tree, Embree scene, version 1.
absl::StatusOr<std::shared_ptr<SceneSnapshot>> MakeFirstSnapshot(std::shared_ptr<const Scene> scene);

/// Where a scene's newest SRDH tree is stored (core/bvh/tree_file.h), in its directory.
inline constexpr const char* kTreeFile = "srdh.tree";
/// Writes the snapshot's SRDH tree with its version into the scene's directory.
absl::Status StoreTree(const SceneEntry& entry, const SceneSnapshot& snap);

/// Bytes a snapshot holds (scene, trees; Embree's BVH estimated like ours).
uint64_t SnapshotBytes(const SceneSnapshot& s);

/// Bytes the first snapshot of `scene` will hold, estimated before its trees are built.
uint64_t EstimateFirstSnapshotBytes(const Scene& scene);

/// Most files in one upload.
inline constexpr size_t kMaxUploadFiles = 4096;

}  // namespace srdh::service
