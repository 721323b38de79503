// One stored scene in memory: its published snapshot and the counters of its recent
// versions, its ray set (store/ray_reservoir.h), what it was loaded from, and its rebuild
// history. Shared by the calls, rebuilds and polls that hold it; the store evicts it only
// when none does.
#pragma once

#include <atomic>
#include <chrono>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/ray.h"
#include "core/trace/trace.h"
#include "engine/snapshot.h"
#include "engine/stats.h"
#include "engine/stats_report.h"
#include "store/layout.h"
#include "store/manifest.h"
#include "store/posix_file.h"
#include "store/ray_reservoir.h"

namespace srdh::service {

/// A finished rebuild, for GetStats' history.
struct RebuildRecord {
  std::string job_id;
  uint64_t version = 0;
  int phase = kPhaseQueued;  ///< kPhase* (engine/stats_report.h)
  uint64_t ray_set_size = 0;
  double build_ms = 0;
  double predicted_step_reduction = 0;
  std::string error;
};

/// Versions whose counters GetStats and /metrics keep per scene (older ones are dropped,
/// so a rebuild loop cannot grow the tables or the Prometheus label set without bound).
inline constexpr size_t kStatsVersionsKept = 8;

/// What a scene's entry was loaded from, fixed before the entry is shared.
struct SceneContent {
  std::vector<StoredFile> files;
  std::string main_file;  ///< empty for a raw-triangle upload
  /// The manifest's generation this entry was loaded from, and the version its first
  /// snapshot serves as.
  std::string generation;
  uint64_t first_version = 1;
  /// The loaders' warnings, as the client sees them (its own file names).
  std::vector<std::string> warnings;
};

class SceneEntry {
 public:
  SceneEntry(std::string id, std::string name, ScenePaths paths, SceneContent content, std::string replica = "local", uint64_t ray_cap = 65536);

  const std::string& id() const { return id_; }
  const std::string& name() const { return name_; }
  /// Its directory in the store, and every path in it.
  const std::string& dir() const { return paths_.dir(); }
  const ScenePaths& paths() const { return paths_; }
  const SceneContent& content() const { return content_; }
  const std::vector<std::string>& warnings() const { return content_.warnings; }
  const std::string& generation() const { return content_.generation; }
  uint64_t first_version() const { return content_.first_version; }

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

  /// The ray set (store/ray_reservoir.h); the calls below are its own, named as callers know them.
  RayReservoir& ray_set() { return rays_; }
  const RayReservoir& ray_set() const { return rays_; }
  absl::StatusOr<uint64_t> AddRays(std::span<const Ray> rays, uint64_t cap) { return rays_.Add(rays, cap); }
  absl::StatusOr<uint64_t> AddRaysDurably(std::span<const Ray> rays, uint64_t cap) { return rays_.AddDurably(rays, cap); }
  /// Marks the entry deleted: its ray set is never written again.
  void MarkDeleted() { rays_.MarkDeleted(); }
  bool Deleted() const { return rays_.Deleted(); }
  absl::Status PersistRaySet() { return rays_.Persist(); }
  std::vector<Ray> RaySetCopy() const { return rays_.Copy(); }
  uint64_t RaySetSize() const { return rays_.Size(); }
  uint64_t LocalRaySetSize() const { return rays_.LocalSize(); }
  uint64_t CountOtherParts() { return rays_.CountOtherParts(); }
  std::vector<Ray> MergedRaySet(std::vector<std::string>* skipped = nullptr) { return rays_.Merged(skipped); }
  uint64_t RaysSinceBuild() const { return rays_.SinceBuild(); }
  void MarkBuilt() { rays_.MarkBuilt(); }
  absl::Status LoadRaySet() { return rays_.Load(); }

  void AddRebuildRecord(RebuildRecord r);
  std::vector<RebuildRecord> Rebuilds() const;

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
  const std::string id_, name_;
  const ScenePaths paths_;
  const SceneContent content_;
  std::atomic<int64_t> last_used_{0};
  std::atomic<int> default_precision_{-1};  // -1: the server's
  std::mutex publish_mu_;                   // PublishIfNewer's compare and swap
  // The published snapshot. A mutex held only for the pointer copy, not std::atomic<shared_ptr>:
  // libstdc++ 12's atomic<shared_ptr> load releases its lock bit with relaxed order, which
  // ThreadSanitizer reports as a race with the next store (concurrency_test, --tsan).
  mutable std::mutex snapshot_mu_;
  std::shared_ptr<const SceneSnapshot> snapshot_;
  mutable std::mutex mu_;  // guards history_ and rebuilds_
  std::vector<std::shared_ptr<VersionStats>> history_;
  std::vector<RebuildRecord> rebuilds_;
  mutable std::mutex stamp_mu_;  // guards manifest_stamp_ only
  FileStamp manifest_stamp_;
  RayReservoir rays_;
};

}  // namespace srdh::service
