// Part of the wide kernels (core/simd/wide_kernels_impl.h), compiled once per SIMD path: a
// ray's values for the kernels and the slab tests on 4 and 8 boxes (Planes4, Planes8), the
// node's box test per width (BoxTester), and the scalar test of one box (BoxHit).
#pragma once

#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS (the path's namespace) before including the wide kernels"
#endif

#include <immintrin.h>

#include <cstdint>

#include "core/bvh/intersect.h"  // kBoxExitScale (a constant)
#include "core/simd/simd.h"

namespace srdh::SRDH_SIMD_NS {
namespace {

/// Per-ray values for the kernels.
struct RayS {
  float org[3], dir[3], inv[3];
  float tmin, tmax;
  int near_row[3], far_row[3];  ///< rows of WideNode::bounds for the near and far planes
  uint32_t octant;

  RayS() = default;
  explicit RayS(const Ray& r) { Init(r); }
  void Init(const Ray& r) {
    const float o[3] = {r.org.x, r.org.y, r.org.z};
    const float d[3] = {r.dir.x, r.dir.y, r.dir.z};
    octant = 0;
    for (int a = 0; a < 3; ++a) {
      org[a] = o[a];
      dir[a] = d[a];
      inv[a] = 1.0f / d[a];
      bool neg = __builtin_signbit(d[a]);
      near_row[a] = a + (neg ? 3 : 0);
      far_row[a] = a + (neg ? 0 : 3);
      octant |= OctantBit(neg, a);
    }
    tmin = r.tmin;
    tmax = r.tmax;
  }
};

/// Broadcast ray values for box tests.
struct Ray4 {
  __m128 org[3], inv[3], tmin, tmax;
  Ray4() = default;
  explicit Ray4(const RayS& r) { Init(r); }
  void Init(const RayS& r) {
    for (int a = 0; a < 3; ++a) {
      org[a] = _mm_set1_ps(r.org[a]);
      inv[a] = _mm_set1_ps(r.inv[a]);
    }
    tmin = _mm_set1_ps(r.tmin);
    tmax = _mm_set1_ps(r.tmax);
  }
};

/// The near and far planes of 4 boxes for one octant, and the slab test on them: the one
/// implementation of the 4-lane box test. A node's child boxes (columns col..col+3 of a node
/// with `stride` columns) are tested against one ray's broadcast values; one box's planes,
/// broadcast, against 4 rays' values. Either way each lane computes the binary traversal's
/// test (intersect.h) operation for operation.
struct Planes4 {
  __m128 n[3], f[3];
  Planes4(const float* bounds, int stride, int col, const int* near_row, const int* far_row) {
    for (int a = 0; a < 3; ++a) {
      n[a] = _mm_load_ps(bounds + near_row[a] * stride + col);
      f[a] = _mm_load_ps(bounds + far_row[a] * stride + col);
    }
  }
  /// All ones in the lanes that enter [tmin, t_max]; their entry distances in `t_entry` if asked.
  __m128 Test(const __m128* org, const __m128* inv, __m128 tmin, __m128 t_max, __m128* t_entry = nullptr) const {
    const __m128 inf = _mm_set1_ps(__builtin_inff());
    const __m128 scale = _mm_set1_ps(kBoxExitScale);
    __m128 nt[3], ft[3];
    for (int a = 0; a < 3; ++a) {
      nt[a] = _mm_mul_ps(_mm_sub_ps(n[a], org[a]), inv[a]);
      ft[a] = _mm_mul_ps(_mm_sub_ps(f[a], org[a]), inv[a]);
    }
    const __m128 tnear = _mm_max_ps(nt[0], _mm_max_ps(nt[1], _mm_max_ps(nt[2], tmin)));
    __m128 tfar = _mm_min_ps(ft[0], _mm_min_ps(ft[1], _mm_min_ps(ft[2], inf)));
    tfar = _mm_mul_ps(_mm_min_ps(t_max, tfar), scale);  // both ends widened: see kBoxExitScale
    if (t_entry) *t_entry = tnear;
    return _mm_cmple_ps(tnear, tfar);
  }
  __m128 Hit(const Ray4& v) const { return Test(v.org, v.inv, v.tmin, v.tmax); }
};

/// Slab test of 4 child boxes starting at column `col`; returns the hit mask and, if asked,
/// the entry distances.
inline uint32_t BoxMask4(const float* bounds, int stride, int col, const RayS& r, const Ray4& v,
                         __m128 t_max, __m128* t_entry) {
  const Planes4 p(bounds, stride, col, r.near_row, r.far_row);
  return static_cast<uint32_t>(_mm_movemask_ps(p.Test(v.org, v.inv, v.tmin, t_max, t_entry)));
}

#if defined(__AVX2__)
struct Ray8 {
  __m256 org[3], inv[3], tmin, tmax;
  Ray8() = default;
  explicit Ray8(const RayS& r) { Init(r); }
  void Init(const RayS& r) {
    for (int a = 0; a < 3; ++a) {
      org[a] = _mm256_set1_ps(r.org[a]);
      inv[a] = _mm256_set1_ps(r.inv[a]);
    }
    tmin = _mm256_set1_ps(r.tmin);
    tmax = _mm256_set1_ps(r.tmax);
  }
};

/// The same for 8 boxes: a node's 8 child boxes against one ray, or one box against 8 rays.
struct Planes8 {
  __m256 n[3], f[3];
  Planes8(const float* bounds, const int* near_row, const int* far_row) {
    for (int a = 0; a < 3; ++a) {
      n[a] = _mm256_load_ps(bounds + near_row[a] * 8);
      f[a] = _mm256_load_ps(bounds + far_row[a] * 8);
    }
  }
  /// One box (min x y z, max x y z) in every lane.
  static Planes8 Broadcast(const float* box, const int* near_row, const int* far_row) {
    Planes8 p;
    for (int a = 0; a < 3; ++a) {
      p.n[a] = _mm256_set1_ps(box[near_row[a]]);
      p.f[a] = _mm256_set1_ps(box[far_row[a]]);
    }
    return p;
  }
  __m256 Test(const __m256* org, const __m256* inv, __m256 tmin, __m256 t_max, __m256* t_entry = nullptr) const {
    const __m256 inf = _mm256_set1_ps(__builtin_inff());
    const __m256 scale = _mm256_set1_ps(kBoxExitScale);
    __m256 nt[3], ft[3];
    for (int a = 0; a < 3; ++a) {
      nt[a] = _mm256_mul_ps(_mm256_sub_ps(n[a], org[a]), inv[a]);
      ft[a] = _mm256_mul_ps(_mm256_sub_ps(f[a], org[a]), inv[a]);
    }
    const __m256 tnear = _mm256_max_ps(nt[0], _mm256_max_ps(nt[1], _mm256_max_ps(nt[2], tmin)));
    __m256 tfar = _mm256_min_ps(ft[0], _mm256_min_ps(ft[1], _mm256_min_ps(ft[2], inf)));
    tfar = _mm256_mul_ps(_mm256_min_ps(t_max, tfar), scale);  // both ends widened: see kBoxExitScale
    if (t_entry) *t_entry = tnear;
    return _mm256_cmp_ps(tnear, tfar, _CMP_LE_OQ);
  }
  __m256 Hit(const Ray8& v) const { return Test(v.org, v.inv, v.tmin, v.tmax); }

 private:
  Planes8() = default;
};

inline uint32_t BoxMask8(const float* bounds, const RayS& r, const Ray8& v, __m256 t_max, __m256* t_entry) {
  const Planes8 p(bounds, r.near_row, r.far_row);
  return static_cast<uint32_t>(_mm256_movemask_ps(p.Test(v.org, v.inv, v.tmin, t_max, t_entry)));
}
#endif

/// The ray's values for a W-wide node, and the node's box test.
template <int W>
struct BoxTester;

template <>
struct BoxTester<4> {
  Ray4 v;
  BoxTester() = default;
  explicit BoxTester(const RayS& r) : v(r) {}
  void Init(const RayS& r) { v.Init(r); }
  uint32_t Mask(const WideNode<4>& n, const RayS& r, float t_max, float* t_entry) const {
    __m128 e;
    uint32_t m = BoxMask4(&n.bounds[0][0], 4, 0, r, v, _mm_set1_ps(t_max), t_entry ? &e : nullptr);
    if (t_entry) _mm_storeu_ps(t_entry, e);
    return m;
  }
};

template <>
struct BoxTester<8> {
#if defined(__AVX2__)
  Ray8 v;
  BoxTester() = default;
  explicit BoxTester(const RayS& r) : v(r) {}
  void Init(const RayS& r) { v.Init(r); }
  uint32_t Mask(const WideNode<8>& n, const RayS& r, float t_max, float* t_entry) const {
    __m256 e;
    uint32_t m = BoxMask8(&n.bounds[0][0], r, v, _mm256_set1_ps(t_max), t_entry ? &e : nullptr);
    if (t_entry) _mm256_storeu_ps(t_entry, e);
    return m;
  }
#else
  Ray4 v;
  BoxTester() = default;
  explicit BoxTester(const RayS& r) : v(r) {}
  void Init(const RayS& r) { v.Init(r); }
  uint32_t Mask(const WideNode<8>& n, const RayS& r, float t_max, float* t_entry) const {
    __m128 tm = _mm_set1_ps(t_max), e0, e1;
    uint32_t lo = BoxMask4(&n.bounds[0][0], 8, 0, r, v, tm, t_entry ? &e0 : nullptr);
    uint32_t hi = BoxMask4(&n.bounds[0][0], 8, 4, r, v, tm, t_entry ? &e1 : nullptr);
    if (t_entry) {
      _mm_storeu_ps(t_entry, e0);
      _mm_storeu_ps(t_entry + 4, e1);
    }
    return lo | (hi << 4);
  }
#endif
};

/// The single-ray slab test on one box, operation for operation as a lane of Planes4/Planes8::Test
/// does it (maxps/minps keep their second operand when the first is NaN).
inline bool BoxHit(const float* box, const RayS& r) {
  auto max2 = [](float a, float b) { return a > b ? a : b; };
  auto min2 = [](float a, float b) { return a < b ? a : b; };
  float n[3], f[3];
  for (int a = 0; a < 3; ++a) {
    n[a] = (box[r.near_row[a]] - r.org[a]) * r.inv[a];
    f[a] = (box[r.far_row[a]] - r.org[a]) * r.inv[a];
  }
  float tnear = max2(n[0], max2(n[1], max2(n[2], r.tmin)));
  float tfar = min2(f[0], min2(f[1], min2(f[2], __builtin_inff())));
  tfar = min2(r.tmax, tfar) * kBoxExitScale;
  return tnear <= tfar;
}

}  // namespace
}  // namespace srdh::SRDH_SIMD_NS
