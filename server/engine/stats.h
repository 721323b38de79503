// Query statistics per scene, tree version and tree: lock-free counters the query path
// bumps once per batch, and a latency histogram.
#pragma once

#include <array>
#include <atomic>
#include <cstdint>
#include <mutex>
#include <optional>
#include <string>

#include "engine/tree_id.h"

namespace srdh::service {

/// Log-linear latency buckets (8 per power of two of microseconds), enough for p50/p90/p99
/// within 10%.
class LatencyHistogram {
 public:
  void Record(double micros);
  /// The q-quantile in milliseconds (0 when empty).
  double QuantileMs(double q) const;
  /// Values recorded (read-time work: the record path bumps one bucket only).
  uint64_t Count() const;

 private:
  static constexpr int kSub = 8, kOctaves = 40;
  static int Bucket(double micros);
  static double BucketMid(int b);
  std::array<std::atomic<uint64_t>, kSub * kOctaves> counts_{};
};

/// One tree's measured speed on a sample of a scene's ray set.
struct TreeTiming {
  std::string tree, layout;
  double rays_per_second = 0;
  uint64_t sample_rays = 0;
};

/// One tree of one version.
struct TreeCounters {
  std::atomic<uint64_t> queries{0}, rays{0}, occluded{0}, traversal_steps{0}, busy_ns{0}, counted_rays{0};
  std::atomic<uint64_t> wide_nodes{0}, wide_counted_rays{0};  ///< StatsMode::kExact on the wide layouts
  LatencyHistogram latency;
  /// Latency by the batch's size: up to kBatchClasses[i] rays (the last: any larger).
  static constexpr std::array<uint64_t, 4> kBatchClasses = {256, 4096, 65536, ~0ull};
  std::array<LatencyHistogram, kBatchClasses.size()> latency_by_batch;

  void RecordWide(uint64_t ray_count, uint64_t nodes) {
    wide_counted_rays.fetch_add(ray_count, std::memory_order_relaxed);
    wide_nodes.fetch_add(nodes, std::memory_order_relaxed);
  }

  /// `counted`: whether the batch ran on the counted (binary) path, whose steps these are.
  void Record(uint64_t ray_count, uint64_t occluded_count, uint64_t steps, uint64_t nanos, bool counted = true) {
    if (counted) counted_rays.fetch_add(ray_count, std::memory_order_relaxed);
    queries.fetch_add(1, std::memory_order_relaxed);
    rays.fetch_add(ray_count, std::memory_order_relaxed);
    occluded.fetch_add(occluded_count, std::memory_order_relaxed);
    traversal_steps.fetch_add(steps, std::memory_order_relaxed);
    busy_ns.fetch_add(nanos, std::memory_order_relaxed);
    latency.Record(nanos / 1000.0);
    int c = 0;
    while (ray_count > kBatchClasses[c]) ++c;
    latency_by_batch[c].Record(nanos / 1000.0);
  }
};

/// Counters of one tree version; a snapshot holds its own, so the query path never looks
/// anything up.
/// The step reduction a rebuild bought, observed on live traffic: the sampled rays of each
/// query (--sample-traffic, or a request's sample_fraction) traced counted on the SRDH tree and
/// on the SAH tree under its best fixed order, whatever tree answered the query. Kept in
/// total, and in windows of `window` rays: the first window is the baseline that later
/// windows are compared with, so that drift is measured against what the tree did on live
/// traffic, not against its (optimistic) training prediction.
class ObservedSteps {
 public:
  static constexpr uint64_t kMaxRays = 1u << 22;  ///< per version: the cost stays bounded

  void Add(uint64_t rays, uint64_t srdh, uint64_t sah, uint64_t window) {
    std::lock_guard<std::mutex> lock(mu_);
    rays_ += rays, srdh_ += srdh, sah_ += sah;
    w_rays_ += rays, w_srdh_ += srdh, w_sah_ += sah;
    if (w_rays_ >= window && w_sah_ > 0) {
      last_window_ = 1.0 - double(w_srdh_) / double(w_sah_);
      if (!has_baseline_) baseline_ = last_window_, has_baseline_ = true;
      ++windows_;
      w_rays_ = w_srdh_ = w_sah_ = 0;
    }
  }
  uint64_t Rays() const { std::lock_guard<std::mutex> lock(mu_); return rays_; }
  /// 1 - srdh / sah over every observed ray; 0 while nothing was observed.
  double Reduction() const {
    std::lock_guard<std::mutex> lock(mu_);
    return sah_ ? 1.0 - double(srdh_) / double(sah_) : 0.0;
  }
  /// The drop from the first window's reduction to the latest window's, once there are two.
  std::optional<double> Drift() const {
    std::lock_guard<std::mutex> lock(mu_);
    if (windows_ < 2) return std::nullopt;
    return baseline_ - last_window_;
  }
  double Baseline() const { std::lock_guard<std::mutex> lock(mu_); return baseline_; }
  double LastWindow() const { std::lock_guard<std::mutex> lock(mu_); return last_window_; }

 private:
  mutable std::mutex mu_;
  uint64_t rays_ = 0, srdh_ = 0, sah_ = 0, w_rays_ = 0, w_srdh_ = 0, w_sah_ = 0, windows_ = 0;
  bool has_baseline_ = false;
  double baseline_ = 0, last_window_ = 0;
};

struct VersionStats {
  explicit VersionStats(uint64_t v) : version(v) {}
  const uint64_t version;
  /// One set of counters per tree (every kind of a tree adds to its tree's).
  TreeCounters& of(TreeId t) { return trees[static_cast<size_t>(t)]; }
  const TreeCounters& of(TreeId t) const { return trees[static_cast<size_t>(t)]; }
  std::array<TreeCounters, kTreeIdCount> trees;
  ObservedSteps observed;
};

}  // namespace srdh::service
