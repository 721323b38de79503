// Closest hits (Intersect) through the engine, as AnswerOccluded is for occlusion: a snapshot
// and validated rays in, columns of answers out. No proto: rpc/convert.cc packs them.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "core/ray.h"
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

}  // namespace srdh::service
