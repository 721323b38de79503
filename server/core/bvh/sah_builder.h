// The SAH tree, built by Embree's BVH builder (rtcBuildBVH) into our own node type.
#pragma once

#include <embree3/rtcore.h>

#include <mutex>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/flatten.h"
#include "core/bvh/bvh.h"
#include "core/scene/scene.h"

namespace srdh {

struct SahBuildOptions {
  /// Embree's HIGH quality builder with spatial splits (SBVH). A triangle may then sit in
  /// several leaves. Off by default: it measured 2-5x the build time for no
  /// gain in tracing speed. Without splits Embree's binned SAH builder (MEDIUM) is used;
  /// rtcBuildBVH's HIGH quality without a splitPrimitive callback silently builds MEDIUM.
  bool spatial_splits = false;
  /// Embree's SAH decides each leaf's size up to this many triangles.
  int max_leaf_size = 8;
  /// SAH constants: cost of one box test and of one triangle test (c_b and c_p).
  float traversal_cost = 1.0f;
  float intersection_cost = 1.0f;
};

/// Binned-SAH subtrees built by Embree's builder into BuildNodes (flatten.h). The nodes live
/// in Embree's allocators, released with this object: keep it until the tree is flattened.
class EmbreeSubtrees {
 public:
  EmbreeSubtrees() = default;
  ~EmbreeSubtrees();
  EmbreeSubtrees(const EmbreeSubtrees&) = delete;
  EmbreeSubtrees& operator=(const EmbreeSubtrees&) = delete;

  /// The subtree over scene triangles `ids`, at most `max_depth` levels. Thread-safe.
  /// `boxes`, if given: every scene triangle's box, already computed (else from the scene).
  absl::StatusOr<BuildNode*> Build(const Scene& scene, std::span<const uint32_t> ids,
                                   const SahBuildOptions& options, int max_depth,
                                   const std::vector<Bounds3>* boxes = nullptr);

 private:
  std::mutex mu_;
  std::vector<RTCBVH> handles_;
};

/// Builds the binary SAH BVH of the scene and flattens it (depth-first, 32-byte nodes,
/// triangles in leaf order, left child = smaller centre on the split axis, order field
/// front-to-back). `build_ms`, if given, receives the build time (Embree plus flattening).
absl::StatusOr<Bvh> BuildSahBvh(const Scene& scene, const SahBuildOptions& options = {},
                                double* build_ms = nullptr);

}  // namespace srdh
