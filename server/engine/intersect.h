// Closest hits (Intersect) through the engine, as AnswerOccluded is for occlusion: a snapshot
// and validated rays in, columns of answers out. No proto: rpc/convert.cc packs them.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/status.h"
#include "core/ray.h"
#include "core/scene/frame.h"
#include "engine/snapshot.h"

namespace srdh::service {

/// One closest hit per ray, column by column. A miss has t = +inf, triangle Hit::kNone and
/// zeros for its barycentrics and normal.
struct IntersectResult {
  std::vector<float> t;
  std::vector<uint32_t> triangle;
  std::vector<float> uv;      ///< 2 per ray: the barycentrics of corners 1 and 2
  std::vector<float> normal;  ///< 3 per ray: the unit geometric normal
  size_t size() const { return t.size(); }
  bool valid(size_t i) const { return triangle[i] != Hit::kNone; }
};

/// The closest hit of each of `rays` (in the scene's frame) on the wide SAH tree.
IntersectResult AnswerIntersect(const SceneSnapshot& snap, std::span<const Ray> rays, int threads);

/// Each hit's t back in its world ray's terms, where SceneFrame::ToLocal rescaled the
/// direction; INVALID_ARGUMENT naming the ray when that t lies beyond float's range.
absl::Status HitsToWorld(const SceneFrame::Moves& moves, IntersectResult* hits);

/// Removes the rays at `indices` (ascending) from `rays`, keeping the order of the rest.
void DropRays(std::span<const uint32_t> indices, std::vector<Ray>* rays);

}  // namespace srdh::service
