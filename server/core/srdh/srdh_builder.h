// Stage 3: the SRDH tree (Feltman, Lee, Fatahalian, "SRDH: Specializing BVH Construction
// and Traversal Order Using Representative Shadow Ray Sets", HPG 2012).
#pragma once

#include <atomic>
#include <cstdint>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/srdh/ray_set.h"

namespace srdh {

struct SrdhBuildOptions {
  /// Candidate planes: `bins` buckets per axis (the talk: up to 32).
  int bins = 32;

  /// How a ray that enters a node is weighted for a candidate child in which it hits nothing.
  enum class MissWeight {
    /// Test the ray against the candidate child's box. The prefix boxes of a sweep only
    /// grow, so a binary search finds each ray's first entering candidate: 5 box tests per
    /// axis and side for 32 bins.
    kExact,
    /// The SAH's estimate: the child's surface area over the node's.
    kAreaRatio,
  };
  MissWeight miss_weight = MissWeight::kExact;

  /// What a candidate child X (n triangles) is expected to cost a ray that enters it.
  enum class SubtreeCost {
    /// The talk's |X|: n for every entering ray (as the SAH uses the triangle count).
    kTriangleCount,
    /// n for a ray that hits nothing in X (it must look everywhere), but
    /// 2 log2(n) + 1 for a ray that hits something in X: its traversal stops at the first
    /// hit, about one path down the subtree, and the subtree below is built for it too.
    kHitAware,
  };
  SubtreeCost subtree_cost = SubtreeCost::kTriangleCount;

  /// The kernels every candidate partition is tried with.
  enum class KernelSet { kLeftRight, kFrontBack, kAll };
  KernelSet kernels = KernelSet::kLeftRight;

  /// c_b, a box test, and c_p, a triangle test: both one unit, so that the cost is in the
  /// units the traversal counts (steps, triangles tested), as the SAH tree's constants.
  float cost_box = 1.0f;
  float cost_triangle = 1.0f;

  /// Leaf rule: a node becomes a leaf when it holds one triangle, or at most
  /// `max_leaf_size` and no split is cheaper than testing them all.
  int max_leaf_size = 8;

  /// Below this many rays reaching a node, its subtree is built by the binned SAH (the ray
  /// set is too thin there to say anything), storing `fallback_kernel`. Rotations too leave
  /// such nodes alone. The default, with prior_rays 16, is the pair chosen by steps on rays
  /// the tree never saw (the paper's 16 without a blend takes more).
  int min_rays = 12;

  /// Where few rays reach a node, blend their cost with the SAH's: a candidate's cost per
  /// entering ray is w * (the rays' cost / their count) + (1 - w) * (its SAH cost), with
  /// w = rays / (rays + prior_rays). 0: no blend (the rays' cost alone above min_rays).
  float prior_rays = 16;

  /// The kernel stored in those SAH-built subtrees. Best chosen by the caller as the
  /// cheapest order of the SAH tree on the same rays (BestSahKernel), so that where the ray
  /// set is silent the tree is as good as the best SAH ordering.
  Kernel fallback_kernel = Kernel::kFrontToBack;
  /// Instead of `fallback_kernel`, store in those subtrees "the child with the larger box
  /// first" per node (left- or right-first): the best fixed order on some scenes (the
  /// classroom). ChooseFallbackOrder picks between the two.
  bool fallback_larger_area_first = false;

  /// The scene's SAH tree, when given: a subtree no training ray reaches is that tree
  /// restricted to the subtree's triangles (SahSubsets, core/srdh/sah_subset.h) instead of
  /// a fresh SAH build over them: a faster build, for a few more wide nodes on unseen rays.
  /// It must outlive the build.
  /// Null (the default): a fresh build (Embree's builder for large subtrees, the binned SAH
  /// for small ones).
  const Bvh* sah_tree = nullptr;

  /// The occluder split (core/srdh/occluders.h), tried at every node `min_rays` training rays
  /// reach before the planes: when the triangles that stop most of those rays pay for a leaf
  /// of their own (at most `max_leaf_size`, each stopping at least `occluder_min_rays` rays
  /// the ones before it did not), the node's first child holds them (a leaf, unless splitting
  /// them pays by the same rules) and its second child the rest, built for the rays they do
  /// not stop.
  /// Off by default: on unseen rays it saves wide nodes only where single triangles stop a
  /// large share of the rays, and costs more leaf tests than that saves (tests/bench/RESULTS.md,
  /// "Occluders nearer the root").
  bool occluders = false;
  int occluder_min_rays = 4;

  /// After the build, choose every inner node's stored order again by the exact cost on the
  /// ray set (RefineOrders, core/srdh/refine.h), among all four storable orders. It never
  /// raises the cost on the ray set.
  bool refine = true;
  /// Before that, tree rotations under the same exact cost (RotateByExactCost), at nodes at
  /// least `min_rays` training rays reach; each rotation kept lowers that cost.
  bool rotate = true;
  int rotate_passes = 4;
  double refine_budget_ms = 0;  ///< for rotations and refinement together; 0: no budget

  int threads = 0;  ///< 0: all cores

  /// Polled during the build: when set, the build winds down quickly and returns CANCELLED.
  const std::atomic<bool>* cancel = nullptr;
  /// Incremented by the triangles each finished leaf holds: progress is this / triangles.
  std::atomic<uint64_t>* triangles_done = nullptr;
};

/// The paper's builder alone, as the reproduction of its experiment used it: no rotations, no order refinement, the
/// hard threshold of 16 rays, no blend (srdh-experiment's paper tables use it).
inline SrdhBuildOptions PaperBuildOptions() {
  SrdhBuildOptions o;
  o.rotate = o.refine = false;
  o.min_rays = 16;
  o.prior_rays = 0;
  return o;
}

struct SrdhBuildStats {
  double build_ms = 0;
  uint64_t inner_nodes = 0;
  uint64_t sah_fallback_nodes = 0;  ///< nodes built by the SAH for lack of rays
  uint64_t restricted_subtrees = 0; ///< of those subtrees, the ones restricted from options.sah_tree
  uint64_t occluder_nodes = 0;      ///< occluder splits (options.occluders)
  uint64_t occluder_triangles = 0;  ///< triangles in their leaves
  uint64_t kernel_count[4] = {};    ///< stored kernels of inner nodes, by Kernel value (after refinement)
  double refine_ms = 0;             ///< of build_ms: rotations and order refinement
  uint64_t rotations = 0;
  uint64_t steps_built = 0;         ///< exact steps on the ray set before refinement
  uint64_t steps_refined = 0;       ///< and after (equal when refinement is off)
};

/// The fixed kernel (left, right, front-to-back or back-to-front) with the fewest traversal
/// steps on `rays` over `bvh` (one traversal per kernel).
Kernel BestSahKernel(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads = 0);

/// The best fixed order of the SAH tree on `rays` among the four storable kernels and
/// larger-area-first, written into `o` (fallback_kernel, fallback_larger_area_first); returns
/// its steps on `rays`.
uint64_t ChooseFallbackOrder(const Bvh& sah, const Scene& scene, std::span<const Ray> rays, SrdhBuildOptions* o,
                             int threads = 0);

/// Builds the SRDH tree of `scene` from a ray set with its hits (stage 2). The tree uses
/// the same nodes and traversal as the SAH tree, with Kernel::kStored. An empty ray set
/// gives a plain binned SAH tree.
absl::StatusOr<Bvh> BuildSrdhBvh(const Scene& scene, const RaySet& ray_set,
                                 const SrdhBuildOptions& options = {}, SrdhBuildStats* stats = nullptr);

}  // namespace srdh
