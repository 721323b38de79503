// The wide traversal kernels, written once and compiled once per SIMD path: each including
// translation unit defines SRDH_SIMD_NS (its namespace) and is built with that path's flags
// (server/CMakeLists.txt). Everything here lives in an anonymous namespace and touches
// shared code only through plain data and out-of-line calls (Scene::AlphaPasses), so no
// inline function is emitted with one path's instructions and picked by the linker for
// another.
//
// Numerics are the binary traversal's, operation for operation (intersect.h), and every
// translation unit is built with -ffp-contract=off, so that a wide kernel computes the same
// bits as the scalar code it replaces:
//  - the slab test takes near and far planes by the direction's sign, drops a NaN plane
//    (maxps/minps return their second operand when the first is NaN, as MaxOrSecond does),
//    widens the exit distance by kBoxExitScale, and is inclusive at tmin and tmax;
//  - the triangle test is the same Moller-Trumbore, two-sided, edges inclusive.
#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS before including wide_kernels_impl.h"
#endif

#include <immintrin.h>

#include <cstddef>
#include <cstdint>

#include "core/bvh/intersect.h"  // kBoxExitScale (a constant) and WatertightRay (plain data)
#include "core/bvh/watertight.h"  // the watertight test, out of line
#include "core/simd/simd.h"

namespace srdh::SRDH_SIMD_NS {
namespace {

constexpr int kStackSize = 1024;  // wide depth <= binary depth <= kMaxTreeDepth, W-1 per level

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
      octant |= (neg ? 1u : 0u) << a;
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
    tfar = _mm_min_ps(t_max, _mm_mul_ps(tfar, scale));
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
    tfar = _mm256_min_ps(t_max, _mm256_mul_ps(tfar, scale));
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

inline uint32_t LeafPacks(uint32_t ref) { return (ref >> 24) & 0x7f; }
inline uint32_t LeafFirst(uint32_t ref) { return ref & 0xffffff; }

/// Whether any triangle of a leaf blocks the ray (alpha honoured, lanes in leaf order).
template <bool kEarlyExit = true>
__attribute__((always_inline)) inline bool LeafOccludes(const TrianglePack* packs, uint32_t ref, const Scene& scene, const RayS& r) {
  const TrianglePack* p = packs + LeafFirst(ref);
  for (uint32_t k = 0, n = LeafPacks(ref); k < n; ++k) {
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
  const TrianglePack* p = packs + LeafFirst(ref);
  for (uint32_t k = 0, n = LeafPacks(ref); k < n; ++k) {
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

struct NoVisit {
  void Node(uint32_t) {}
  void Leaf(const TrianglePack*, uint32_t) {}
};

struct CountVisit {
  WideCounters c;
  void Node(uint32_t children) {
    ++c.nodes_visited;
    c.boxes_tested += children;
  }
  void Leaf(const TrianglePack* packs, uint32_t ref) {
    ++c.leaves_visited;
    const TrianglePack* p = packs + LeafFirst(ref);
    for (uint32_t k = 0, n = LeafPacks(ref); k < n; ++k)
      for (int lane = 0; lane < 4; ++lane) c.triangles_tested += p[k].id[lane] != kWideEmpty;
  }
};

struct RecordVisit {
  LeafVisitFn fn;
  void* ctx;
  void Node(uint32_t) {}
  void Leaf(const TrianglePack*, uint32_t ref) { fn(ctx, LeafFirst(ref), LeafPacks(ref)); }
};

/// One ray's any-hit traversal in progress.
template <int W>
struct RayState {
  RayS r;
  BoxTester<W> boxes;
  uint32_t ref = 0;  ///< what the next step looks at (the root first)
  int top = 0;
  uint32_t* stack;
  RayState(const Ray& ray, uint32_t* stack_memory) : r(ray), boxes(r), stack(stack_memory) {}
  RayState(const RayS& ray, uint32_t* stack_memory) : r(ray), boxes(r), stack(stack_memory) {}
};

enum StepResult { kGoOn, kHit, kMiss };

/// The any-hit skeleton, one step: a leaf's triangles, or a node's child boxes all at once.
/// It goes on with the first hit child in the node's stored order and pushes the others
/// behind it (last first), so that children are reached in exactly the binary traversal's
/// order. Nothing is sorted.
template <int W, class Visit, bool kRobust = false, bool kEarlyExit = true>
inline StepResult Step(WideView<W> t, const Scene& scene, RayState<W>& s, Visit& visit, const WatertightRay* w = nullptr) {
  if (s.ref & kWideLeafBit) {
    visit.Leaf(t.packs, s.ref);
    if constexpr (kRobust) {
      if (LeafOccludesRobust(t.packs, s.ref, scene, *w)) return kHit;
    } else {
      if (LeafOccludes<kEarlyExit>(t.packs, s.ref, scene, s.r)) return kHit;
    }
  } else {
    const WideNode<W>& n = t.nodes[s.ref];
    visit.Node(n.count);
    uint32_t mask = s.boxes.Mask(n, s.r, s.r.tmax, nullptr);
    if (mask != 0) {
      if ((mask & (mask - 1)) == 0) {  // one child hit: no order to keep
        s.ref = n.child[__builtin_ctz(mask)];
        return kGoOn;
      }
#if defined(__AVX2__)
      if constexpr (W == 8) {
        // The hit children in the stored order, pushed last first with one store: the
        // octant's order (3 bits per position) spread to bytes, the children and the hit
        // bits permuted by it, reversed, and the hit ones packed to the front.
        uint32_t order;
        __builtin_memcpy(&order, n.orders + 3 * s.r.octant, 4);  // 3 bytes wanted; the 4th is in the node
        __m256i perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(static_cast<long long>(_pdep_u64(order, 0x0707070707070707ull))));
        perm = _mm256_permutevar8x32_epi32(perm, _mm256_setr_epi32(7, 6, 5, 4, 3, 2, 1, 0));  // last position first
        __m256i kids = _mm256_permutevar8x32_epi32(_mm256_load_si256(reinterpret_cast<const __m256i*>(n.child)), perm);
        __m256i bits = _mm256_srlv_epi32(_mm256_set1_epi32(static_cast<int>(mask)), perm);
        uint32_t taken = static_cast<uint32_t>(_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_slli_epi32(bits, 31))));
        int count = __builtin_popcount(taken);
#if defined(__AVX512VL__)
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(s.stack + s.top), _mm256_maskz_compress_epi32(static_cast<__mmask8>(taken), kids));
#else
        // Lane indices of the set bits of `taken`, 3 bits each, spread to bytes.
        uint64_t lanes = _pext_u64(0x0706050403020100ull, _pdep_u64(taken, 0x0101010101010101ull) * 0xff);
        __m256i pick = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(static_cast<long long>(lanes)));
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(s.stack + s.top), _mm256_permutevar8x32_epi32(kids, pick));
#endif
        s.top += count - 1;
        // The next node from the node's own data and a branch on the mask (as tinybvh's
        // "branchy" selection): a correct prediction starts the next node's load before
        // the permutes above are done. It is the entry just stored on top.
        uint32_t ord = order;
        uint32_t slot = ord & 7;
        while (!((mask >> slot) & 1)) {
          ord >>= 3;
          slot = ord & 7;
        }
        s.ref = n.child[slot];
        return kGoOn;
      }
#endif
      uint32_t order;
      if constexpr (W == 8) {
        __builtin_memcpy(&order, n.orders + 3 * s.r.octant, 4);  // 3 bytes wanted; the 4th is in the node
      } else {
        order = n.orders[s.r.octant];
      }
      uint32_t hit[W];
      int count = 0;
      // All W positions, unrolled: positions past the node's children name its empty
      // slots, whose mask bit is 0.
#pragma GCC unroll 8
      for (int k = 0; k < W; ++k) {
        uint32_t slot = order & (W - 1);
        order >>= WideNode<W>::kSlotBits;
        hit[count] = n.child[slot];
        count += (mask >> slot) & 1;
      }
      for (int k = count - 1; k > 0; --k) s.stack[s.top++] = hit[k];
      s.ref = hit[0];
      return kGoOn;
    }
  }
  if (s.top == 0) return kMiss;
  s.ref = s.stack[--s.top];
  return kGoOn;
}

template <int W, class Visit, bool kRobust = false>
inline bool Occluded(WideView<W> t, const Scene& scene, const Ray& ray, Visit& visit) {
  uint32_t stack[kStackSize];
  RayState<W> s(ray, stack);
  WatertightRay w;
  if constexpr (kRobust) w = MakeWatertightRay(ray);
  for (;;) {
    StepResult r = Step<W, Visit, kRobust>(t, scene, s, visit, &w);
    if (r != kGoOn) return r == kHit;
  }
}

/// The closest-hit traversal on the same layout: hit children nearest first, and a popped
/// entry beyond the nearest hit so far is dropped. Ties take the later triangle in leaf
/// order, as the binary Intersect does.
template <int W>
inline Hit Intersect(WideView<W> t, const Scene& scene, const Ray& ray) {
  RayS r(ray);
  BoxTester<W> boxes(r);
  struct Entry {
    uint32_t ref;
    float t;
  };
  Entry stack[kStackSize];
  int top = 0;
  stack[top++] = {0, r.tmin};
  Hit best;
  float t_best = r.tmax;
  while (top > 0) {
    Entry e = stack[--top];
    if (e.t > t_best) continue;
    if (e.ref & kWideLeafBit) {
      const TrianglePack* p = t.packs + LeafFirst(e.ref);
      for (uint32_t k = 0, n = LeafPacks(e.ref); k < n; ++k) {
        float th[4], u[4], v[4];
        uint32_t m = TriangleMask(p[k], r, t_best, th, u, v);
        while (m) {
          int lane = __builtin_ctz(m);
          m &= m - 1;
          uint32_t id = p[k].id[lane];
          if (th[lane] <= t_best &&
              (!(id & LeafTriangle::kAlphaBit) || scene.AlphaPasses(id & ~LeafTriangle::kAlphaBit, u[lane], v[lane]))) {
            t_best = th[lane];
            best = {th[lane], id & ~LeafTriangle::kAlphaBit, u[lane], v[lane]};
          }
        }
      }
      continue;
    }
    const WideNode<W>& n = t.nodes[e.ref];
    float entry[W];
    uint32_t mask = boxes.Mask(n, r, t_best, entry);
    // Insertion by entry distance, farthest pushed first.
    Entry hit[W];
    int count = 0;
    while (mask) {
      int slot = __builtin_ctz(mask);
      mask &= mask - 1;
      Entry c{n.child[slot], entry[slot]};
      int k = count++;
      while (k > 0 && hit[k - 1].t < c.t) {
        hit[k] = hit[k - 1];
        --k;
      }
      hit[k] = c;
    }
    for (int k = 0; k < count; ++k) stack[top++] = hit[k];
  }
  return best;
}

template <int W, bool kRobust = false>
void OccludedRange(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ) {
  NoVisit none;
  for (size_t i = 0; i < n; ++i) occ[i] = Occluded<W, NoVisit, kRobust>(t, scene, rays[i], none);
}

template <int W, bool kRobust = false>
void OccludedCountedRange(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, WideCounters* c) {
  CountVisit count;
  for (size_t i = 0; i < n; ++i) occ[i] = Occluded<W, CountVisit, kRobust>(t, scene, rays[i], count);
  c->nodes_visited += count.c.nodes_visited;
  c->boxes_tested += count.c.boxes_tested;
  c->leaves_visited += count.c.leaves_visited;
  c->triangles_tested += count.c.triangles_tested;
}

template <int W>
void IntersectRange(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, Hit* hits) {
  for (size_t i = 0; i < n; ++i) hits[i] = Intersect<W>(t, scene, rays[i]);
}

template <int W>
bool RecordLeaves(WideView<W> t, const Scene& scene, const Ray& ray, LeafVisitFn fn, void* ctx) {
  RecordVisit visit{fn, ctx};
  return Occluded<W>(t, scene, ray, visit);
}


// ---- The stream kernel ----------------------------------------------------------------
//
// Rays are put into 8 buckets by direction octant, in arrival order (one counting pass),
// and walk the tree in groups of up to 64. A stack entry is a node and the mask of the
// group's rays that entered its box. A node is loaded once per group; each ray of the entry
// tests all its child boxes at once (the single-ray test, bit for bit), which gives one ray
// mask per child; the children are pushed in the octant's stored order, shared by every
// ray of the bucket, so the group follows the learned order exactly as each of its rays
// would. Leaves are tested ray by ray; an occluded ray leaves every mask at once.
//
// The occluder cache: per octant, the last leaves that occluded a ray (most recent first),
// each with its box as its parent node stores it. A new ray tests those first. A ray that
// passes a cached box (the same float test) passes every box above it as well: child boxes
// lie inside their parents' (ValidateWide checks it) and the slab test is monotone in the
// planes (a NaN plane counts as unbounded on both). So a triangle the cache finds is one the
// full traversal would reach, tmax never shrinks in any-hit, and the answer is the
// traversal's, bit for bit. A ray the cache does not answer walks the tree as usual.


/// The single-ray slab test on one box, operation for operation as BoxMask4/8 lane does it
/// (maxps/minps keep their second operand when the first is NaN).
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
  tfar = min2(r.tmax, tfar * kBoxExitScale);
  return tnear <= tfar;
}

template <int W>
inline void SlotBox(const WideNode<W>& n, int slot, float* box) {
  for (int k = 0; k < 6; ++k) box[k] = n.bounds[k][slot];
}

inline uint32_t OctantOf(const Ray& r) {
  return (__builtin_signbit(r.dir.x) ? 1u : 0u) | (__builtin_signbit(r.dir.y) ? 2u : 0u) | (__builtin_signbit(r.dir.z) ? 4u : 0u);
}

constexpr size_t kStreamBlock = 4096;
/// From this many rays at one leaf on, its triangles are tested 8 rays at a time.
constexpr int kRaysPerLeafForSoa = 8;

/// Leaves of the learned set to test for octant o.
template <int W>
inline int HotCount(WideView<W> t, const StreamParams& p, int o) {
  if (!t.hot || !t.hot_count || p.hot <= 0) return 0;
  return p.hot < t.hot_count[o] ? p.hot : t.hot_count[o];
}

struct StreamEntry {
  uint32_t ref;
  uint32_t parent;  ///< for a leaf: its node * 8 + slot (where its box is stored)
  uint64_t mask;
};

/// The per-octant occluder cache, most recent first.
struct OccluderCache {
  OccluderLeaf entry[kMaxOccluderCache];
  int count = 0;
  void Promote(int k) {
    if (k == 0) return;
    OccluderLeaf e = entry[k];
    for (int i = k; i > 0; --i) entry[i] = entry[i - 1];
    entry[0] = e;
  }
  void Insert(uint32_t ref, const float* box, int capacity) {
    for (int k = 0; k < count; ++k)
      if (entry[k].ref == ref) return Promote(k);
    if (count < capacity) ++count;
    for (int i = count - 1; i > 0; --i) entry[i] = entry[i - 1];
    for (int k = 0; k < 6; ++k) entry[0].box[k] = box[k];
    entry[0].ref = ref;
  }
};


#if defined(__AVX2__)
/// A group's rays, structure of arrays, for tests of one box or one triangle against 8 rays
/// at once. Each lane computes what the single-ray tests compute for its ray, operation for
/// operation, so the answers are the same bits.
struct GroupRays {
  alignas(32) float org[3][kMaxStreamWidth], dir[3][kMaxStreamWidth], inv[3][kMaxStreamWidth];
  alignas(32) float tmin[kMaxStreamWidth], tmax[kMaxStreamWidth];
};

/// Rays 8b..8b+7 against one box (min x y z, max x y z): the lanes that enter it.
inline uint32_t BoxRays8(const GroupRays& g, int b, const float* box, const int* near_row, const int* far_row) {
  const __m256 org[3] = {_mm256_load_ps(g.org[0] + 8 * b), _mm256_load_ps(g.org[1] + 8 * b), _mm256_load_ps(g.org[2] + 8 * b)};
  const __m256 inv[3] = {_mm256_load_ps(g.inv[0] + 8 * b), _mm256_load_ps(g.inv[1] + 8 * b), _mm256_load_ps(g.inv[2] + 8 * b)};
  const __m256 hit = Planes8::Broadcast(box, near_row, far_row).Test(org, inv, _mm256_load_ps(g.tmin + 8 * b), _mm256_load_ps(g.tmax + 8 * b));
  return static_cast<uint32_t>(_mm256_movemask_ps(hit));
}

/// Rays 8b..8b+7 (those in `lanes`) against a leaf's triangles, each triangle as TriangleMask
/// tests it: the lanes occluded, alpha honoured.
inline uint32_t LeafRays8(const GroupRays& g, int b, const TrianglePack* packs, uint32_t ref, const Scene& scene, uint32_t lanes) {
  const __m256 dx = _mm256_load_ps(g.dir[0] + 8 * b), dy = _mm256_load_ps(g.dir[1] + 8 * b), dz = _mm256_load_ps(g.dir[2] + 8 * b);
  const __m256 ox = _mm256_load_ps(g.org[0] + 8 * b), oy = _mm256_load_ps(g.org[1] + 8 * b), oz = _mm256_load_ps(g.org[2] + 8 * b);
  const __m256 tmin = _mm256_load_ps(g.tmin + 8 * b), tmax = _mm256_load_ps(g.tmax + 8 * b);
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f), inf = _mm256_set1_ps(__builtin_inff());
  const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256 lo = _mm256_set1_ps(-kEdgeMargin), hi = _mm256_set1_ps(1.0f + kEdgeMargin);
  uint32_t occluded = 0;
  const TrianglePack* p = packs + LeafFirst(ref);
  for (uint32_t k = 0, np = LeafPacks(ref); k < np; ++k) {
    for (int l = 0; l < 4; ++l) {
      const uint32_t id = p[k].id[l];
      if (id == kWideEmpty) continue;
      const float v0[3] = {p[k].v0[0][l], p[k].v0[1][l], p[k].v0[2][l]};
      const __m256 e1x = _mm256_set1_ps(p[k].v1[0][l] - v0[0]), e1y = _mm256_set1_ps(p[k].v1[1][l] - v0[1]),
                   e1z = _mm256_set1_ps(p[k].v1[2][l] - v0[2]);
      const __m256 e2x = _mm256_set1_ps(p[k].v2[0][l] - v0[0]), e2y = _mm256_set1_ps(p[k].v2[1][l] - v0[1]),
                   e2z = _mm256_set1_ps(p[k].v2[2][l] - v0[2]);
      __m256 px = _mm256_sub_ps(_mm256_mul_ps(dy, e2z), _mm256_mul_ps(dz, e2y));
      __m256 py = _mm256_sub_ps(_mm256_mul_ps(dz, e2x), _mm256_mul_ps(dx, e2z));
      __m256 pz = _mm256_sub_ps(_mm256_mul_ps(dx, e2y), _mm256_mul_ps(dy, e2x));
      __m256 det = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(e1x, px), _mm256_mul_ps(e1y, py)), _mm256_mul_ps(e1z, pz));
      __m256 ok = _mm256_and_ps(_mm256_cmp_ps(det, zero, _CMP_NEQ_UQ), _mm256_cmp_ps(_mm256_and_ps(det, abs_mask), inf, _CMP_LT_OQ));
      __m256 inv_det = _mm256_div_ps(one, det);
      __m256 tx = _mm256_sub_ps(ox, _mm256_set1_ps(v0[0]));
      __m256 ty = _mm256_sub_ps(oy, _mm256_set1_ps(v0[1]));
      __m256 tz = _mm256_sub_ps(oz, _mm256_set1_ps(v0[2]));
      __m256 bu = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(tx, px), _mm256_mul_ps(ty, py)), _mm256_mul_ps(tz, pz)), inv_det);
      ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(bu, lo, _CMP_GE_OQ), _mm256_cmp_ps(bu, hi, _CMP_LE_OQ)));
      __m256 qx = _mm256_sub_ps(_mm256_mul_ps(ty, e1z), _mm256_mul_ps(tz, e1y));
      __m256 qy = _mm256_sub_ps(_mm256_mul_ps(tz, e1x), _mm256_mul_ps(tx, e1z));
      __m256 qz = _mm256_sub_ps(_mm256_mul_ps(tx, e1y), _mm256_mul_ps(ty, e1x));
      __m256 bv = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, qx), _mm256_mul_ps(dy, qy)), _mm256_mul_ps(dz, qz)), inv_det);
      ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(bv, lo, _CMP_GE_OQ), _mm256_cmp_ps(_mm256_add_ps(bu, bv), hi, _CMP_LE_OQ)));
      __m256 th = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(e2x, qx), _mm256_mul_ps(e2y, qy)), _mm256_mul_ps(e2z, qz)), inv_det);
      ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(th, tmin, _CMP_GE_OQ), _mm256_cmp_ps(th, tmax, _CMP_LE_OQ)));
      uint32_t m = static_cast<uint32_t>(_mm256_movemask_ps(ok)) & lanes & ~occluded;
      if (m == 0) continue;
      if (id & LeafTriangle::kAlphaBit) {
        alignas(32) float u[8], v[8];
        _mm256_store_ps(u, bu);
        _mm256_store_ps(v, bv);
        for (uint32_t a = m; a; a &= a - 1) {
          int lane = __builtin_ctz(a);
          if (!scene.AlphaPasses(id & ~LeafTriangle::kAlphaBit, u[lane], v[lane])) m &= ~(1u << lane);
        }
      }
      occluded |= m;
      if (occluded == lanes) return occluded;
    }
  }
  return occluded;
}
#endif

/// A group's rays as the generic paths hold them: each ray's values, its broadcasts for the
/// node test, and at ROBUST its watertight setup. Every test is the single-ray kernel's.
template <int W, bool kRobust>
struct RowGroup {
  RayS rs[kMaxStreamWidth];
  BoxTester<W> bt[kMaxStreamWidth];
  WatertightRay wr[kRobust ? kMaxStreamWidth : 1];

  void Load(const Ray* const* rays, int m) {
    for (int j = 0; j < m; ++j) {
      rs[j].Init(*rays[j]);
      bt[j].Init(rs[j]);
      if constexpr (kRobust) wr[j] = MakeWatertightRay(*rays[j]);
    }
  }
  /// The rays of `rays` (a mask) that enter `box`.
  uint64_t BoxHits(const float* box, uint64_t rays, const int*, const int*) const {
    uint64_t out = 0;
    for (uint64_t a = rays; a; a &= a - 1) {
      const int j = __builtin_ctzll(a);
      if (BoxHit(box, rs[j])) out |= uint64_t{1} << j;
    }
    return out;
  }
  /// The rays of `rays` that the leaf `ref` occludes.
  uint64_t LeafHits(const TrianglePack* packs, uint32_t ref, const Scene& scene, uint64_t rays) const {
    uint64_t out = 0;
    for (uint64_t a = rays; a; a &= a - 1) {
      const int j = __builtin_ctzll(a);
      bool hit;
      if constexpr (kRobust) hit = LeafOccludesRobust(packs, ref, scene, wr[j]);
      else hit = LeafOccludes<false>(packs, ref, scene, rs[j]);
      if (hit) out |= uint64_t{1} << j;
    }
    return out;
  }
  /// cm[slot]: the rays of `active` that enter child `slot` of `node` (planes for the octant
  /// loaded once, each ray's hit lanes or-ed into accumulators of rays 0..31 and 32..63).
  void NodeMasks(const WideNode<W>& node, uint64_t active, const int* near_row, const int* far_row, uint64_t* cm) const {
#if defined(__AVX2__)
    if constexpr (W == 8) {
      const Planes8 planes(&node.bounds[0][0], near_row, far_row);
      __m256i lo = _mm256_setzero_si256(), hi = _mm256_setzero_si256();
      for (uint32_t a = static_cast<uint32_t>(active); a; a &= a - 1) {
        const int j = __builtin_ctz(a);
        lo = _mm256_or_si256(lo, _mm256_and_si256(_mm256_castps_si256(planes.Hit(bt[j].v)), _mm256_set1_epi32(static_cast<int>(1u << j))));
      }
      for (uint32_t a = static_cast<uint32_t>(active >> 32); a; a &= a - 1) {
        const int j = __builtin_ctz(a);
        hi = _mm256_or_si256(hi, _mm256_and_si256(_mm256_castps_si256(planes.Hit(bt[32 + j].v)), _mm256_set1_epi32(static_cast<int>(1u << j))));
      }
      alignas(32) uint32_t l[8], h[8];
      _mm256_store_si256(reinterpret_cast<__m256i*>(l), lo);
      _mm256_store_si256(reinterpret_cast<__m256i*>(h), hi);
      for (int k = 0; k < 8; ++k) cm[k] = l[k] | (uint64_t{h[k]} << 32);
      return;
    } else
#endif
    for (int q = 0; q < W / 4; ++q) {
      const Planes4 planes(&node.bounds[0][0], W, 4 * q, near_row, far_row);
      __m128i lo = _mm_setzero_si128(), hi = _mm_setzero_si128();
      for (uint32_t a = static_cast<uint32_t>(active); a; a &= a - 1) {
        const int j = __builtin_ctz(a);
        lo = _mm_or_si128(lo, _mm_and_si128(_mm_castps_si128(planes.Hit(bt[j].v)), _mm_set1_epi32(static_cast<int>(1u << j))));
      }
      for (uint32_t a = static_cast<uint32_t>(active >> 32); a; a &= a - 1) {
        const int j = __builtin_ctz(a);
        hi = _mm_or_si128(hi, _mm_and_si128(_mm_castps_si128(planes.Hit(bt[32 + j].v)), _mm_set1_epi32(static_cast<int>(1u << j))));
      }
      alignas(16) uint32_t l[4], h[4];
      _mm_store_si128(reinterpret_cast<__m128i*>(l), lo);
      _mm_store_si128(reinterpret_cast<__m128i*>(h), hi);
      for (int k = 0; k < 4; ++k) cm[4 * q + k] = l[k] | (uint64_t{h[k]} << 32);
    }
  }
  /// Ray j for the single-ray step.
  RayS Single(int j, int, const int*, const int*) const { return rs[j]; }
  const WatertightRay* Watertight(int j) const { return &wr[kRobust ? j : 0]; }
};

#if defined(__AVX2__)
/// Rays 8b..8b+7 of `g` from 8 rays (AoS, 32 bytes each): one 8x8 transpose, and the
/// reciprocals of the directions as RayS takes them (1 / d, IEEE division).
inline void LoadRays8(GroupRays& g, int b, const Ray* const* r) {
  __m256 row[8];
  for (int i = 0; i < 8; ++i) row[i] = _mm256_loadu_ps(reinterpret_cast<const float*>(r[i]));
  // row i: ox oy oz tmin dx dy dz tmax of ray i; columns wanted.
  __m256 t0 = _mm256_unpacklo_ps(row[0], row[1]), t1 = _mm256_unpackhi_ps(row[0], row[1]);
  __m256 t2 = _mm256_unpacklo_ps(row[2], row[3]), t3 = _mm256_unpackhi_ps(row[2], row[3]);
  __m256 t4 = _mm256_unpacklo_ps(row[4], row[5]), t5 = _mm256_unpackhi_ps(row[4], row[5]);
  __m256 t6 = _mm256_unpacklo_ps(row[6], row[7]), t7 = _mm256_unpackhi_ps(row[6], row[7]);
  __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xee);
  __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xee);
  __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xee);
  __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xee);
  const __m256 ox = _mm256_permute2f128_ps(u0, u4, 0x20), oy = _mm256_permute2f128_ps(u1, u5, 0x20);
  const __m256 oz = _mm256_permute2f128_ps(u2, u6, 0x20), tmin = _mm256_permute2f128_ps(u3, u7, 0x20);
  const __m256 dx = _mm256_permute2f128_ps(u0, u4, 0x31), dy = _mm256_permute2f128_ps(u1, u5, 0x31);
  const __m256 dz = _mm256_permute2f128_ps(u2, u6, 0x31), tmax = _mm256_permute2f128_ps(u3, u7, 0x31);
  const __m256 one = _mm256_set1_ps(1.0f);
  _mm256_store_ps(g.org[0] + 8 * b, ox);
  _mm256_store_ps(g.org[1] + 8 * b, oy);
  _mm256_store_ps(g.org[2] + 8 * b, oz);
  _mm256_store_ps(g.dir[0] + 8 * b, dx);
  _mm256_store_ps(g.dir[1] + 8 * b, dy);
  _mm256_store_ps(g.dir[2] + 8 * b, dz);
  _mm256_store_ps(g.inv[0] + 8 * b, _mm256_div_ps(one, dx));
  _mm256_store_ps(g.inv[1] + 8 * b, _mm256_div_ps(one, dy));
  _mm256_store_ps(g.inv[2] + 8 * b, _mm256_div_ps(one, dz));
  _mm256_store_ps(g.tmin + 8 * b, tmin);
  _mm256_store_ps(g.tmax + 8 * b, tmax);
}

/// A node's 8 child boxes (planes in registers) for ray j of `g`, its values broadcast.
inline __m256 PlanesHit(const Planes8& p, const GroupRays& g, int j) {
  const __m256 org[3] = {_mm256_broadcast_ss(g.org[0] + j), _mm256_broadcast_ss(g.org[1] + j), _mm256_broadcast_ss(g.org[2] + j)};
  const __m256 inv[3] = {_mm256_broadcast_ss(g.inv[0] + j), _mm256_broadcast_ss(g.inv[1] + j), _mm256_broadcast_ss(g.inv[2] + j)};
  return p.Test(org, inv, _mm256_broadcast_ss(g.tmin + j), _mm256_broadcast_ss(g.tmax + j));
}

/// The ray fields TriangleMask reads, for ray j of `g`.
inline RayS RayOf(const GroupRays& g, int j) {
  RayS r;
  for (int a = 0; a < 3; ++a) {
    r.org[a] = g.org[a][j];
    r.dir[a] = g.dir[a][j];
  }
  r.tmin = g.tmin[j];
  r.tmax = g.tmax[j];
  return r;
}

/// A group's rays as the wide8 FAST kernel on AVX2 and up holds them: structure of arrays,
/// loaded 8 at a time with one transpose; node tests broadcast a ray's values from there, and
/// box and triangle tests of one box or triangle run on 8 rays at once.
struct ColumnGroup8 {
  GroupRays soa;
  int m = 0;

  void Load(const Ray* const* rays, int count) {
    m = count;
    for (int b = 0; 8 * b < m; ++b) {
      const Ray* r8[8];
      for (int i = 0; i < 8; ++i) r8[i] = rays[8 * b + i < m ? 8 * b + i : m - 1];
      LoadRays8(soa, b, r8);
    }
  }
  uint64_t BoxHits(const float* box, uint64_t rays, const int* near_row, const int* far_row) const {
    uint64_t out = 0;
    for (int b = 0; 8 * b < m; ++b) {
      const uint32_t lanes = static_cast<uint32_t>(rays >> (8 * b)) & 0xff;
      if (lanes) out |= uint64_t{BoxRays8(soa, b, box, near_row, far_row) & lanes} << (8 * b);
    }
    return out;
  }
  uint64_t LeafHits(const TrianglePack* packs, uint32_t ref, const Scene& scene, uint64_t rays) const {
    uint64_t out = 0;
    if (__builtin_popcountll(rays) >= kRaysPerLeafForSoa) {
      // Many rays at one leaf: each triangle against 8 rays at once.
      for (int b = 0; 8 * b < m; ++b) {
        const uint32_t lanes = static_cast<uint32_t>(rays >> (8 * b)) & 0xff;
        if (lanes) out |= uint64_t{LeafRays8(soa, b, packs, ref, scene, lanes)} << (8 * b);
      }
      return out;
    }
    for (uint64_t a = rays; a; a &= a - 1) {
      const int j = __builtin_ctzll(a);
      if (LeafOccludes<false>(packs, ref, scene, RayOf(soa, j))) out |= uint64_t{1} << j;
    }
    return out;
  }
  void NodeMasks(const WideNode<8>& node, uint64_t active, const int* near_row, const int* far_row, uint64_t* cm) const {
    // The node's planes stay in registers, and so do the two accumulators (an array of them
    // would go through memory, and the store-to-load chain would serialise the rays).
    const Planes8 planes(&node.bounds[0][0], near_row, far_row);
    __m256i lo = _mm256_setzero_si256(), hi = _mm256_setzero_si256();
    for (uint32_t a = static_cast<uint32_t>(active); a; a &= a - 1) {
      const int j = __builtin_ctz(a);
      lo = _mm256_or_si256(lo, _mm256_and_si256(_mm256_castps_si256(PlanesHit(planes, soa, j)), _mm256_set1_epi32(static_cast<int>(1u << j))));
    }
    for (uint32_t a = static_cast<uint32_t>(active >> 32); a; a &= a - 1) {
      const int j = __builtin_ctz(a);
      hi = _mm256_or_si256(hi, _mm256_and_si256(_mm256_castps_si256(PlanesHit(planes, soa, 32 + j)), _mm256_set1_epi32(static_cast<int>(1u << j))));
    }
    alignas(32) uint32_t l[8], h[8];
    _mm256_store_si256(reinterpret_cast<__m256i*>(l), lo);
    _mm256_store_si256(reinterpret_cast<__m256i*>(h), hi);
    for (int k = 0; k < 8; ++k) cm[k] = l[k] | (uint64_t{h[k]} << 32);
  }
  RayS Single(int j, int octant, const int* near_row, const int* far_row) const {
    RayS r = RayOf(soa, j);
    for (int k = 0; k < 3; ++k) {
      r.inv[k] = soa.inv[k][j];
      r.near_row[k] = near_row[k];
      r.far_row[k] = far_row[k];
    }
    r.octant = static_cast<uint32_t>(octant);
    return r;
  }
  const WatertightRay* Watertight(int) const { return nullptr; }
};
#endif

/// The stream kernel, over a group policy (RowGroup, or ColumnGroup8 for wide8 FAST on AVX2).
template <int W, bool kRobust, bool kCounted, class Group>
void OccludedStream(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, const StreamParams& params,
                    StreamCounters* out) {
  const int width = params.width < 1 ? 1 : params.width > kMaxStreamWidth ? kMaxStreamWidth : params.width;
  const int capacity = params.cache < 0 ? 0 : params.cache > kMaxOccluderCache ? kMaxOccluderCache : params.cache;
  StreamCounters c;
  CountVisit count;
  NoVisit none;
  Group group;
  uint32_t idx[kMaxStreamWidth];
  const Ray* ptr[kMaxStreamWidth];
  StreamEntry stack[kStackSize];
  uint32_t single_stack[kStackSize];
  OccluderCache caches[8];
  uint32_t order[kStreamBlock];
  uint8_t octant_of[kStreamBlock];
  for (size_t block = 0; block < n; block += kStreamBlock) {
    // Octant buckets in arrival order (blocks of kStreamBlock rays; the caches carry over).
    const size_t bn = n - block < kStreamBlock ? n - block : kStreamBlock;
    const Ray* brays = rays + block;
    uint8_t* bocc = occ + block;
    size_t start[9] = {};
    for (size_t i = 0; i < bn; ++i) {
      octant_of[i] = static_cast<uint8_t>(OctantOf(brays[i]));
      ++start[octant_of[i] + 1];
      bocc[i] = 0;
    }
    for (int o = 0; o < 8; ++o) start[o + 1] += start[o];
    size_t fill[8];
    for (int o = 0; o < 8; ++o) fill[o] = start[o];
    for (size_t i = 0; i < bn; ++i) order[fill[octant_of[i]]++] = static_cast<uint32_t>(i);
    for (int o = 0; o < 8; ++o) {
      OccluderCache& cache = caches[o];
      int near_row[3], far_row[3];
      for (int a = 0; a < 3; ++a) {
        const bool neg = (o >> a) & 1;
        near_row[a] = a + (neg ? 3 : 0);
        far_row[a] = a + (neg ? 0 : 3);
      }
      for (size_t g = start[o]; g < start[o + 1]; g += width) {
        const int m = static_cast<int>(start[o + 1] - g < size_t(width) ? start[o + 1] - g : width);
        if constexpr (kCounted) ++c.groups;
        for (int j = 0; j < m; ++j) {
          idx[j] = order[g + j];
          ptr[j] = brays + idx[j];
        }
        group.Load(ptr, m);
        uint64_t live = m == 64 ? ~uint64_t{0} : (uint64_t{1} << m) - 1;
        auto stop = [&](uint64_t hit) {
          live &= ~hit;
          for (uint64_t a = hit; a; a &= a - 1) bocc[idx[__builtin_ctzll(a)]] = 1;
        };
        // A cached or learned leaf, tested for the group's live rays: box, then triangles.
        auto probe = [&](const OccluderLeaf& leaf) -> uint64_t {
          if constexpr (kCounted) c.cache_boxes += __builtin_popcountll(live);
          const uint64_t enter = group.BoxHits(leaf.box, live, near_row, far_row);
          if (!enter) return 0;
          if constexpr (kCounted) c.cache_leaves += __builtin_popcountll(enter);
          const uint64_t hit = group.LeafHits(t.packs, leaf.ref, scene, enter);
          stop(hit);
          return hit;
        };
        if (capacity > 0) {
          if constexpr (kCounted) c.cache_probes += m;
          for (int k = 0; k < cache.count && live; ++k) {
            const uint64_t hit = probe(cache.entry[k]);
            if constexpr (kCounted) c.cache_hits += __builtin_popcountll(hit);
            if (hit) cache.Promote(k);  // entries after k keep their places
          }
        }
        for (int k = 0, hot = HotCount(t, params, o); k < hot && live; ++k) {
          const uint64_t hit = probe(t.hot[kMaxHotLeaves * o + k]);
          if constexpr (kCounted) c.hot_hits += __builtin_popcountll(hit);
        }
        if (live == 0) continue;
        int top = 0;
        stack[top++] = {0, 0, live};
        while (top > 0) {
          const StreamEntry e = stack[--top];
          const uint64_t active = e.mask & live;
          if (active == 0) continue;
          if (e.ref & kWideLeafBit) {
            if constexpr (kCounted) {
              ++c.group_leaves;
              for (int k = __builtin_popcountll(active); k > 0; --k) count.Leaf(t.packs, e.ref);
            }
            const uint64_t hit = group.LeafHits(t.packs, e.ref, scene, active);
            if (hit) {
              stop(hit);
              if (capacity > 0) {
                float box[6];
                SlotBox(t.nodes[e.parent / 8], static_cast<int>(e.parent % 8), box);
                cache.Insert(e.ref, box, capacity);
              }
              if (live == 0) break;
            }
            continue;
          }
          if (params.single_below > 0 && __builtin_popcountll(active) <= params.single_below) {
            // Few rays left under this node: each finishes the subtree alone on the
            // single-ray step, where there are no masks to keep.
            for (uint64_t a = active; a; a &= a - 1) {
              const int j = __builtin_ctzll(a);
              RayState<W> one(group.Single(j, o, near_row, far_row), single_stack);
              one.ref = e.ref;
              StepResult res;
              if constexpr (kCounted) {
                do res = Step<W, CountVisit, kRobust, false>(t, scene, one, count, group.Watertight(j)); while (res == kGoOn);
              } else {
                do res = Step<W, NoVisit, kRobust, false>(t, scene, one, none, group.Watertight(j)); while (res == kGoOn);
              }
              if (res == kHit) stop(uint64_t{1} << j);
            }
            if (live == 0) break;
            continue;
          }
          const WideNode<W>& node = t.nodes[e.ref];
          if constexpr (kCounted) {
            ++c.group_nodes;
            for (int k = __builtin_popcountll(active); k > 0; --k) count.Node(node.count);
          }
          uint64_t cm[W];
          group.NodeMasks(node, active, near_row, far_row, cm);
          uint32_t ord;
          if constexpr (W == 8) {
            __builtin_memcpy(&ord, node.orders + 3 * o, 4);  // 3 bytes wanted; the 4th is in the node
          } else {
            ord = node.orders[o];
          }
          // Last position first, so that the first is popped first. Without a branch: each
          // entry is written and kept when it has rays.
#pragma GCC unroll 8
          for (int k = W - 1; k >= 0; --k) {
            const uint32_t slot = (ord >> (WideNode<W>::kSlotBits * k)) & (W - 1);
            stack[top] = {node.child[slot], e.ref * 8 + slot, cm[slot]};
            top += cm[slot] != 0;
          }
        }
      }
    }
  }
  if constexpr (kCounted) {
    c.wide += count.c;
    for (size_t i = 0; i < n; ++i) c.occluded += occ[i];
    *out += c;
  }
}

/// The group policy of the stream kernel for a width and precision.
template <int W, bool kRobust>
struct GroupFor {
  using type = RowGroup<W, kRobust>;
};
#if defined(__AVX2__)
template <>
struct GroupFor<8, false> {
  using type = ColumnGroup8;
};
#endif

template <int W, bool kRobust, bool kCounted>
void OccludedEntry(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, WideCounters* c) {
  if constexpr (kCounted) OccludedCountedRange<W, kRobust>(t, scene, rays, n, occ, c);
  else OccludedRange<W, kRobust>(t, scene, rays, n, occ);
}

template <int W, bool kRobust, bool kCounted>
void StreamEntryPoint(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, const StreamParams& p, StreamCounters* c) {
  OccludedStream<W, kRobust, kCounted, typename GroupFor<W, kRobust>::type>(t, scene, rays, n, occ, p, c);
}

template <int W>
WidthKernels<W> Table() {
  return {{{OccludedEntry<W, false, false>, OccludedEntry<W, false, true>}, {OccludedEntry<W, true, false>, OccludedEntry<W, true, true>}},
          {{StreamEntryPoint<W, false, false>, StreamEntryPoint<W, false, true>}, {StreamEntryPoint<W, true, false>, StreamEntryPoint<W, true, true>}},
          IntersectRange<W>,
          RecordLeaves<W>};
}

}  // namespace

const WideKernels& Kernels() {
  static const WideKernels k = {Table<4>(), Table<8>()};
  return k;
}

}  // namespace srdh::SRDH_SIMD_NS
