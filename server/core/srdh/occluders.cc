// The occluder split's choice of triangles (occluders.h).
#include "core/srdh/occluders.h"

#include <algorithm>
#include <cmath>

namespace srdh {

OccluderPick PickOccluders(std::span<const uint32_t> rays, const RayHits& hits, uint32_t triangles,
                           const std::function<bool(uint32_t)>& in_node, const OccluderCosts& c) {
  OccluderPick best;
  if (rays.empty() || triangles < 2 || c.max_triangles < 1) return best;
  // (triangle, ray) for every hit inside the node, grouped by triangle.
  std::vector<std::pair<uint32_t, uint32_t>> pairs;
  for (uint32_t k = 0; k < rays.size(); ++k)
    for (uint32_t t : hits.Of(rays[k]))
      if (in_node(t)) pairs.push_back({t, k});
  if (pairs.empty()) return best;
  std::sort(pairs.begin(), pairs.end());
  std::vector<size_t> run_start;  // the runs of one triangle each
  for (size_t i = 0; i < pairs.size(); ++i)
    if (i == 0 || pairs[i].first != pairs[i - 1].first) run_start.push_back(i);
  run_start.push_back(pairs.size());
  const float n = static_cast<float>(rays.size());
  const float per_stop = std::log2(static_cast<float>(triangles)) + 1.0f;
  // Cheap bound: no triangle stops enough rays to pay its own test.
  size_t longest = 0;
  for (size_t r = 0; r + 1 < run_start.size(); ++r) longest = std::max(longest, run_start[r + 1] - run_start[r]);
  if (static_cast<float>(longest) * per_stop <= n * (c.cost_box + c.cost_triangle)) return best;

  std::vector<uint8_t> stopped(rays.size(), 0), taken(run_start.size() - 1, 0);
  std::vector<uint32_t> chosen;
  uint32_t stopped_count = 0;
  const int limit = std::min<int>(c.max_triangles, static_cast<int>(triangles) - 1);
  for (int k = 1; k <= limit; ++k) {
    size_t pick = 0, most = 0;
    for (size_t r = 0; r + 1 < run_start.size(); ++r) {
      if (taken[r]) continue;
      size_t fresh = 0;
      for (size_t i = run_start[r]; i < run_start[r + 1]; ++i) fresh += !stopped[pairs[i].second];
      if (fresh > most) most = fresh, pick = r;
    }
    if (most < static_cast<size_t>(std::max(1, c.min_rays_per_triangle))) break;
    taken[pick] = 1;
    chosen.push_back(pairs[run_start[pick]].first);
    for (size_t i = run_start[pick]; i < run_start[pick + 1]; ++i) {
      stopped_count += !stopped[pairs[i].second];
      stopped[pairs[i].second] = 1;
    }
    const float gain = static_cast<float>(stopped_count) * per_stop - n * (c.cost_box + c.cost_triangle * static_cast<float>(k));
    if (gain > best.gain) best = {chosen, stopped_count, gain};
  }
  return best;
}

}  // namespace srdh
