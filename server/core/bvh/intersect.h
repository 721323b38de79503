// The one place where the ray-box and ray-triangle tests live. Every traversal (any-hit,
// closest-hit, each kernel, later wide layouts) calls these.
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

#include "core/bvh/node.h"
#include "core/rays/ray.h"

namespace srdh {

/// Widening of a box's exit distance so that rounding in the slab test never drops a box
/// the ray really enters: 1 + 2 gamma(3), gamma(n) = n eps / (1 - n eps), eps = 2^-24
/// (Pharr, Jakob, Humphreys, "Physically Based Rendering", 3rd ed., 3.9.2).
inline constexpr float kBoxExitScale = 1.0f + 2.0f * (3 * 0x1p-24f) / (1 - 3 * 0x1p-24f);

/// A direction component smaller than this in magnitude is replaced by it (with its sign)
/// before taking the reciprocal, so that the slab test never computes 0 * inf = NaN when
/// an origin lies exactly on a box plane (Embree does the same, `rcp_safe`).
inline constexpr float kMinDirComponent = 1e-18f;

/// Per-ray values the tests reuse at every node.
struct RayPrecomp {
  Vec3 org;
  Vec3 dir;
  Vec3 inv_dir;
  float tmin;
  float tmax;
  uint8_t dir_neg[3];  ///< 1 when the direction on that axis is negative

  explicit RayPrecomp(const Ray& r) : org(r.org), dir(r.dir), tmin(r.tmin), tmax(r.tmax) {
    for (int a = 0; a < 3; ++a) {
      float d = dir[a];
      float safe = std::fabs(d) < kMinDirComponent ? std::copysign(kMinDirComponent, d) : d;
      inv_dir[a] = 1.0f / safe;
      dir_neg[a] = std::signbit(d) ? 1 : 0;
    }
  }
};

/// Slab test of `node`'s box against the ray's interval [tmin, t_max]. Inclusive at both
/// ends; NaN-free for any finite origin and non-zero direction.
inline bool IntersectBox(const Node& node, const RayPrecomp& r, float t_max, float* t_entry) {
  float t0x = (node.bounds_min[0] - r.org.x) * r.inv_dir.x;
  float t1x = (node.bounds_max[0] - r.org.x) * r.inv_dir.x;
  float t0y = (node.bounds_min[1] - r.org.y) * r.inv_dir.y;
  float t1y = (node.bounds_max[1] - r.org.y) * r.inv_dir.y;
  float t0z = (node.bounds_min[2] - r.org.z) * r.inv_dir.z;
  float t1z = (node.bounds_max[2] - r.org.z) * r.inv_dir.z;
  float tnear = std::max(std::max(std::min(t0x, t1x), std::min(t0y, t1y)),
                         std::max(std::min(t0z, t1z), r.tmin));
  float tfar = std::min(std::min(std::max(t0x, t1x), std::max(t0y, t1y)), std::max(t0z, t1z));
  tfar = std::min(tfar * kBoxExitScale, t_max);
  *t_entry = tnear;
  return tnear <= tfar;
}

/// Moller-Trumbore ("Fast, Minimum Storage Ray/Triangle Intersection", 1997), two-sided,
/// edges inclusive. A hit needs t in [tmin, t_max]; writes t and barycentrics (u, v) of
/// corners 1 and 2.
inline bool IntersectTriangle(const LeafTriangle& tri, const RayPrecomp& r, float t_max,
                              float* t, float* u, float* v) {
  Vec3 pvec = Cross(r.dir, tri.e2);
  float det = Dot(tri.e1, pvec);
  if (det == 0.0f || !std::isfinite(det)) return false;
  float inv_det = 1.0f / det;
  Vec3 tvec = r.org - tri.v0;
  float bu = Dot(tvec, pvec) * inv_det;
  if (!(bu >= 0.0f && bu <= 1.0f)) return false;
  Vec3 qvec = Cross(tvec, tri.e1);
  float bv = Dot(r.dir, qvec) * inv_det;
  if (!(bv >= 0.0f && bu + bv <= 1.0f)) return false;
  float th = Dot(tri.e2, qvec) * inv_det;
  if (!(th >= r.tmin && th <= t_max)) return false;
  *t = th;
  *u = bu;
  *v = bv;
  return true;
}

}  // namespace srdh
