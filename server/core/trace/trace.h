// Batch tracing: many rays through one tree, in parallel, with exact counters.
#pragma once

#include <cstdint>
#include <span>

#include "core/bvh/bvh.h"
#include "core/bvh/traverse.h"
#include "core/bvh/wide.h"
#include "core/simd/simd.h"
#include "core/embree/embree_scene.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

struct TraceOptions {
  Kernel kernel = Kernel::kFrontToBack;
  uint64_t seed = 1;  ///< for Kernel::kRandom
  int threads = 0;    ///< 0: all cores; 1: the calling thread only
  std::optional<SimdPath> simd;  ///< wide layouts: the SIMD path (default ActiveSimdPath())
  Precision precision = Precision::kFast;  ///< our trees; Embree's has its own scene flag
  AlphaMode alpha = AlphaMode::kExact;
  /// Wide layouts: walk the rays as octant streams (same answers) instead of one by one.
  std::optional<StreamParams> stream;
};

struct TraceStats {
  uint64_t rays = 0;
  uint64_t occluded = 0;
  TraversalCounters counters;  ///< zero for Embree, whose traversal is not ours to count
  uint64_t wide_nodes = 0;     ///< wide nodes visited, when a wide layout ran counted
  double seconds = 0;
};

/// Answers `rays` (already validated) on our tree: occluded[i] = 1 if ray i is blocked.
/// `steps`, if given, receives each ray's traversal steps.
TraceStats TraceOccluded(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, uint32_t* steps = nullptr);

/// The same on a wide tree (its order was fixed when it was collapsed; `options.kernel` is
/// not read). With `counted`, the counted variant of the same kernel adds its exact work.
TraceStats TraceOccluded(const Wide4Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, WideCounters* counted = nullptr);
TraceStats TraceOccluded(const Wide8Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                         const TraceOptions& options, uint8_t* occluded, WideCounters* counted = nullptr);

/// The stream kernel on a wide tree (options.stream, or the default StreamParams), with its
/// exact counters added to `counted` if given.
TraceStats TraceOccludedStream(const Wide4Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                               const TraceOptions& options, uint8_t* occluded, StreamCounters* counted = nullptr);
TraceStats TraceOccludedStream(const Wide8Bvh& wide, const Scene& scene, std::span<const Ray> rays,
                               const TraceOptions& options, uint8_t* occluded, StreamCounters* counted = nullptr);

/// Closest hits on a wide tree (alpha honoured), into hits[i].
void TraceIntersect(const Wide4Bvh& wide, const Scene& scene, std::span<const Ray> rays, const TraceOptions& options, Hit* hits);
void TraceIntersect(const Wide8Bvh& wide, const Scene& scene, std::span<const Ray> rays, const TraceOptions& options, Hit* hits);

/// The scene triangle ids of the leaves a ray's any-hit traversal visits, in order, each
/// leaf as its first triangle's id (the leaf-order equivalence check of the tests).
std::vector<uint32_t> LeafSequence(const Bvh& bvh, const Scene& scene, const Ray& ray, Kernel kernel);
std::vector<uint32_t> LeafSequence(const Wide4Bvh& wide, const Scene& scene, const Ray& ray, SimdPath simd);
std::vector<uint32_t> LeafSequence(const Wide8Bvh& wide, const Scene& scene, const Ray& ray, SimdPath simd);

/// The wide layout the CPU runs fastest: wide8 where the SIMD path is AVX2 or better (one
/// 8-lane box test per node), wide4 with SSE2.
Layout DefaultWideLayout();

/// One wide tree in either width, as the service and srdh-tool hold it.
struct WideTree {
  Layout layout = Layout::kWide8;
  std::optional<Wide4Bvh> w4;
  std::optional<Wide8Bvh> w8;

  /// Collapses `bvh` under `kernel` into `layout` (kWide4 or kWide8), greedily by area.
  static absl::StatusOr<WideTree> Build(const Bvh& bvh, Kernel kernel, Layout layout = DefaultWideLayout());
  /// Collapses `bvh` for the rays it will answer (CollapseBvhForRays: the treelets and the
  /// per-octant orders chosen by the exact wide cost of `rays`, never costlier on them than
  /// the greedy collapse); greedily when `rays` is empty. At most kCollapseRays rays are used,
  /// evenly strided, so that the time stays bounded on a large ray set.
  static absl::StatusOr<WideTree> BuildForRays(const Bvh& bvh, Kernel kernel, const Scene& scene, std::span<const Ray> rays,
                                               Layout layout = DefaultWideLayout());
  static constexpr size_t kCollapseRays = 65536;
  TraceStats Occluded(const Scene& scene, std::span<const Ray> rays, const TraceOptions& o, uint8_t* occluded,
                      WideCounters* counted = nullptr) const;
  void Intersect(const Scene& scene, std::span<const Ray> rays, const TraceOptions& o, Hit* hits) const;
  size_t MemoryBytes() const;
  double BuildMs() const;
};

/// The same through Embree's own BVH and entry point.
TraceStats TraceOccludedEmbree(const EmbreeScene& embree, std::span<const Ray> rays,
                               EmbreeVariant variant, int threads, uint8_t* occluded,
                               AlphaMode alpha = AlphaMode::kExact, std::optional<Precision> precision = std::nullopt);

}  // namespace srdh
