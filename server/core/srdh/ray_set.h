// A ray set: the representative shadow rays of one scene and, after the all-hits pass
// (stage 2 of the SRDH build), every triangle each ray hits.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/embree/embree_scene.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

/// Every hit of every ray, compressed sparse rows: the hits of ray i are
/// triangles[offsets[i] .. offsets[i + 1]), scene triangle ids, each once.
struct RayHits {
  std::vector<uint64_t> offsets = {0};
  std::vector<uint32_t> triangles;

  size_t RayCount() const { return offsets.size() - 1; }
  std::span<const uint32_t> Of(size_t ray) const {
    return {triangles.data() + offsets[ray], triangles.data() + offsets[ray + 1]};
  }
  size_t MemoryBytes() const { return offsets.size() * 8 + triangles.size() * 4; }
};

struct RaySet {
  std::vector<Ray> rays;
  RayHits hits;
};

struct AllHitsOptions {
  /// Bound on stored hits (4 bytes each); the pass fails with RESOURCE_EXHAUSTED beyond it.
  /// The default, 2^28 hits, is 1 GiB.
  uint64_t max_hits = uint64_t{1} << 28;
  int threads = 0;
};

/// Stage 2 on our own traversal of `bvh`: every triangle hit with t in [tmin, tmax] that
/// its alpha mask keeps.
absl::StatusOr<RayHits> AllHits(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                                const AllHitsOptions& options = {});

/// The same through Embree: an intersect-context filter records each hit and rejects it so
/// that rtcOccluded1 goes on. `embree` must have been created with `context_filter`.
absl::StatusOr<RayHits> AllHitsEmbree(const EmbreeScene& embree, std::span<const Ray> rays,
                                      const AllHitsOptions& options = {});

}  // namespace srdh
