// Part of the wide kernels (core/simd/wide_kernels_impl.h), compiled once per SIMD path: the
// triangle tests on a pack of 4 (Moller-Trumbore at FAST, the watertight test at ROBUST) and
// a leaf's any-hit test built on them.
#pragma once

#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS (the path's namespace) before including the wide kernels"
#endif

#include <immintrin.h>

#include <cstdint>

#include "core/bvh/intersect.h"  // kEdgeMargin (a constant) and WatertightRay (plain data)
#include "core/bvh/watertight.h"  // the watertight test, out of line
#include "core/simd/wide_boxes.h"

namespace srdh::SRDH_SIMD_NS {
namespace {

/// Moller-Trumbore on four triangles, exactly as IntersectTriangle: returns the lanes hit in
/// [tmin, t_max] and writes their t, u, v.
template <bool kEarlyExit = true>
__attribute__((always_inline)) inline uint32_t TriangleMask(const TrianglePack& p, const RayS& r, float t_max, float* t, float* u, float* v) {
  const __m128 dx = _mm_set1_ps(r.dir[0]), dy = _mm_set1_ps(r.dir[1]), dz = _mm_set1_ps(r.dir[2]);
  const __m128 v0x = _mm_load_ps(p.v0[0]), v0y = _mm_load_ps(p.v0[1]), v0z = _mm_load_ps(p.v0[2]);
  const __m128 e1x = _mm_sub_ps(_mm_load_ps(p.v1[0]), v0x), e1y = _mm_sub_ps(_mm_load_ps(p.v1[1]), v0y),
               e1z = _mm_sub_ps(_mm_load_ps(p.v1[2]), v0z);
  const __m128 e2x = _mm_sub_ps(_mm_load_ps(p.v2[0]), v0x), e2y = _mm_sub_ps(_mm_load_ps(p.v2[1]), v0y),
               e2z = _mm_sub_ps(_mm_load_ps(p.v2[2]), v0z);
  // pvec = dir x e2
  __m128 px = _mm_sub_ps(_mm_mul_ps(dy, e2z), _mm_mul_ps(dz, e2y));
  __m128 py = _mm_sub_ps(_mm_mul_ps(dz, e2x), _mm_mul_ps(dx, e2z));
  __m128 pz = _mm_sub_ps(_mm_mul_ps(dx, e2y), _mm_mul_ps(dy, e2x));
  __m128 det = _mm_add_ps(_mm_add_ps(_mm_mul_ps(e1x, px), _mm_mul_ps(e1y, py)), _mm_mul_ps(e1z, pz));
  const __m128 zero = _mm_setzero_ps(), one = _mm_set1_ps(1.0f);
  const __m128 abs_mask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  __m128 ok = _mm_and_ps(_mm_cmpneq_ps(det, zero), _mm_cmplt_ps(_mm_and_ps(det, abs_mask), _mm_set1_ps(__builtin_inff())));
  if (kEarlyExit && _mm_movemask_ps(ok) == 0) return 0;
  __m128 inv_det = _mm_div_ps(one, det);
  __m128 tx = _mm_sub_ps(_mm_set1_ps(r.org[0]), v0x);
  __m128 ty = _mm_sub_ps(_mm_set1_ps(r.org[1]), v0y);
  __m128 tz = _mm_sub_ps(_mm_set1_ps(r.org[2]), v0z);
  __m128 bu = _mm_mul_ps(_mm_add_ps(_mm_add_ps(_mm_mul_ps(tx, px), _mm_mul_ps(ty, py)), _mm_mul_ps(tz, pz)), inv_det);
  const __m128 lo = _mm_set1_ps(-kEdgeMargin), hi = _mm_set1_ps(1.0f + kEdgeMargin);
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmpge_ps(bu, lo), _mm_cmple_ps(bu, hi)));
  if (kEarlyExit && _mm_movemask_ps(ok) == 0) return 0;
  // qvec = tvec x e1
  __m128 qx = _mm_sub_ps(_mm_mul_ps(ty, e1z), _mm_mul_ps(tz, e1y));
  __m128 qy = _mm_sub_ps(_mm_mul_ps(tz, e1x), _mm_mul_ps(tx, e1z));
  __m128 qz = _mm_sub_ps(_mm_mul_ps(tx, e1y), _mm_mul_ps(ty, e1x));
  __m128 bv = _mm_mul_ps(_mm_add_ps(_mm_add_ps(_mm_mul_ps(dx, qx), _mm_mul_ps(dy, qy)), _mm_mul_ps(dz, qz)), inv_det);
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmpge_ps(bv, lo), _mm_cmple_ps(_mm_add_ps(bu, bv), hi)));
  __m128 th = _mm_mul_ps(_mm_add_ps(_mm_add_ps(_mm_mul_ps(e2x, qx), _mm_mul_ps(e2y, qy)), _mm_mul_ps(e2z, qz)), inv_det);
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmpge_ps(th, _mm_set1_ps(r.tmin)), _mm_cmple_ps(th, _mm_set1_ps(t_max))));
  uint32_t mask = static_cast<uint32_t>(_mm_movemask_ps(ok));
  if (mask) {
    _mm_storeu_ps(t, th);
    _mm_storeu_ps(u, bu);
    _mm_storeu_ps(v, bv);
  }
  return mask;
}

/// Whether any triangle of a leaf blocks the ray (alpha honoured, lanes in leaf order).
template <bool kEarlyExit = true>
__attribute__((always_inline)) inline bool LeafOccludes(const TrianglePack* packs, uint32_t ref, const Scene& scene, const RayS& r) {
  const TrianglePack* p = packs + LeafFirstPack(ref);
  for (uint32_t k = 0, n = LeafPackCount(ref); k < n; ++k) {
    float t[4], u[4], v[4];
    uint32_t m = TriangleMask<kEarlyExit>(p[k], r, r.tmax, t, u, v);
    while (m) {
      int lane = __builtin_ctz(m);
      m &= m - 1;
      uint32_t id = p[k].id[lane];
      if (!(id & LeafTriangle::kAlphaBit) || scene.AlphaPasses(id & ~LeafTriangle::kAlphaBit, u[lane], v[lane])) return true;
    }
  }
  return false;
}

/// The watertight test (IntersectTriangleWatertight) on four triangles with the same float
/// operations in the same order, so that a lane's answer is the scalar test's. Lanes where an
/// edge function is exactly 0 need the double-precision recomputation: they are returned in
/// `exact` for the scalar test, not decided here.
inline uint32_t WatertightMask(const TrianglePack& p, const WatertightRay& w, float t_max, float* t, float* u, float* v,
                               uint32_t* exact) {
  const __m128 ox = _mm_set1_ps(w.org[w.kx]), oy = _mm_set1_ps(w.org[w.ky]), oz = _mm_set1_ps(w.org[w.kz]);
  const __m128 sx = _mm_set1_ps(w.sx), sy = _mm_set1_ps(w.sy), sz = _mm_set1_ps(w.sz);
  const __m128 Az = _mm_sub_ps(_mm_load_ps(p.v0[w.kz]), oz), Bz = _mm_sub_ps(_mm_load_ps(p.v1[w.kz]), oz),
               Cz = _mm_sub_ps(_mm_load_ps(p.v2[w.kz]), oz);
  const __m128 ax = _mm_sub_ps(_mm_sub_ps(_mm_load_ps(p.v0[w.kx]), ox), _mm_mul_ps(sx, Az));
  const __m128 ay = _mm_sub_ps(_mm_sub_ps(_mm_load_ps(p.v0[w.ky]), oy), _mm_mul_ps(sy, Az));
  const __m128 bx = _mm_sub_ps(_mm_sub_ps(_mm_load_ps(p.v1[w.kx]), ox), _mm_mul_ps(sx, Bz));
  const __m128 by = _mm_sub_ps(_mm_sub_ps(_mm_load_ps(p.v1[w.ky]), oy), _mm_mul_ps(sy, Bz));
  const __m128 cx = _mm_sub_ps(_mm_sub_ps(_mm_load_ps(p.v2[w.kx]), ox), _mm_mul_ps(sx, Cz));
  const __m128 cy = _mm_sub_ps(_mm_sub_ps(_mm_load_ps(p.v2[w.ky]), oy), _mm_mul_ps(sy, Cz));
  const __m128 U = _mm_sub_ps(_mm_mul_ps(cx, by), _mm_mul_ps(cy, bx));
  const __m128 V = _mm_sub_ps(_mm_mul_ps(ax, cy), _mm_mul_ps(ay, cx));
  const __m128 W = _mm_sub_ps(_mm_mul_ps(bx, ay), _mm_mul_ps(by, ax));
  const __m128 zero = _mm_setzero_ps();
  const __m128 any_zero = _mm_or_ps(_mm_or_ps(_mm_cmpeq_ps(U, zero), _mm_cmpeq_ps(V, zero)), _mm_cmpeq_ps(W, zero));
  *exact = static_cast<uint32_t>(_mm_movemask_ps(any_zero));
  const __m128 neg = _mm_or_ps(_mm_or_ps(_mm_cmplt_ps(U, zero), _mm_cmplt_ps(V, zero)), _mm_cmplt_ps(W, zero));
  const __m128 pos = _mm_or_ps(_mm_or_ps(_mm_cmpgt_ps(U, zero), _mm_cmpgt_ps(V, zero)), _mm_cmpgt_ps(W, zero));
  __m128 ok = _mm_andnot_ps(_mm_or_ps(any_zero, _mm_and_ps(neg, pos)), _mm_castsi128_ps(_mm_set1_epi32(-1)));
  if (_mm_movemask_ps(ok) == 0) return 0;
  const __m128 det = _mm_add_ps(_mm_add_ps(U, V), W);
  const __m128 abs_mask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmpneq_ps(det, zero), _mm_cmplt_ps(_mm_and_ps(det, abs_mask), _mm_set1_ps(__builtin_inff()))));
  const __m128 T = _mm_add_ps(_mm_add_ps(_mm_mul_ps(U, _mm_mul_ps(sz, Az)), _mm_mul_ps(V, _mm_mul_ps(sz, Bz))),
                              _mm_mul_ps(W, _mm_mul_ps(sz, Cz)));
  const __m128 inv_det = _mm_div_ps(_mm_set1_ps(1.0f), det);
  const __m128 th = _mm_mul_ps(T, inv_det);
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmpge_ps(th, _mm_set1_ps(w.tmin)), _mm_cmple_ps(th, _mm_set1_ps(t_max))));
  uint32_t mask = static_cast<uint32_t>(_mm_movemask_ps(ok));
  if (mask) {
    _mm_storeu_ps(t, th);
    _mm_storeu_ps(u, _mm_mul_ps(V, inv_det));
    _mm_storeu_ps(v, _mm_mul_ps(W, inv_det));
  }
  return mask;
}

/// The same at Precision::kRobust: the watertight test on the pack's own vertices, the lanes
/// that need it finished in double by the scalar test (out of line), in lane order.
inline bool LeafOccludesRobust(const TrianglePack* packs, uint32_t ref, const Scene& scene, const WatertightRay& w) {
  const TrianglePack* p = packs + LeafFirstPack(ref);
  for (uint32_t k = 0, n = LeafPackCount(ref); k < n; ++k) {
    float t[4], u[4], v[4];
    uint32_t exact = 0;
    uint32_t hit = WatertightMask(p[k], w, w.tmax, t, u, v, &exact);
    for (uint32_t m = hit | exact; m;) {
      int lane = __builtin_ctz(m);
      m &= m - 1;
      uint32_t id = p[k].id[lane];
      if (id == kWideEmpty) continue;
      if (exact & (1u << lane)) {
        if (!WatertightHit(w, p[k], lane, w.tmax, &t[lane], &u[lane], &v[lane])) continue;
      }
      uint32_t tri = id & ~LeafTriangle::kAlphaBit;
      if (!(id & LeafTriangle::kAlphaBit) || scene.AlphaPasses(tri, u[lane], v[lane])) return true;
    }
  }
  return false;
}

}  // namespace
}  // namespace srdh::SRDH_SIMD_NS
