// Wide BVHs: 4- or 8-wide nodes collapsed from a binary tree (SAH or SRDH), with SoA child
// boxes, triangles in packs of four, and the binary tree's child order kept per node.
//
// The collapse keeps every binary leaf as a leaf and every binary box as a child box, and
// each wide node stores the order in which the binary traversal (under its kernel) would
// reach the node's children: one permutation when that order does not depend on the ray's
// direction, else one per direction octant (in the node's padding). A wide any-hit traversal that
// tests all child boxes at once and pushes the hit ones in that order therefore visits the
// same leaves in the same sequence as the binary traversal: the learned order survives.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/bvh/node.h"
#include "core/bvh/wide_encoding.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

/// A wide node. Child boxes are SoA: bounds[0..2] the min x, y, z of each child, bounds[3..5]
/// the max, so a ray picks its near and far planes per axis once. Unused slots hold empty
/// boxes (min +inf, max -inf) that no ray hits.
template <int W>
struct alignas(64) WideNode {
  static_assert(W == 4 || W == 8);
  float bounds[6][W];
  uint32_t child[W];  ///< child references (wide_encoding.h)
  /// The order in which the binary traversal reaches the children, one word per direction
  /// octant (WideOrder<W> in wide_encoding.h reads and writes them). The eight words fit in
  /// the padding that the 64-byte alignment leaves anyway, so a node whose order depends on
  /// the direction costs no extra memory and no extra load; kPerOctant in `flags` marks such
  /// nodes (for statistics).
  using Order = WideOrder<W>;
  uint8_t orders[Order::kArrayBytes];
  uint8_t count;  ///< children in use (1..W)
  uint8_t flags;
  static constexpr uint8_t kPerOctant = 1;
};
static_assert(sizeof(WideNode<4>) == 128);
static_assert(sizeof(WideNode<8>) == 256);
// WideOrder<8>::Load reads 4 bytes from the last word on: a member follows the orders.
static_assert(offsetof(WideNode<4>, orders) + sizeof(WideNode<4>::orders) < sizeof(WideNode<4>));
static_assert(offsetof(WideNode<8>, orders) + sizeof(WideNode<8>::orders) < sizeof(WideNode<8>));

/// Four triangles, SoA, their corners as the binary tree's LeafTriangle holds them (the
/// kernels form the edges as it does). Unused lanes are degenerate (all corners 0): no ray
/// hits them.
struct alignas(16) TrianglePack {
  float v0[3][4];
  float v1[3][4];
  float v2[3][4];
  uint32_t id[4];  ///< LeafTriangle::id (alpha bit included); kWideEmpty when unused
};
static_assert(sizeof(TrianglePack) == 160);

/// A leaf with its box as its parent node stores it: an entry of the occluder cache and of
/// the learned test-first set.
struct OccluderLeaf {
  float box[6];  ///< min x y z, max x y z
  uint32_t ref;  ///< the leaf's child reference (kWideLeafBit set)
};
inline constexpr int kMaxHotLeaves = 8;

template <int W>
struct WideBvh {
  std::vector<WideNode<W>> nodes;  ///< root at 0
  std::vector<TrianglePack> packs;
  int depth = 0;                   ///< wide levels
  uint64_t leaves = 0;
  uint64_t triangles = 0;          ///< triangles in leaves (duplicates counted)
  uint64_t per_octant_nodes = 0;   ///< nodes whose order depends on the ray's direction
  double build_ms = 0;
  /// The learned test-first set (LearnOccluders): per direction octant, the leaves that
  /// stopped the most training rays, most first; hot[kMaxHotLeaves * o + k], hot_count[o] used.
  std::vector<OccluderLeaf> hot = std::vector<OccluderLeaf>(8 * kMaxHotLeaves);
  uint8_t hot_count[8] = {};
  uint64_t hot_rays = 0;           ///< training rays the set was learned from
  uint64_t hot_stopped = 0;        ///< of those, rays a leaf of the set stops first

  size_t MemoryBytes() const {
    return nodes.size() * sizeof(WideNode<W>) + packs.size() * sizeof(TrianglePack);
  }
};
using Wide4Bvh = WideBvh<4>;
using Wide8Bvh = WideBvh<8>;

/// Collapses `bvh` into a W-wide tree that keeps the order of `kernel` (a fixed kernel, or
/// Kernel::kStored for each node's own order; not kRandom). Greedy: a wide node opens the
/// binary child with the largest box area until it has W children.
template <int W>
absl::StatusOr<WideBvh<W>> CollapseBvh(const Bvh& bvh, Kernel kernel);

/// Learns the test-first set from `rays` (a renderer's representative shadow rays): each
/// ray's any-hit traversal in the stored order, the leaf that stops it first counted per
/// octant, the `per_octant` (<= kMaxHotLeaves) most frequent kept with their boxes. The stream
/// kernel tests them before the descent, exactly (see OccludedStream), so a poor set costs
/// time, never answers.
template <int W>
void LearnOccluders(WideBvh<W>& wide, const Scene& scene, std::span<const Ray> rays, int per_octant = 4);

/// Checks the wide layout's invariants against its binary source: links in range; each
/// child box inside its node's box; each scene triangle in exactly one leaf (at least one
/// with `allow_duplicates`); pack lanes equal to the source's triangles. Names the first fault.
template <int W>
absl::Status ValidateWide(const WideBvh<W>& wide, const Bvh& source, const Scene& scene,
                          bool allow_duplicates = false);

/// Tree layouts a traversal can run on.
enum class Layout : uint8_t { kBinary = 0, kWide4 = 1, kWide8 = 2 };
std::string_view LayoutName(Layout l);  ///< binary, wide4, wide8
std::optional<Layout> ParseLayout(std::string_view name);

/// Exact counters of the wide traversal's counted variant.
struct WideCounters {
  uint64_t nodes_visited = 0;    ///< wide nodes whose child boxes were tested
  uint64_t boxes_tested = 0;     ///< child boxes tested (children in use)
  uint64_t leaves_visited = 0;
  uint64_t triangles_tested = 0; ///< real triangles in the packs tested
  WideCounters& operator+=(const WideCounters& o) {
    nodes_visited += o.nodes_visited;
    boxes_tested += o.boxes_tested;
    leaves_visited += o.leaves_visited;
    triangles_tested += o.triangles_tested;
    return *this;
  }
};

/// Settings of the ray-aware collapse (CollapseBvhForRays).
struct CollapseForRaysOptions {
  /// At a binary node n training rays reach, the fraction of them that reach a child is
  /// blended with the child's share of the box area, weight n/(n + prior_rays) on the rays
  /// (as the SRDH builder blends its costs); 0: the rays alone wherever any reach.
  float prior_rays = 16;
  /// Per-octant child orders chosen again by the exact cost of the octant's training rays
  /// that reach the node (a node keeps the binary tree's order where fewer than
  /// `reorder_min_rays` reach it, and wherever no other order is strictly cheaper).
  bool reorder = true;
  int reorder_min_rays = 2;
};

/// What the ray-aware collapse measured on its training rays (exact counts) and its time.
struct CollapseForRaysStats {
  WideCounters greedy;          ///< the greedy collapse (CollapseBvh): nodes and leaves visited
  WideCounters treelets;        ///< the treelets chosen for the rays, binary orders: nodes and leaves
  WideCounters chosen;          ///< the tree returned, after reordering (WideCost: every counter)
  bool kept_greedy = false;     ///< the greedy treelets were no dearer (then built and reordered)
  uint64_t reordered = 0;       ///< node octants whose order was changed
  double reach_ms = 0;          ///< the binary traversal's reach counts on the rays
  double treelets_ms = 0;       ///< both sets of treelets chosen and judged
  double emit_ms = 0;           ///< the chosen wide tree written
  double reorder_ms = 0;        ///< the per-octant orders chosen again
};

/// Collapses `bvh` for the training `rays`: each wide node's treelet (which binary nodes it
/// opens) is chosen by an exact dynamic programme that minimises the wide nodes the rays
/// visit, with an area prior where few rays reach; then (o.reorder) each node's per-octant
/// child order by the exact cost of the rays reaching it. Floor: the greedy treelets are
/// judged too, exactly, from the same reach counts, and the cheaper of the two (nodes +
/// leaves visited) is built; reordering only lowers that cost, so the result is never above
/// the greedy collapse on the rays. Only one wide tree is built.
/// The leaves, boxes and triangles are the binary tree's: the answers are the same.
template <int W>
absl::StatusOr<WideBvh<W>> CollapseBvhForRays(const Bvh& bvh, Kernel kernel, const Scene& scene, std::span<const Ray> rays,
                                             const CollapseForRaysOptions& o = {}, CollapseForRaysStats* stats = nullptr);

/// The exact work of `rays`' any-hit traversals of `wide` (scalar, in the kernels' order and
/// with their box and triangle tests): the counted kernel's WideCounters, computed in core.
template <int W>
WideCounters WideCost(const WideBvh<W>& wide, const Scene& scene, std::span<const Ray> rays);

/// Settings of the stream kernel: rays are bucketed by direction octant in arrival order and
/// walk the tree together in groups, each group following its octant's stored child order.
struct StreamParams {
  int width = 64;        ///< rays per group, 1..64
  int cache = 1;         ///< occluder-cache entries per octant (0: no cache)
  int single_below = 2;  ///< a node reached by at most this many of a group's rays: they go on one by one
  int hot = 0;           ///< leaves of the learned test-first set to test first (0: none)
};
inline constexpr int kMaxStreamWidth = 64;
inline constexpr int kMaxOccluderCache = 16;

/// Exact counters of the stream kernel's counted variant. `wide` counts per ray as the
/// single-ray kernel does (a node tested for 5 rays counts 5), so the two compare directly.
struct StreamCounters {
  WideCounters wide;
  uint64_t groups = 0;          ///< ray groups walked
  uint64_t group_nodes = 0;     ///< wide nodes loaded (once per group)
  uint64_t group_leaves = 0;    ///< leaves reached (once per group)
  uint64_t cache_probes = 0;    ///< rays tested against the occluder cache
  uint64_t cache_hits = 0;      ///< of those, rays the cache answered (no descent)
  uint64_t cache_boxes = 0;     ///< cached leaf boxes tested
  uint64_t cache_leaves = 0;    ///< cached leaves whose triangles were tested
  uint64_t hot_hits = 0;        ///< rays the learned set answered
  uint64_t occluded = 0;
  StreamCounters& operator+=(const StreamCounters& o) {
    wide += o.wide;
    groups += o.groups;
    group_nodes += o.group_nodes;
    group_leaves += o.group_leaves;
    cache_probes += o.cache_probes;
    cache_hits += o.cache_hits;
    cache_boxes += o.cache_boxes;
    cache_leaves += o.cache_leaves;
    hot_hits += o.hot_hits;
    occluded += o.occluded;
    return *this;
  }
};

}  // namespace srdh
