// An experiment, not the service: per-node, per-direction-octant child orders in the binary
// tree, kept beside it (one byte a node: bit o set when octant o's rays visit the left child
// first). Each node's eight bits are chosen by the exact steps of its training rays of each
// octant (the refinement's measure, with two choices per octant instead of four kernels for
// all rays), to find out what direction-aware binary orders would gain before the node format
// carries them.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "core/bvh/bvh.h"
#include "core/scene/scene.h"

namespace srdh::bench {

/// The masks the tree's stored kernels amount to (the starting point: the same traversal).
std::vector<uint8_t> MasksOfStoredOrders(const Bvh& bvh);
/// Top-down passes (at most `passes`, until nothing changes) choosing each node's bits by the
/// exact steps of the training rays of each octant that reach it (an octant's bit is left as
/// it is where fewer than `min_rays` of its rays reach the node); never raises their steps.
void RefineOctantOrders(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, std::vector<uint8_t>& masks, int min_rays = 1,
                        int passes = 2);
/// Any-hit steps per ray under the masks (the counted traversal's measure).
double OctantStepsPerRay(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, const std::vector<uint8_t>& masks);

}  // namespace srdh::bench
