// Query statistics per scene, tree version and tree: lock-free counters the query path
// bumps once per batch, and a latency histogram.
#pragma once

#include <array>
#include <atomic>
#include <cstdint>
#include <string>

namespace srdh::service {

/// Log-linear latency buckets (8 per power of two of microseconds), enough for p50/p90/p99
/// within 10%.
class LatencyHistogram {
 public:
  void Record(double micros);
  /// The q-quantile in milliseconds (0 when empty).
  double QuantileMs(double q) const;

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
  LatencyHistogram latency;

  /// `counted`: whether the batch ran on the counted (binary) path, whose steps these are.
  void Record(uint64_t ray_count, uint64_t occluded_count, uint64_t steps, uint64_t nanos, bool counted = true) {
    if (counted) counted_rays.fetch_add(ray_count, std::memory_order_relaxed);
    queries.fetch_add(1, std::memory_order_relaxed);
    rays.fetch_add(ray_count, std::memory_order_relaxed);
    occluded.fetch_add(occluded_count, std::memory_order_relaxed);
    traversal_steps.fetch_add(steps, std::memory_order_relaxed);
    busy_ns.fetch_add(nanos, std::memory_order_relaxed);
    latency.Record(nanos / 1000.0);
  }
};

/// Counters of one tree version; a snapshot holds its own, so the query path never looks
/// anything up.
struct VersionStats {
  explicit VersionStats(uint64_t v) : version(v) {}
  const uint64_t version;
  TreeCounters sah, srdh, embree;
};

}  // namespace srdh::service
