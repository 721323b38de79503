// A double-precision reference for the float traversals, brute force over every triangle.
//
// It answers with a verdict, not a bit: where the float tracers' rounding could decide either
// way (a ray within their error bound of an edge, of a vertex, of tmin or tmax, of a degenerate
// triangle's zero area, or of an alpha texel's edge), the answer is ambiguous and either float
// answer is right. Everywhere else the float answer must equal the reference's.
#pragma once

#include <cstdint>

#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh::testing {

enum class Verdict { kFree, kOccluded, kAmbiguous };
const char* VerdictName(Verdict v);

struct ReferenceOptions {
  /// A barycentric margin the float test adds on purpose (FAST's kEdgeMargin): a hit within
  /// it counts as possible, never as certain.
  double edge_margin = 0;
  /// Alpha-tested triangles are tested against their masks (EXACT); false treats them as
  /// opaque (OPAQUE).
  bool alpha = true;
};

/// What the float traversal may answer for an any-hit query of `ray`.
Verdict ReferenceOccluded(const Scene& scene, const Ray& ray, const ReferenceOptions& options = {});

struct ReferenceHit {
  bool valid = false;
  bool ambiguous = false;  ///< another surface, or none, is within the float error bound
  double t = 0;
  uint32_t triangle = 0;
};

/// The nearest hit in [tmin, tmax], with alpha masks.
ReferenceHit ReferenceClosestHit(const Scene& scene, const Ray& ray);

/// Whether `answer` (1 = occluded) is one the reference allows.
inline bool Allowed(Verdict v, bool answer) {
  return v == Verdict::kAmbiguous || answer == (v == Verdict::kOccluded);
}

}  // namespace srdh::testing
