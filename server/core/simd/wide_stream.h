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
// would. Leaves are tested ray by ray, or each triangle against 8 rays at once where many rays
// reach it (wide_groups.h); an occluded ray leaves every mask at once.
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
inline uint32_t OctantOf(const Ray& r) {
  return (__builtin_signbit(r.dir.x) ? 1u : 0u) | (__builtin_signbit(r.dir.y) ? 2u : 0u) | (__builtin_signbit(r.dir.z) ? 4u : 0u);
}

constexpr size_t kStreamBlock = 4096;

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

/// The stream kernel, over a group policy (RowGroup, or ColumnGroup8 for wide8 on AVX2 and up).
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
        const bool neg = (o >> a) & 1;  // OctantNegative(o, a), spelled out as OctantOf is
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
          const uint32_t ord = WideOrder<W>::Load(node.orders, o);
          // Last position first, so that the first is popped first. Without a branch: each
          // entry is written and kept when it has rays. (WideOrder<W>::Slot(ord, k), spelled
          // out as OctantOf is.)
#pragma GCC unroll 8
          for (int k = W - 1; k >= 0; --k) {
            const uint32_t slot = (ord >> (WideOrder<W>::kSlotBits * k)) & WideOrder<W>::kSlotMask;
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
template <bool kRobust>
struct GroupFor<8, kRobust> {
  using type = ColumnGroup8<kRobust>;
};
#endif

}  // namespace
}  // namespace srdh::SRDH_SIMD_NS
