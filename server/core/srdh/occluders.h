// The occluder split: a node whose first child is a leaf of the triangles that stop most of
// the training rays reaching it, and whose second child holds the rest. A ray one of them
// occludes stops after one box test and a few triangle tests, wherever the planes would have
// put those triangles.
#pragma once

#include <cstdint>
#include <functional>
#include <span>
#include <vector>

#include "core/srdh/ray_set.h"

namespace srdh {

struct OccluderCosts {
  float cost_box = 1;       ///< c_b
  float cost_triangle = 1;  ///< c_p
  int max_triangles = 8;    ///< at most this many in the leaf (the SRDH leaf size)
  /// Of the node's rays, at least this many must be stopped by each triangle added (beyond
  /// those already stopped): fewer says nothing about rays the tree has not seen.
  int min_rays_per_triangle = 4;
};

struct OccluderPick {
  std::vector<uint32_t> triangles;  ///< scene ids, in the order chosen; empty: no split pays
  uint32_t rays_stopped = 0;        ///< of the node's rays, those hitting one of them
  float gain = 0;                   ///< estimated cost saved over the rays (c_b, c_p units)
};

/// The occluder leaf for a node over `triangles` triangles reached by `rays` (indices into
/// `hits`), hits counted only where `in_node(t)`. Greedy: the triangle hit by most rays not
/// yet stopped, then the next, up to max_triangles. A set S stopping s of the node's N rays
/// is priced against the planes' subtree as
///   gain(S) = s * (log2(triangles) + 1) - N * (c_b + c_p |S|):
/// a ray S stops would otherwise walk about one path down a balanced subtree, log2(n) + 1
/// box tests; every ray pays S's box test and (at worst) its triangle tests. The prefix of
/// largest gain is returned when that gain is positive.
OccluderPick PickOccluders(std::span<const uint32_t> rays, const RayHits& hits, uint32_t triangles,
                           const std::function<bool(uint32_t)>& in_node, const OccluderCosts& costs = {});

}  // namespace srdh
