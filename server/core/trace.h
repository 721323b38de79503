// Batch tracing: many rays through one tree, in parallel, with exact counters.
#pragma once

#include <cstdint>
#include <span>

#include "core/bvh/bvh.h"
#include "core/bvh/traverse.h"
#include "core/embree/embree_scene.h"
#include "core/rays/ray.h"
#include "core/scene/scene.h"

namespace srdh {

struct TraceOptions {
  Kernel kernel = Kernel::kFrontToBack;
  uint64_t seed = 1;  ///< for Kernel::kRandom
  int threads = 0;    ///< 0: all cores; 1: the calling thread only
};

struct TraceStats {
  uint64_t rays = 0;
  uint64_t occluded = 0;
  TraversalCounters counters;  ///< zero for Embree, whose traversal is not ours to count
  double seconds = 0;
};

/// Answers `rays` (already validated) on our tree: occluded[i] = 1 if ray i is blocked.
/// `steps`, if given, receives each ray's traversal steps.
TraceStats TraceOccluded(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, uint32_t* steps = nullptr);

/// The same through Embree's own BVH and entry point.
TraceStats TraceOccludedEmbree(const EmbreeScene& embree, std::span<const Ray> rays,
                               EmbreeVariant variant, int threads, uint8_t* occluded);

}  // namespace srdh
