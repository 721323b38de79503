// Part of the wide kernels (core/simd/wide_kernels_impl.h), compiled once per SIMD path: the
// single-ray kernels. The any-hit step (Step), which the stream kernel also uses for rays that
// go on alone; the any-hit and closest-hit traversals; their visitors (nothing, counters, the
// leaf-order record).
#pragma once

#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS (the path's namespace) before including the wide kernels"
#endif

#include <immintrin.h>

#include <cstddef>
#include <cstdint>

#include "core/simd/wide_leaves.h"

namespace srdh::SRDH_SIMD_NS {
namespace {

constexpr int kStackSize = 1024;  // wide depth <= binary depth <= kMaxTreeDepth, W-1 per level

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
    const TrianglePack* p = packs + LeafFirstPack(ref);
    for (uint32_t k = 0, n = LeafPackCount(ref); k < n; ++k)
      for (int lane = 0; lane < 4; ++lane) c.triangles_tested += p[k].id[lane] != kWideEmpty;
  }
};

struct RecordVisit {
  LeafVisitFn fn;
  void* ctx;
  void Node(uint32_t) {}
  void Leaf(const TrianglePack*, uint32_t ref) { fn(ctx, LeafFirstPack(ref), LeafPackCount(ref)); }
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
  if (IsWideLeaf(s.ref)) {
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
        static_assert(WideOrder<8>::kSlotBits == 3 && WideOrder<8>::kSlotMask == 7);  // the constants below
        uint32_t order = WideOrder<8>::Load(n.orders, s.r.octant);  // bits 24..31 are not the word's: unread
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
        // The next node from the node's own data and a branch on the mask: a correct
        // prediction starts the next node's load before the permutes above are done. It is
        // the entry just stored on top.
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
      uint32_t order = WideOrder<W>::Load(n.orders, s.r.octant);
      uint32_t hit[W];
      int count = 0;
      // All W positions, unrolled: positions past the node's children name its empty
      // slots, whose mask bit is 0.
#pragma GCC unroll 8
      for (int k = 0; k < W; ++k) {
        uint32_t slot = WideOrder<W>::Slot(order, 0);
        order >>= WideOrder<W>::kSlotBits;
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
    if (IsWideLeaf(e.ref)) {
      const TrianglePack* p = t.packs + LeafFirstPack(e.ref);
      for (uint32_t k = 0, n = LeafPackCount(e.ref); k < n; ++k) {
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

}  // namespace
}  // namespace srdh::SRDH_SIMD_NS
