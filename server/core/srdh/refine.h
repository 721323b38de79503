// Refinement of a built tree by the exact cost on training rays: each inner node's stored
// order chosen again, top-down, with the exact traversal steps of the rays that reach it.
#pragma once

#include <atomic>
#include <cstdint>
#include <span>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

struct RefineOptions {
  /// The storable orders a node may take: left/right-first only, or front/back-to-front too.
  bool all_kernels = true;
  /// Passes over the tree; each stops the refinement when it changes nothing.
  int max_passes = 3;
  /// Wall-clock budget in ms; checked between nodes (0: none). A pass cut short keeps what
  /// it has chosen: every choice already made lowers the training cost or keeps it.
  double time_budget_ms = 0;
  int threads = 0;  ///< 0: all cores
  const std::atomic<bool>* cancel = nullptr;
};

struct RefineStats {
  uint64_t steps_before = 0;  ///< traversal steps on the training rays, exact
  uint64_t steps_after = 0;
  int passes = 0;
  uint64_t nodes_changed = 0;  ///< over all passes
  double ms = 0;
};

/// Chooses each inner node's stored order (Kernel::kStored) again, top-down. At a node, the
/// rays that reach it under its ancestors' orders are known; for every allowed order the
/// exact steps of those rays in its subtree are counted under the orders below (a ray that
/// finds a hit in its first child never enters the second), and the cheapest is kept, the
/// current one unless another is strictly cheaper. So a pass never raises the training cost,
/// and on the training rays the result is never worse than the orders it started from: a
/// tree that starts under the best fixed order ends at most at that order's cost. The
/// topology and the leaves are unchanged, so answers are too.
absl::StatusOr<RefineStats> RefineOrders(Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                                         const RefineOptions& options = {});

/// Stores `kernel` (one of the four storable ones) in every inner node: the fixed order as a
/// starting point for RefineOrders.
void StoreOrder(Bvh& bvh, Kernel kernel);

/// Exact traversal steps of `rays` under the stored orders (Kernel::kStored).
uint64_t StoredSteps(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads = 0);

struct RotateOptions {
  int max_passes = 4;
  /// Nodes fewer rays reach keep their shape: there the ray set is too thin to tell (a
  /// rotation fitted to a handful of rays loses on the rays it did not see).
  int min_rays = 16;
  double time_budget_ms = 0;  ///< 0: none
  int threads = 0;
  const std::atomic<bool>* cancel = nullptr;
};

/// Tree rotations (Kensler, "Tree Rotations for Improving Bounding Volume Hierarchies",
/// 2008) under the exact cost of `rays`, top-down: at each inner node, the four rotations
/// that swap a child with a grandchild are tried with every storable order at the node and
/// at the new inner node, the exact steps of the rays that reach the node counted for each
/// (the subtrees below are unchanged, so their steps are measured once per ray), and the
/// cheapest is kept if it is strictly cheaper. Leaves and answers are unchanged. The result is
/// kept only if its exact steps on `rays` are below the input's; otherwise `bvh` is left as
/// it was. steps_before/after and nodes_changed (rotations) are reported as for RefineOrders.
absl::StatusOr<RefineStats> RotateByExactCost(Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                                              const RotateOptions& options = {});

}  // namespace srdh
