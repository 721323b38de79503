#include "engine/traffic.h"

#include <algorithm>
#include <atomic>
#include <cmath>

#include "core/bvh/traverse.h"
#include "core/trace/trace.h"
#include "core/util/hash.h"

namespace srdh::service {

std::vector<Ray> SampleRays(std::span<const Ray> rays, double fraction) {
  std::vector<Ray> sample;
  if (!(fraction > 0) || rays.empty()) return sample;
  static std::atomic<uint64_t> calls{0};
  uint64_t salt = SplitMix64(calls.fetch_add(1, std::memory_order_relaxed) + 0x5a17);
  const double p = std::min(1.0, fraction);
  if (p >= 1) return std::vector<Ray>(rays.begin(), rays.end());
  // Independent draws of probability p, taken as the gaps between the rays drawn: each gap is
  // geometric, floor(ln u / ln(1 - p)) for a uniform u in (0, 1], so the cost is per ray drawn
  // rather than per ray offered (at 1%, a hundredth of a hash per ray).
  const double scale = 1.0 / std::log1p(-p);
  sample.reserve(static_cast<size_t>(p * static_cast<double>(rays.size()) * 1.1) + 16);
  uint64_t draw = 0;
  for (size_t i = 0;; ++i) {
    const double u = static_cast<double>((SplitMix64(salt ^ draw++) >> 11) + 1) * 0x1p-53;  // (0, 1]
    const double gap = std::floor(std::log(u) * scale);
    if (!(gap < static_cast<double>(rays.size() - i))) break;
    i += static_cast<size_t>(gap);
    sample.push_back(rays[i]);
  }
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
