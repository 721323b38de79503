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

std::vector<uint32_t> SahClusters(const Bvh& sah, uint32_t triangles, uint32_t max_cluster, uint32_t* clusters) {
  std::vector<uint32_t> of(triangles, 0), count(sah.nodes.size()), first(sah.nodes.size());
  for (size_t i = sah.nodes.size(); i-- > 0;) {  // children follow their parent
    const Node& n = sah.nodes[i];
    first[i] = n.IsLeaf() ? n.offset : first[i + 1];
    count[i] = n.IsLeaf() ? n.count : count[i + 1] + count[n.offset];
  }
  uint32_t next = 0;
  for (std::vector<uint32_t> stack = {0}; !sah.nodes.empty() && !stack.empty();) {
    const uint32_t i = stack.back();
    stack.pop_back();
    if (!sah.nodes[i].IsLeaf() && count[i] > max_cluster) {
      stack.push_back(i + 1);
      stack.push_back(sah.nodes[i].offset);
      continue;
    }
    for (uint32_t k = first[i]; k < first[i] + count[i]; ++k)
      if (const uint32_t t = sah.triangles[k].SceneId(); t < triangles) of[t] = next;
    ++next;
  }
  *clusters = next;
  return of;
}

std::pair<uint32_t, uint32_t> HeaviestCluster(std::span<const uint32_t> rays, const RayHits& hits,
                                              const std::vector<uint32_t>& cluster_of, uint32_t clusters,
                                              const std::function<bool(uint32_t)>& in_node) {
  std::vector<std::pair<uint32_t, uint32_t>> pairs;  // (cluster, ray), each once
  for (uint32_t k = 0; k < rays.size(); ++k)
    for (uint32_t t : hits.Of(rays[k]))
      if (in_node(t)) pairs.push_back({cluster_of[t], k});
  std::sort(pairs.begin(), pairs.end());
  pairs.erase(std::unique(pairs.begin(), pairs.end()), pairs.end());
  std::pair<uint32_t, uint32_t> best{0, 0};
  for (size_t i = 0, j; i < pairs.size(); i = j) {
    for (j = i; j < pairs.size() && pairs[j].first == pairs[i].first;) ++j;
    if (j - i > best.second && pairs[i].first < clusters) best = {pairs[i].first, static_cast<uint32_t>(j - i)};
  }
  return best;
}

float ClusterGain(uint32_t n, uint32_t cluster_triangles, uint32_t stopped, uint32_t entered, uint32_t rays, float cost_box) {
  if (cluster_triangles == 0 || cluster_triangles >= n) return 0;
  const float log_c = std::log2(static_cast<float>(cluster_triangles));
  return static_cast<float>(stopped) * (std::log2(static_cast<float>(n)) - log_c) - static_cast<float>(rays) * cost_box -
         static_cast<float>(entered - std::min(entered, stopped)) * (log_c + 1);
}

}  // namespace srdh
