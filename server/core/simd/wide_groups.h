// Part of the wide kernels (core/simd/wide_kernels_impl.h), compiled once per SIMD path: the
// group policies of the stream kernel (wide_stream.h), which hold a group's rays and test
// boxes, leaves and nodes for them. RowGroup keeps each ray's single-ray values (every width
// and precision); ColumnGroup8 (wide8, AVX2 and up) keeps them as structure of arrays and
// tests one box (and at FAST one triangle) against 8 rays at once.
#pragma once

#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS (the path's namespace) before including the wide kernels"
#endif

#include <immintrin.h>

#include <cstdint>

#include "core/simd/wide_single.h"  // kStackSize; the leaf tests (wide_leaves.h)

namespace srdh::SRDH_SIMD_NS {
namespace {

/// A stream stack entry: a node or leaf and the mask of the group's rays that entered its box.
struct StreamEntry {
  uint32_t ref;
  uint32_t parent;  ///< for a leaf: its node * 8 + slot (where its box is stored)
  uint64_t mask;
};

/// The stream's stack, structure of arrays, so that a node's children are pushed with a few
/// vector stores; 8 entries of slack past kStackSize for stores of all 8 lanes.
struct StreamStack {
  alignas(32) uint32_t ref[kStackSize + 8];
  alignas(32) uint32_t parent[kStackSize + 8];
  alignas(32) uint64_t mask[kStackSize + 8];
  [[gnu::always_inline]] StreamEntry Get(int i) const { return {ref[i], parent[i], mask[i]}; }
  [[gnu::always_inline]] void Put(int i, const StreamEntry& e) {
    ref[i] = e.ref;
    parent[i] = e.parent;
    mask[i] = e.mask;
  }
};

/// Node `ref`'s children that rays of `cm` enter, pushed last position first (so that the
/// octant's first is popped first). Without a branch: each entry is written and kept when it
/// has rays. (WideOrder<W>::Slot(ord, k), spelled out as OctantOf is.)
template <int W>
[[gnu::always_inline]] inline void PushChildren(const WideNode<W>& node, uint32_t ref, int o, const uint64_t* cm, StreamStack& stack, int& top) {
  const uint32_t ord = WideOrder<W>::Load(node.orders, o);
#pragma GCC unroll 8
  for (int k = W - 1; k >= 0; --k) {
    const uint32_t slot = (ord >> (WideOrder<W>::kSlotBits * k)) & WideOrder<W>::kSlotMask;
    stack.Put(top, {node.child[slot], ref * 8 + slot, cm[slot]});
    top += cm[slot] != 0;
  }
}

/// From this many rays at one leaf on, its triangles are tested 8 rays at a time.
constexpr int kRaysPerLeafForSoa = 8;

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
  const TrianglePack* p = packs + LeafFirstPack(ref);
  for (uint32_t k = 0, np = LeafPackCount(ref); k < np; ++k) {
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

/// Two rays' values in the two halves of a register: ray j in lanes 0..3, ray k in lanes 4..7.
[[gnu::always_inline]] inline __m256 PairOf(const float* column, int j, int k) {
  return _mm256_setr_m128(_mm_broadcast_ss(column + j), _mm_broadcast_ss(column + k));
}

/// Rays j and k of `g` against a leaf's triangles, each pack's 4 triangles against both rays
/// in one 8-lane test: bit 0 set when ray j is occluded, bit 1 when ray k is. Each lane is
/// TriangleMask's lane for its ray and triangle, operation for operation (the pack's rows
/// repeated in both halves), with its early exits where no lane of either ray is left.
inline uint32_t LeafPair(const GroupRays& g, int j, int k, const TrianglePack* packs, uint32_t ref, const Scene& scene) {
  const __m256 dx = PairOf(g.dir[0], j, k), dy = PairOf(g.dir[1], j, k), dz = PairOf(g.dir[2], j, k);
  const __m256 ox = PairOf(g.org[0], j, k), oy = PairOf(g.org[1], j, k), oz = PairOf(g.org[2], j, k);
  const __m256 tmin = PairOf(g.tmin, j, k), tmax = PairOf(g.tmax, j, k);
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f), inf = _mm256_set1_ps(__builtin_inff());
  const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256 lo = _mm256_set1_ps(-kEdgeMargin), hi = _mm256_set1_ps(1.0f + kEdgeMargin);
  uint32_t occluded = 0;  // bit 0: ray j, bit 1: ray k
  const TrianglePack* p = packs + LeafFirstPack(ref);
  for (uint32_t q = 0, np = LeafPackCount(ref); q < np; ++q) {
    const TrianglePack& t = p[q];
    const __m256 v0x = _mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v0[0]));
    const __m256 v0y = _mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v0[1]));
    const __m256 v0z = _mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v0[2]));
    const __m256 e1x = _mm256_sub_ps(_mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v1[0])), v0x);
    const __m256 e1y = _mm256_sub_ps(_mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v1[1])), v0y);
    const __m256 e1z = _mm256_sub_ps(_mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v1[2])), v0z);
    const __m256 e2x = _mm256_sub_ps(_mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v2[0])), v0x);
    const __m256 e2y = _mm256_sub_ps(_mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v2[1])), v0y);
    const __m256 e2z = _mm256_sub_ps(_mm256_broadcast_ps(reinterpret_cast<const __m128*>(t.v2[2])), v0z);
    __m256 px = _mm256_sub_ps(_mm256_mul_ps(dy, e2z), _mm256_mul_ps(dz, e2y));
    __m256 py = _mm256_sub_ps(_mm256_mul_ps(dz, e2x), _mm256_mul_ps(dx, e2z));
    __m256 pz = _mm256_sub_ps(_mm256_mul_ps(dx, e2y), _mm256_mul_ps(dy, e2x));
    __m256 det = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(e1x, px), _mm256_mul_ps(e1y, py)), _mm256_mul_ps(e1z, pz));
    __m256 ok = _mm256_and_ps(_mm256_cmp_ps(det, zero, _CMP_NEQ_UQ), _mm256_cmp_ps(_mm256_and_ps(det, abs_mask), inf, _CMP_LT_OQ));
    if (_mm256_movemask_ps(ok) == 0) continue;
    __m256 inv_det = _mm256_div_ps(one, det);
    __m256 tx = _mm256_sub_ps(ox, v0x), ty = _mm256_sub_ps(oy, v0y), tz = _mm256_sub_ps(oz, v0z);
    __m256 bu = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(tx, px), _mm256_mul_ps(ty, py)), _mm256_mul_ps(tz, pz)), inv_det);
    ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(bu, lo, _CMP_GE_OQ), _mm256_cmp_ps(bu, hi, _CMP_LE_OQ)));
    if (_mm256_movemask_ps(ok) == 0) continue;
    __m256 qx = _mm256_sub_ps(_mm256_mul_ps(ty, e1z), _mm256_mul_ps(tz, e1y));
    __m256 qy = _mm256_sub_ps(_mm256_mul_ps(tz, e1x), _mm256_mul_ps(tx, e1z));
    __m256 qz = _mm256_sub_ps(_mm256_mul_ps(tx, e1y), _mm256_mul_ps(ty, e1x));
    __m256 bv = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, qx), _mm256_mul_ps(dy, qy)), _mm256_mul_ps(dz, qz)), inv_det);
    ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(bv, lo, _CMP_GE_OQ), _mm256_cmp_ps(_mm256_add_ps(bu, bv), hi, _CMP_LE_OQ)));
    __m256 th = _mm256_mul_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(e2x, qx), _mm256_mul_ps(e2y, qy)), _mm256_mul_ps(e2z, qz)), inv_det);
    ok = _mm256_and_ps(ok, _mm256_and_ps(_mm256_cmp_ps(th, tmin, _CMP_GE_OQ), _mm256_cmp_ps(th, tmax, _CMP_LE_OQ)));
    uint32_t m = static_cast<uint32_t>(_mm256_movemask_ps(ok)) & ~((occluded & 1 ? 0x0fu : 0u) | (occluded & 2 ? 0xf0u : 0u));
    if (m == 0) continue;
    alignas(32) float u[8], v[8];
    _mm256_store_ps(u, bu);
    _mm256_store_ps(v, bv);
    for (; m; m &= m - 1) {
      const int lane = __builtin_ctz(m);
      const uint32_t id = t.id[lane & 3];
      if (!(id & LeafTriangle::kAlphaBit) || scene.AlphaPasses(id & ~LeafTriangle::kAlphaBit, u[lane], v[lane])) occluded |= 1u << (lane >> 2);
    }
    if (occluded == 3) return occluded;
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
  /// Node `ref`'s children that rays of `active` enter, pushed in the octant's order.
  void Expand(const WideNode<W>& node, uint32_t ref, int o, uint64_t active, const int* near_row, const int* far_row, StreamStack& stack,
              int& top) const {
    uint64_t cm[W];
    NodeMasks(node, active, near_row, far_row, cm);
    PushChildren<W>(node, ref, o, cm, stack, top);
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

#if defined(__AVX512F__) && defined(__AVX512VL__) && defined(__AVX512DQ__)
/// Two rays' values in the two halves of a 16-lane register: ray j in lanes 0..7, ray k in 8..15.
[[gnu::always_inline]] inline __m512 PairOf16(const float* column, int j, int k) {
  return _mm512_mask_broadcastss_ps(_mm512_set1_ps(column[j]), 0xff00, _mm_load_ss(column + k));
}

// maxps and minps under an all-ones mask: GCC 12's unmasked forms read an undefined
// register that -Wuninitialized reports.
[[gnu::always_inline]] inline __m512 Max16(__m512 a, __m512 b) { return _mm512_maskz_max_ps(0xffff, a, b); }
[[gnu::always_inline]] inline __m512 Min16(__m512 a, __m512 b) { return _mm512_maskz_min_ps(0xffff, a, b); }

/// One 8-child box test (Planes8::Test's operations, lane for lane) of rays j and k at once:
/// bits 0..7 ray j's hit children, bits 8..15 ray k's.
[[gnu::always_inline]] inline __mmask16 PairHit16(const __m512* n, const __m512* f, const GroupRays& g, int j, int k) {
  const __m512 inf = _mm512_set1_ps(__builtin_inff()), scale = _mm512_set1_ps(kBoxExitScale);
  __m512 nt[3], ft[3];
  for (int a = 0; a < 3; ++a) {
    const __m512 org = PairOf16(g.org[a], j, k), inv = PairOf16(g.inv[a], j, k);
    nt[a] = _mm512_mul_ps(_mm512_sub_ps(n[a], org), inv);
    ft[a] = _mm512_mul_ps(_mm512_sub_ps(f[a], org), inv);
  }
  const __m512 tnear = Max16(nt[0], Max16(nt[1], Max16(nt[2], PairOf16(g.tmin, j, k))));
  __m512 tfar = Min16(ft[0], Min16(ft[1], Min16(ft[2], inf)));
  tfar = _mm512_mul_ps(Min16(PairOf16(g.tmax, j, k), tfar), scale);
  return _mm512_cmp_ps_mask(tnear, tfar, _CMP_LE_OQ);
}

/// Lane `slot`: the rays of `active` that enter child `slot`, on AVX-512: two rays per test, and
/// each ray's bit or-ed into the 8 children's 64-bit masks under the test's mask.
[[gnu::always_inline]] inline __m512i NodeMasks16(const GroupRays& g, const Planes8& planes, uint64_t active) {
  __m512 n[3], f[3];
  for (int a = 0; a < 3; ++a) {
    n[a] = _mm512_maskz_broadcast_f32x8(0xffff, planes.n[a]);
    f[a] = _mm512_maskz_broadcast_f32x8(0xffff, planes.f[a]);
  }
  __m512i acc = _mm512_setzero_si512();
  uint64_t a = active;
  while (a) {
    const int j = __builtin_ctzll(a);
    a &= a - 1;
    const int k = a ? __builtin_ctzll(a) : j;  // an odd ray last: tested twice, its bit or-ed twice
    a &= a - 1;
    const __mmask16 hit = PairHit16(n, f, g, j, k);
    acc = _mm512_mask_or_epi64(acc, static_cast<__mmask8>(hit), acc, _mm512_set1_epi64(static_cast<long long>(uint64_t{1} << j)));
    acc = _mm512_mask_or_epi64(acc, static_cast<__mmask8>(hit >> 8), acc, _mm512_set1_epi64(static_cast<long long>(uint64_t{1} << k)));
  }
  return acc;
}
#endif

/// Lane i: the slot at position 7 - i of octant o's order (the last position first).
[[gnu::always_inline]] inline __m256i ReversedOrder8(const WideNode<8>& node, int o) {
  static_assert(WideOrder<8>::kSlotBits == 3 && WideOrder<8>::kSlotMask == 7);  // the constants below
  const uint32_t order = WideOrder<8>::Load(node.orders, o);  // bits 24..31 are not the word's: unread
  const __m256i perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(static_cast<long long>(_pdep_u64(order, 0x0707070707070707ull))));
  return _mm256_permutevar8x32_epi32(perm, _mm256_setr_epi32(7, 6, 5, 4, 3, 2, 1, 0));
}

/// PushChildren for wide8 on AVX2: lo and hi hold each slot's ray bits 0..31 and 32..63.
/// The entries in the reversed order, those with rays packed to the front (their lane
/// indices from the taken bits), stored 8 at a time; `top` moves by the number taken.
[[gnu::always_inline]] inline void PushSlots8(const WideNode<8>& node, uint32_t ref, int o, __m256i lo, __m256i hi, StreamStack& stack, int& top) {
  const __m256i perm = ReversedOrder8(node, o);
  __m256i kids = _mm256_permutevar8x32_epi32(_mm256_load_si256(reinterpret_cast<const __m256i*>(node.child)), perm);
  __m256i parent = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(ref * 8)), perm);
  lo = _mm256_permutevar8x32_epi32(lo, perm);
  hi = _mm256_permutevar8x32_epi32(hi, perm);
  const __m256i none = _mm256_cmpeq_epi32(_mm256_or_si256(lo, hi), _mm256_setzero_si256());
  const uint32_t taken = ~static_cast<uint32_t>(_mm256_movemask_ps(_mm256_castsi256_ps(none))) & 0xffu;
  const uint64_t lanes = _pext_u64(0x0706050403020100ull, _pdep_u64(taken, 0x0101010101010101ull) * 0xff);
  const __m256i pick = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(static_cast<long long>(lanes)));
  kids = _mm256_permutevar8x32_epi32(kids, pick);
  parent = _mm256_permutevar8x32_epi32(parent, pick);
  lo = _mm256_permutevar8x32_epi32(lo, pick);
  hi = _mm256_permutevar8x32_epi32(hi, pick);
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(stack.ref + top), kids);
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(stack.parent + top), parent);
  const __m256i m01 = _mm256_unpacklo_epi32(lo, hi), m23 = _mm256_unpackhi_epi32(lo, hi);  // entries 0 1 4 5, 2 3 6 7
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(stack.mask + top), _mm256_permute2x128_si256(m01, m23, 0x20));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(stack.mask + top + 4), _mm256_permute2x128_si256(m01, m23, 0x31));
  top += __builtin_popcount(taken);
}

#if defined(__AVX512F__) && defined(__AVX512VL__) && defined(__AVX512DQ__)
/// The same on AVX-512, from each slot's 64-bit ray mask: permuted, compressed, stored.
[[gnu::always_inline]] inline void PushSlots16(const WideNode<8>& node, uint32_t ref, int o, __m512i masks, StreamStack& stack, int& top) {
  const __m256i perm = ReversedOrder8(node, o);
  masks = _mm512_maskz_permutexvar_epi64(0xff, _mm512_maskz_cvtepu32_epi64(0xff, perm), masks);  // masked: see Max16
  const __mmask8 taken = _mm512_test_epi64_mask(masks, masks);
  const __m256i kids = _mm256_permutevar8x32_epi32(_mm256_load_si256(reinterpret_cast<const __m256i*>(node.child)), perm);
  const __m256i parent = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int>(ref * 8)), perm);
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(stack.ref + top), _mm256_maskz_compress_epi32(taken, kids));
  _mm256_storeu_si256(reinterpret_cast<__m256i*>(stack.parent + top), _mm256_maskz_compress_epi32(taken, parent));
  _mm512_storeu_si512(stack.mask + top, _mm512_maskz_compress_epi64(taken, masks));
  top += __builtin_popcount(taken);
}
#endif

/// A group's rays as the wide8 kernel on AVX2 and up holds them: structure of arrays, loaded
/// 8 at a time with one transpose; node tests broadcast a ray's values from there, and box
/// tests of one box run on 8 rays at once. At FAST a leaf's triangles are tested on 8 rays at
/// once too; at ROBUST each ray keeps its watertight setup and takes the single-ray leaf test,
/// so the boxes and the triangles are each exactly the single-ray kernel's.
template <bool kRobust>
struct ColumnGroup8 {
  GroupRays soa;
  WatertightRay wr[kRobust ? kMaxStreamWidth : 1];
  int m = 0;

  void Load(const Ray* const* rays, int count) {
    m = count;
    for (int b = 0; 8 * b < m; ++b) {
      const Ray* r8[8];
      for (int i = 0; i < 8; ++i) r8[i] = rays[8 * b + i < m ? 8 * b + i : m - 1];
      LoadRays8(soa, b, r8);
    }
    if constexpr (kRobust)
      for (int j = 0; j < m; ++j) wr[j] = MakeWatertightRay(*rays[j]);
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
    if constexpr (kRobust) {
      for (uint64_t a = rays; a; a &= a - 1) {
        const int j = __builtin_ctzll(a);
        if (LeafOccludesRobust(packs, ref, scene, wr[j])) out |= uint64_t{1} << j;
      }
      return out;
    }
    if (__builtin_popcountll(rays) >= kRaysPerLeafForSoa) {
      // Many rays at one leaf: each triangle against 8 rays at once.
      for (int b = 0; 8 * b < m; ++b) {
        const uint32_t lanes = static_cast<uint32_t>(rays >> (8 * b)) & 0xff;
        if (lanes) out |= uint64_t{LeafRays8(soa, b, packs, ref, scene, lanes)} << (8 * b);
      }
      return out;
    }
    // Fewer rays: two at a time, each pack against both in one 8-lane test; an odd one alone.
    uint64_t a = rays;
    while (a & (a - 1)) {
      const int j = __builtin_ctzll(a);
      a &= a - 1;
      const int k = __builtin_ctzll(a);
      a &= a - 1;
      const uint32_t hit = LeafPair(soa, j, k, packs, ref, scene);
      out |= (uint64_t{hit & 1u} << j) | (uint64_t{hit >> 1} << k);
    }
    if (a && LeafOccludes<false>(packs, ref, scene, RayOf(soa, __builtin_ctzll(a)))) out |= a;
    return out;
  }
  /// Node `ref`'s children that rays of `active` enter, pushed in the octant's order: each
  /// ray's test of the 8 child boxes (two rays per test on AVX-512), then the children
  /// permuted into the order, those with rays packed and stored with a few vector stores.
  void Expand(const WideNode<8>& node, uint32_t ref, int o, uint64_t active, const int* near_row, const int* far_row, StreamStack& stack,
              int& top) const {
    const Planes8 planes(&node.bounds[0][0], near_row, far_row);
#if defined(__AVX512F__) && defined(__AVX512VL__) && defined(__AVX512DQ__)
    PushSlots16(node, ref, o, NodeMasks16(soa, planes, active), stack, top);
#else
    // The node's planes stay in registers, and so do the two accumulators (an array of them
    // would go through memory, and the store-to-load chain would serialise the rays).
    __m256i lo = _mm256_setzero_si256(), hi = _mm256_setzero_si256();
    for (uint32_t a = static_cast<uint32_t>(active); a; a &= a - 1) {
      const int j = __builtin_ctz(a);
      lo = _mm256_or_si256(lo, _mm256_and_si256(_mm256_castps_si256(PlanesHit(planes, soa, j)), _mm256_set1_epi32(static_cast<int>(1u << j))));
    }
    for (uint32_t a = static_cast<uint32_t>(active >> 32); a; a &= a - 1) {
      const int j = __builtin_ctz(a);
      hi = _mm256_or_si256(hi, _mm256_and_si256(_mm256_castps_si256(PlanesHit(planes, soa, 32 + j)), _mm256_set1_epi32(static_cast<int>(1u << j))));
    }
    PushSlots8(node, ref, o, lo, hi, stack, top);
#endif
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
  const WatertightRay* Watertight(int j) const { return kRobust ? &wr[j] : nullptr; }
};
#endif

}  // namespace
}  // namespace srdh::SRDH_SIMD_NS
