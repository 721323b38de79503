// The oracle lower bound on a tree's any-hit traversal steps.
#pragma once

#include <cstdint>
#include <span>

#include "core/bvh/bvh.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

/// Traversal steps of `ray` on `bvh` when, at every inner node, it goes first into the child
/// that leads to its hit soonest (known in hindsight, by exploring both): no child order on
/// this tree can do better. For an unoccluded ray it equals every kernel's count.
uint64_t OracleSteps(const Bvh& bvh, const Scene& scene, const Ray& ray);

/// The sum over `rays`, in parallel.
uint64_t OracleSteps(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads = 0);

/// A copy of `bvh` whose inner nodes store "visit the child with the larger surface area
/// first" (left- or right-first per node): a classic fixed order for shadow rays.
Bvh LargerAreaFirst(const Bvh& bvh);

}  // namespace srdh
