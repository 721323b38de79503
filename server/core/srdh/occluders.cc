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

namespace {

/// Per SAH node: its triangles (a contiguous range of sah.triangles in leaf order).
struct SubtreeRanges {
  std::vector<uint32_t> first, count;
  explicit SubtreeRanges(const Bvh& sah) : first(sah.nodes.size()), count(sah.nodes.size()) {
    for (size_t i = sah.nodes.size(); i-- > 0;) {  // children follow their parent
      const Node& n = sah.nodes[i];
      if (n.IsLeaf()) first[i] = n.offset, count[i] = n.count;
      else first[i] = first[i + 1], count[i] = count[i + 1] + count[n.offset];
    }
  }
};

/// Per scene triangle, its cluster: the maximal subtree of at most `max_cluster` triangles (or
/// the leaf) that holds it; and each cluster's triangles.
struct Clusters {
  std::vector<uint32_t> of;                   ///< per scene triangle
  std::vector<std::pair<uint32_t, uint32_t>> range;  ///< per cluster: first, count in sah.triangles
  Clusters(const Bvh& sah, const SubtreeRanges& s, uint32_t triangles, uint32_t max_cluster) : of(triangles, 0) {
    std::vector<uint32_t> stack = {0};
    while (!stack.empty()) {
      const uint32_t i = stack.back();
      stack.pop_back();
      const Node& n = sah.nodes[i];
      if (!n.IsLeaf() && s.count[i] > max_cluster) {
        stack.push_back(i + 1);
        stack.push_back(n.offset);
        continue;
      }
      for (uint32_t k = s.first[i]; k < s.first[i] + s.count[i]; ++k) of[sah.triangles[k].SceneId()] = static_cast<uint32_t>(range.size());
      range.push_back({s.first[i], s.count[i]});
    }
  }
};

/// Greedy: the cluster hit by most of `rays` not yet stopped, while it stops at least
/// `min_rays` more (at most 64 clusters).
std::vector<uint32_t> HeaviestClusters(const Clusters& c, std::span<const uint32_t> rays, const RayHits& hits, uint32_t min_rays) {
  std::vector<std::pair<uint32_t, uint32_t>> pairs;  // (cluster, ray), each once
  for (uint32_t k = 0; k < rays.size(); ++k) {
    const size_t from = pairs.size();
    for (uint32_t t : hits.Of(rays[k])) pairs.push_back({c.of[t], k});
    std::sort(pairs.begin() + from, pairs.end());
    pairs.erase(std::unique(pairs.begin() + from, pairs.end()), pairs.end());
  }
  std::vector<uint8_t> stopped(rays.size(), 0);
  std::vector<uint32_t> count(c.range.size()), chosen;
  for (int round = 0; round < 64; ++round) {
    std::fill(count.begin(), count.end(), 0);
    for (const auto& [cl, k] : pairs) count[cl] += !stopped[k];
    const size_t best = std::max_element(count.begin(), count.end()) - count.begin();
    if (count.empty() || count[best] < std::max<uint32_t>(1, min_rays)) break;
    chosen.push_back(static_cast<uint32_t>(best));
    for (const auto& [cl, k] : pairs)
      if (cl == best) stopped[k] = 1;
  }
  return chosen;
}

/// Of `rays`, how many hit a triangle of `chosen` clusters.
uint32_t Stopped(const Clusters& c, const std::vector<uint32_t>& chosen, std::span<const uint32_t> rays, const RayHits& hits) {
  std::vector<uint8_t> in(c.range.size(), 0);
  for (uint32_t cl : chosen) in[cl] = 1;
  uint32_t n = 0;
  for (uint32_t r : rays) {
    bool s = false;
    for (uint32_t t : hits.Of(r)) s = s || in[c.of[t]];
    n += s;
  }
  return n;
}

}  // namespace

ClusterPick PickOccluderClusters(const Bvh& sah, uint32_t triangles, std::span<const uint32_t> rays, const RayHits& hits,
                                 uint32_t min_rays) {
  ClusterPick best;
  if (rays.size() < 2 || triangles < 2 || sah.nodes.empty()) return best;
  const SubtreeRanges ranges(sah);
  std::vector<uint32_t> half[2];
  for (size_t k = 0; k < rays.size(); ++k) half[k & 1].push_back(rays[k]);
  const float log_n = std::log2(static_cast<float>(triangles));
  for (uint32_t m : {16u, 64u, 256u}) {
    const Clusters c(sah, ranges, triangles, m);
    uint32_t stopped = 0;  // the clusters of one half's rays, judged on the other half
    for (int fold = 0; fold < 2; ++fold)
      stopped += Stopped(c, HeaviestClusters(c, half[fold], hits, (min_rays + 1) / 2), half[1 - fold], hits);
    const float cover = static_cast<float>(stopped) / static_cast<float>(rays.size());
    const std::vector<uint32_t> chosen = HeaviestClusters(c, rays, hits, min_rays);
    std::vector<uint8_t> in(triangles, 0);
    uint32_t size = 0;
    for (uint32_t cl : chosen)
      for (uint32_t k = c.range[cl].first; k < c.range[cl].first + c.range[cl].second; ++k) {
        uint8_t& mark = in[sah.triangles[k].SceneId()];
        size += !mark;
        mark = 1;
      }
    if (size == 0 || size > triangles / 2) continue;
    const float log_o = std::log2(static_cast<float>(size));
    const float gain = cover * (log_n - log_o - 1) - (1 - cover) * (log_o + 2);
    if (gain > best.gain) best = {std::move(in), size, m, cover, gain};
  }
  return best;
}

}  // namespace srdh
