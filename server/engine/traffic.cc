#include "engine/traffic.h"

#include <algorithm>
#include <atomic>

#include "core/bvh/traverse.h"
#include "core/trace/trace.h"
#include "core/util/hash.h"

namespace srdh::service {

std::vector<Ray> SampleRays(std::span<const Ray> rays, double fraction) {
  std::vector<Ray> sample;
  if (!(fraction > 0) || rays.empty()) return sample;
  static std::atomic<uint64_t> calls{0};
  uint64_t salt = SplitMix64(calls.fetch_add(1, std::memory_order_relaxed) + 0x5a17);
  double p = std::min(1.0, fraction);
  for (size_t i = 0; i < rays.size(); ++i)
    if (static_cast<double>(SplitMix64(salt ^ i) >> 11) * 0x1p-53 < p) sample.push_back(rays[i]);
  return sample;
}

void ObserveSteps(const SceneSnapshot& snap, std::span<const Ray> sample, uint64_t window_rays) {
  if (!snap.srdh || !snap.stats || sample.empty()) return;
  ObservedSteps& o = snap.stats->observed;
  if (o.Rays() >= ObservedSteps::kMaxRays) return;
  std::vector<uint8_t> occ(sample.size());
  uint64_t srdh = TraceOccluded(*snap.srdh, *snap.scene, sample, {.kernel = Kernel::kStored, .threads = 1}, occ.data()).counters.traversal_steps;
  uint64_t sah = TraceOccluded(*snap.sah, *snap.scene, sample, {.kernel = snap.sah_kernel, .threads = 1}, occ.data()).counters.traversal_steps;
  o.Add(sample.size(), srdh, sah, window_rays);
}

}  // namespace srdh::service
