// Part of the wide kernels (core/simd/wide_kernels_impl.h), compiled once per SIMD path: the
// stream kernel (OccludedStream), its occluder cache, and the choice of group policy
// (wide_groups.h) per width and precision.
#pragma once

#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS (the path's namespace) before including the wide kernels"
#endif

#include <cstddef>
#include <cstdint>

#include "core/simd/wide_groups.h"
#include "core/simd/wide_single.h"

namespace srdh::SRDH_SIMD_NS {
namespace {

// The stream kernel.
//
// Rays are put into 8 buckets by direction octant, in arrival order (one counting pass),
// and walk the tree in groups of up to 64. A stack entry is a node and the mask of the
// group's rays that entered its box. A node is loaded once per group; each ray of the entry
// tests all its child boxes at once (the single-ray test, bit for bit), which gives one ray
// mask per child; the children are pushed in the octant's stored order, shared by every
// ray of the bucket, so the group follows the learned order exactly as each of its rays
// would. Leaves are tested ray by ray, two rays at a time (wide8 at FAST), or each triangle
// against 8 rays at once where many rays reach it (wide_groups.h); an occluded ray leaves every
// mask at once. While an entry is
// processed, the one below it on the stack (next, unless this one pushes children) is prefetched.
//
// The occluder cache: per octant, the last leaves that occluded a ray (most recent first),
// each with its box as its parent node stores it. A new ray tests those first. A ray that
// passes a cached box (the same float test) passes every box above it as well: child boxes
// lie inside their parents' (ValidateWide checks it) and the slab test is monotone in the
// planes (a NaN plane counts as unbounded on both). So a triangle the cache finds is one the
// full traversal would reach, tmax never shrinks in any-hit, and the answer is the
// traversal's, bit for bit. A ray the cache does not answer walks the tree as usual.

template <int W>
inline void SlotBox(const WideNode<W>& n, int slot, float* box) {
  for (int k = 0; k < 6; ++k) box[k] = n.bounds[k][slot];
}

/// DirectionOctant (wide_encoding.h) of the ray's direction, its three bits spelled out here:
/// through the helper GCC inlines the stream kernel differently.
static_assert(DirectionOctant(true, false, false) == 1u && DirectionOctant(false, true, false) == 2u &&
              DirectionOctant(false, false, true) == 4u);
[[gnu::always_inline]] inline uint32_t OctantOf(const Ray& r) {
  return (__builtin_signbit(r.dir.x) ? 1u : 0u) | (__builtin_signbit(r.dir.y) ? 2u : 0u) | (__builtin_signbit(r.dir.z) ? 4u : 0u);
}

constexpr size_t kStreamBlock = 4096;

/// Leaves of the learned set to test for octant o.
template <int W>
inline int HotCount(WideView<W> t, const StreamParams& p, int o) {
  if (!t.hot || !t.hot_count || p.hot <= 0) return 0;
  return p.hot < t.hot_count[o] ? p.hot : t.hot_count[o];
}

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

/// One block's rays (kStreamBlock at most; the octants' caches carry over from block to block)
/// bucketed by direction octant, in arrival order: order[start[o] ..
/// start[o + 1]) are octant o's indices into the block. Their answers start at 0.
[[gnu::always_inline]] inline void BucketByOctant(const Ray* rays, size_t n, uint8_t* occ, uint8_t* octant_of, uint32_t* order,
                                                  size_t start[9]) {
  // Four histograms, summed after: coherent rays (one octant after another) would otherwise
  // wait on the last ray's increment of the same counter.
  size_t count[4][8] = {};
  for (size_t i = 0; i < n; ++i) {
    octant_of[i] = static_cast<uint8_t>(OctantOf(rays[i]));
    ++count[i & 3][octant_of[i]];
    occ[i] = 0;
  }
  start[0] = 0;
  for (int o = 0; o < 8; ++o) start[o + 1] = start[o] + count[0][o] + count[1][o] + count[2][o] + count[3][o];
  size_t fill[8];
  for (int o = 0; o < 8; ++o) fill[o] = start[o];
  for (size_t i = 0; i < n; ++i) order[fill[octant_of[i]]++] = static_cast<uint32_t>(i);
}

/// The bounds rows a ray of octant `o` enters (near) and leaves (far) a box by, per axis.
[[gnu::always_inline]] inline void OctantRows(int o, int near_row[3], int far_row[3]) {
  for (int a = 0; a < 3; ++a) {
    const bool neg = (o >> a) & 1;  // OctantNegative(o, a), spelled out as OctantOf is
    near_row[a] = a + (neg ? 3 : 0);
    far_row[a] = a + (neg ? 0 : 3);
  }
}

/// The rays of `active` finish the subtree `ref` alone, each on the single-ray step (no masks
/// to keep there); `stop` takes each one that is occluded.
template <int W, bool kRobust, bool kCounted, class Group, class Stop>
[[gnu::always_inline]] inline void FinishAlone(WideView<W> t, const Scene& scene, const Group& group, uint64_t active, uint32_t ref, int o,
                                               const int* near_row, const int* far_row, uint32_t* single_stack, CountVisit& count, Stop&& stop) {
  for (uint64_t a = active; a; a &= a - 1) {
    const int j = __builtin_ctzll(a);
    RayState<W> one(group.Single(j, o, near_row, far_row), single_stack);
    one.ref = ref;
    StepResult res;
    if constexpr (kCounted) {
      do res = Step<W, CountVisit, kRobust, false>(t, scene, one, count, group.Watertight(j)); while (res == kGoOn);
    } else {
      NoVisit none;
      do res = Step<W, NoVisit, kRobust, false>(t, scene, one, none, group.Watertight(j)); while (res == kGoOn);
    }
    if (res == kHit) stop(uint64_t{1} << j);
  }
}

/// The rays of `live` that cached or learned leaf `leaf` occludes: its box, then its
/// triangles for the rays that enter it.
template <int W, bool kCounted, class Group>
[[gnu::always_inline]] inline uint64_t LeafOccludes(WideView<W> t, const Scene& scene, const Group& group, const OccluderLeaf& leaf,
                                                    uint64_t live, const int* near_row, const int* far_row, StreamCounters& c) {
  if constexpr (kCounted) c.cache_boxes += __builtin_popcountll(live);
  const uint64_t enter = group.BoxHits(leaf.box, live, near_row, far_row);
  if (!enter) return 0;
  if constexpr (kCounted) c.cache_leaves += __builtin_popcountll(enter);
  return group.LeafHits(t.packs, leaf.ref, scene, enter);
}

/// The rays of `active` that the tree's leaf `e` occludes; a leaf that stops any is cached for
/// the octant (its box read from its parent's slot).
template <int W, bool kCounted, class Group>
[[gnu::always_inline]] inline uint64_t TreeLeafHits(WideView<W> t, const Scene& scene, const Group& group, const StreamEntry& e, uint64_t active,
                                                    int capacity, OccluderCache& cache, CountVisit& count, StreamCounters& c) {
  if constexpr (kCounted) {
    ++c.group_leaves;
    for (int k = __builtin_popcountll(active); k > 0; --k) count.Leaf(t.packs, e.ref);
  }
  const uint64_t hit = group.LeafHits(t.packs, e.ref, scene, active);
  if (hit && capacity > 0) {
    float box[6];
    SlotBox(t.nodes[e.parent / 8], static_cast<int>(e.parent % 8), box);
    cache.Insert(e.ref, box, capacity);
  }
  return hit;
}

/// Starts the loads of the entry below the one being processed (popped next unless this one
/// pushes children): its node's four lines, or its leaf's first pack.
template <int W>
[[gnu::always_inline]] inline void PrefetchEntry(WideView<W> t, uint32_t ref) {
  const char* p = (ref & kWideLeafBit) ? reinterpret_cast<const char*>(t.packs + LeafFirstPack(ref)) : reinterpret_cast<const char*>(t.nodes + ref);
  for (int k = 0; k < 4; ++k) _mm_prefetch(p + 64 * k, _MM_HINT_T0);
}

inline uint64_t CountOccluded(const uint8_t* occ, size_t n) {
  uint64_t k = 0;
  for (size_t i = 0; i < n; ++i) k += occ[i];
  return k;
}

/// The group's rays tested first against the octant's cached occluders (those that stopped
/// its recent rays, each promoted when it stops one again) and then its learned leaves;
/// `probe` tests one leaf and stops the rays it occludes, so `live` shrinks as they go.
template <int W, bool kCounted, class Probe>
[[gnu::always_inline]] inline void ProbeOccluders(WideView<W> t, const StreamParams& params, int o, int capacity, int m, OccluderCache& cache,
                                                  const uint64_t& live, Probe&& probe, StreamCounters& c) {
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
}

/// The stream kernel, over a group policy (RowGroup, or ColumnGroup8 for wide8 on AVX2 and up).
template <int W, bool kRobust, bool kCounted, class Group>
void OccludedStream(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, const StreamParams& params,
                    StreamCounters* out) {
  const int width = params.width < 1 ? 1 : params.width > kMaxStreamWidth ? kMaxStreamWidth : params.width;
  const int capacity = params.cache < 0 ? 0 : params.cache > kMaxOccluderCache ? kMaxOccluderCache : params.cache;
  StreamCounters c;
  CountVisit count;
  Group group;
  uint32_t idx[kMaxStreamWidth];
  const Ray* ptr[kMaxStreamWidth];
  StreamStack stack;
  uint32_t single_stack[kStackSize];
  OccluderCache caches[8];
  uint32_t order[kStreamBlock];
  uint8_t octant_of[kStreamBlock];
  for (size_t block = 0; block < n; block += kStreamBlock) {
    const size_t bn = n - block < kStreamBlock ? n - block : kStreamBlock;
    const Ray* brays = rays + block;
    uint8_t* bocc = occ + block;
    size_t start[9];
    BucketByOctant(brays, bn, bocc, octant_of, order, start);
    for (int o = 0; o < 8; ++o) {
      OccluderCache& cache = caches[o];
      int near_row[3], far_row[3];
      OctantRows(o, near_row, far_row);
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
        auto probe = [&](const OccluderLeaf& leaf) {
          const uint64_t hit = LeafOccludes<W, kCounted>(t, scene, group, leaf, live, near_row, far_row, c);
          stop(hit);
          return hit;
        };
        ProbeOccluders<W, kCounted>(t, params, o, capacity, m, cache, live, probe, c);
        if (live == 0) continue;
        int top = 0;
        stack.Put(top++, {0, 0, live});
        while (top > 0) {
          const StreamEntry e = stack.Get(--top);
          const uint64_t active = e.mask & live;
          if (active == 0) continue;
          if (top > 0) PrefetchEntry(t, stack.ref[top - 1]);
          if (top > 1) PrefetchEntry(t, stack.ref[top - 2]);
          if (e.ref & kWideLeafBit) {
            if (const uint64_t hit = TreeLeafHits<W, kCounted>(t, scene, group, e, active, capacity, cache, count, c)) {
              stop(hit);
              if (live == 0) break;
            }
            continue;
          }
          if (params.single_below > 0 && __builtin_popcountll(active) <= params.single_below) {
            FinishAlone<W, kRobust, kCounted>(t, scene, group, active, e.ref, o, near_row, far_row, single_stack, count, stop);
            if (live == 0) break;
            continue;
          }
          const WideNode<W>& node = t.nodes[e.ref];
          if constexpr (kCounted) {
            ++c.group_nodes;
            for (int k = __builtin_popcountll(active); k > 0; --k) count.Node(node.count);
          }
          group.Expand(node, e.ref, o, active, near_row, far_row, stack, top);
        }
      }
    }
  }
  if constexpr (kCounted) {
    c.wide += count.c;
    c.occluded += CountOccluded(occ, n);
    *out += c;
  }
}

/// The group policy of the stream kernel for a width and precision.
template <int W, bool kRobust>
struct GroupFor {
  using type = RowGroup<W, kRobust>;
};
#if defined(__AVX2__)
template <bool kRobust>
struct GroupFor<8, kRobust> {
  using type = ColumnGroup8<kRobust>;
};
#endif

}  // namespace
}  // namespace srdh::SRDH_SIMD_NS
