// The occluder split: a node whose first child is a leaf of the triangles that stop most of
// the training rays reaching it, and whose second child holds the rest. A ray one of them
// occludes stops after one box test and a few triangle tests, wherever the planes would have
// put those triangles.
#pragma once

#include <cstdint>
#include <functional>
#include <span>
#include <vector>

#include "core/bvh/bvh.h"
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

/// The occluder subtree: the root's first child holds the clusters of the scene's SAH tree
/// (its subtrees of at most `max_cluster` triangles) that hold a triangle a training ray hits,
/// its second the rest. On rays the tree never saw, the triangles near the training rays' hits
/// stop most of the rays where occlusion is spread over many small triangles.
struct ClusterPick {
  std::vector<uint8_t> in;  ///< per scene triangle: 1 in the occluder subtree; empty: none pays
  uint32_t triangles = 0;   ///< how many
  uint32_t max_cluster = 0; ///< the cluster size chosen
  float coverage = 0;       ///< estimated share of unseen rays the subtree stops
  float gain = 0;           ///< estimated box tests saved per ray
};

/// Chooses the cluster size among 4, 16, 64, 256 triangles, or none. The share of unseen rays
/// the clusters stop is estimated by two-fold cross-validation on the rays (the clusters of the
/// even rays' hits judged on the odd rays, and the other way round). A ray they stop walks one
/// box and about one path down the occluder subtree, log2 |O| + 1, instead of one path down the
/// whole tree, log2 n + 1; a ray they do not stop pays that box and path on top. The size of
/// largest gain is taken when it is positive and the subtree holds at most half the triangles.
ClusterPick PickOccluderClusters(const Bvh& sah, uint32_t triangles, std::span<const uint32_t> rays, const RayHits& hits,
                                 uint32_t min_rays = 4);

}  // namespace srdh
