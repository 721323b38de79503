// The one place where the ray-box and ray-triangle tests live. Every traversal (any-hit,
// closest-hit, each kernel, later wide layouts) calls these.
#pragma once

#include <cmath>
#include <utility>
#include <cstdint>
#include <limits>

#include "core/bvh/node.h"
#include "core/ray.h"

namespace srdh {

/// Widening of the far end of the slab test, min(box exit, t_max), so that rounding never
/// drops a box holding a hit the triangle test accepts within [tmin, tmax]. Two errors meet
/// there: the slab test's own (the computed entry may exceed the true one by 2 gamma(3),
/// gamma(n) = n eps / (1 - n eps), eps = 2^-24: Ize, "Robust BVH Ray Traversal", JCGT 2013),
/// and the triangle test's t, which for an origin far from the triangle (up to the 1.844e18
/// rays are held to) carries an error of several ulps of t. So t_max is widened with the
/// exit, by 2^-20 (64 ulps of t): a triangle the test accepts at t = tmax (or tmin) is never
/// lost to its leaf box. A box entered just beyond tmax is visited and finds nothing; the
/// triangle test alone decides the interval's ends. Every box test (binary, wide, stream,
/// every SIMD path) computes exactly this.
inline constexpr float kBoxExitScale = 1.0f + 0x1p-20f;

/// Per-ray values the tests reuse at every node. `inv_dir` is the exact reciprocal, so a
/// zero direction component gives +-inf (by the sign of the zero).
struct RayPrecomp {
  Vec3 org;
  Vec3 dir;
  Vec3 inv_dir;
  float tmin;
  float tmax;
  uint8_t dir_neg[3];  ///< 1 when the direction on that axis is negative (or -0)

  explicit RayPrecomp(const Ray& r) : org(r.org), dir(r.dir), tmin(r.tmin), tmax(r.tmax) {
    for (int a = 0; a < 3; ++a) {
      inv_dir[a] = 1.0f / dir[a];
      dir_neg[a] = std::signbit(dir[a]) ? 1 : 0;
    }
  }
};

/// max(a, b) that returns b when a is NaN; b is never NaN here.
inline float MaxOrSecond(float a, float b) { return a > b ? a : b; }
/// min(a, b) that returns b when a is NaN.
inline float MinOrSecond(float a, float b) { return a < b ? a : b; }

/// Slab test of `node`'s box against the ray's interval [tmin, t_max], inclusive at both
/// ends (Williams, Barrus, Morley, Shirley, "An Efficient and Robust Ray-Box Intersection
/// Algorithm", 2005: near and far planes picked by the direction's sign). The only NaN it
/// can meet is 0 * inf, from a zero direction component whose origin lies exactly on that
/// slab's plane; that plane is then dropped, so a ray lying in a face or along an edge of
/// the box counts as inside.
inline bool IntersectBox(const float* b, const RayPrecomp& r, float t_max, float* t_entry) {
  // b: min x y z, then max x y z
  float nx = (b[3 * r.dir_neg[0] + 0] - r.org.x) * r.inv_dir.x;
  float fx = (b[3 * (1 - r.dir_neg[0]) + 0] - r.org.x) * r.inv_dir.x;
  float ny = (b[3 * r.dir_neg[1] + 1] - r.org.y) * r.inv_dir.y;
  float fy = (b[3 * (1 - r.dir_neg[1]) + 1] - r.org.y) * r.inv_dir.y;
  float nz = (b[3 * r.dir_neg[2] + 2] - r.org.z) * r.inv_dir.z;
  float fz = (b[3 * (1 - r.dir_neg[2]) + 2] - r.org.z) * r.inv_dir.z;
  float tnear = MaxOrSecond(nx, MaxOrSecond(ny, MaxOrSecond(nz, r.tmin)));
  constexpr float kInf = std::numeric_limits<float>::infinity();
  float tfar = MinOrSecond(fx, MinOrSecond(fy, MinOrSecond(fz, kInf)));
  tfar = std::min(tfar, t_max) * kBoxExitScale;
  *t_entry = tnear;
  return tnear <= tfar;
}

inline bool IntersectBox(const Node& node, const RayPrecomp& r, float t_max, float* t_entry) {
  return IntersectBox(node.bounds, r, t_max, t_entry);
}

/// The same test for a builder's candidate box (6 floats: min then max).
inline bool IntersectBox(const float* box, const RayPrecomp& r) {
  float t;
  return IntersectBox(box, r, r.tmax, &t);
}
inline bool IntersectBox(const Bounds3& box, const RayPrecomp& r) { return IntersectBox(&box.min.x, r); }

/// The margin of FAST's edge tests, in barycentrics: a ray that rounding puts just outside a
/// triangle's edge still hits it, so that a ray through an edge shared by two triangles is not
/// lost to both (it may hit both, which any-hit does not mind). 2^-20, about 64 float ulps of 1.
inline constexpr float kEdgeMargin = 0x1p-20f;

/// Moller-Trumbore ("Fast, Minimum Storage Ray/Triangle Intersection", 1997), two-sided,
/// edges inclusive, widened by kEdgeMargin. A hit needs t in [tmin, t_max]; writes t and barycentrics (u, v) of
/// corners 1 and 2.
inline bool IntersectTriangle(const LeafTriangle& tri, const RayPrecomp& r, float t_max,
                              float* t, float* u, float* v) {
  const Vec3 e1 = tri.v1 - tri.v0, e2 = tri.v2 - tri.v0;
  Vec3 pvec = Cross(r.dir, e2);
  float det = Dot(e1, pvec);
  if (det == 0.0f || !std::isfinite(det)) return false;
  float inv_det = 1.0f / det;
  Vec3 tvec = r.org - tri.v0;
  float bu = Dot(tvec, pvec) * inv_det;
  if (!(bu >= -kEdgeMargin && bu <= 1.0f + kEdgeMargin)) return false;
  Vec3 qvec = Cross(tvec, e1);
  float bv = Dot(r.dir, qvec) * inv_det;
  if (!(bv >= -kEdgeMargin && bu + bv <= 1.0f + kEdgeMargin)) return false;
  float th = Dot(e2, qvec) * inv_det;
  if (!(th >= r.tmin && th <= t_max)) return false;
  *t = th;
  *u = bu;
  *v = bv;
  return true;
}

/// Per-ray values of the watertight ray/triangle test (Woop, Benthin and Wald, "Watertight
/// Ray/Triangle Intersection", JCGT 2013): the axis the ray moves along most becomes z, and a
/// shear maps the ray onto the z axis. Every triangle's vertices are transformed by exactly
/// the same operations, so two triangles sharing an edge see the same edge: a ray cannot pass
/// between them.
struct WatertightRay {
  Vec3 org;
  float tmin, tmax;
  int kx, ky, kz;
  float sx, sy, sz;
  WatertightRay() = default;
  explicit WatertightRay(const Ray& r) : org(r.org), tmin(r.tmin), tmax(r.tmax) {
    float ax = std::fabs(r.dir.x), ay = std::fabs(r.dir.y), az = std::fabs(r.dir.z);
    kz = ax > ay ? (ax > az ? 0 : 2) : (ay > az ? 1 : 2);
    kx = kz == 2 ? 0 : kz + 1;
    ky = kx == 2 ? 0 : kx + 1;
    if (r.dir[kz] < 0) std::swap(kx, ky);  // keeps the winding, so that signs mean sides
    sx = r.dir[kx] / r.dir[kz];
    sy = r.dir[ky] / r.dir[kz];
    sz = 1.0f / r.dir[kz];
  }
};

/// The watertight test, two-sided, edges and vertices inclusive, on the triangle's own
/// vertices (a, b, c: corners 0, 1, 2). Where an edge function is exactly 0 in float, the
/// three are recomputed in double, as the paper does. A hit needs t in [tmin, t_max]; writes t
/// and barycentrics (u, v) of corners 1 and 2, as IntersectTriangle does.
inline bool IntersectTriangleWatertight(const WatertightRay& r, const Vec3& a, const Vec3& b, const Vec3& c, float t_max,
                                        float* t, float* u, float* v) {
  const Vec3 A = a - r.org, B = b - r.org, C = c - r.org;
  const float ax = A[r.kx] - r.sx * A[r.kz], ay = A[r.ky] - r.sy * A[r.kz];
  const float bx = B[r.kx] - r.sx * B[r.kz], by = B[r.ky] - r.sy * B[r.kz];
  const float cx = C[r.kx] - r.sx * C[r.kz], cy = C[r.ky] - r.sy * C[r.kz];
  float U = cx * by - cy * bx, V = ax * cy - ay * cx, W = bx * ay - by * ax;
  if (U == 0.0f || V == 0.0f || W == 0.0f) {
    U = static_cast<float>(double{cx} * double{by} - double{cy} * double{bx});
    V = static_cast<float>(double{ax} * double{cy} - double{ay} * double{cx});
    W = static_cast<float>(double{bx} * double{ay} - double{by} * double{ax});
  }
  if ((U < 0.0f || V < 0.0f || W < 0.0f) && (U > 0.0f || V > 0.0f || W > 0.0f)) return false;
  const float det = U + V + W;
  if (det == 0.0f || !std::isfinite(det)) return false;
  const float T = U * (r.sz * A[r.kz]) + V * (r.sz * B[r.kz]) + W * (r.sz * C[r.kz]);
  const float inv_det = 1.0f / det;
  const float th = T * inv_det;
  if (!(th >= r.tmin && th <= t_max)) return false;
  *t = th;
  *u = V * inv_det;
  *v = W * inv_det;
  return true;
}

}  // namespace srdh
