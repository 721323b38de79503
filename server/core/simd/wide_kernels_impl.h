// The wide traversal kernels, written once and compiled once per SIMD path: each including
// translation unit defines SRDH_SIMD_NS (its namespace) and is built with that path's flags
// (server/CMakeLists.txt). Everything here lives in an anonymous namespace and touches
// shared code only through plain data, out-of-line calls (Scene::AlphaPasses) and the
// always-inlined bit helpers of core/bvh/wide_encoding.h, so no inline function is emitted
// with one path's instructions and picked by the linker for another.
//
// Numerics are the binary traversal's, operation for operation (intersect.h), and every
// translation unit is built with -ffp-contract=off, so that a wide kernel computes the same
// bits as the scalar code:
//  - the slab test takes near and far planes by the direction's sign, drops a NaN plane
//    (maxps/minps return their second operand when the first is NaN, as MaxOrSecond does),
//    widens min(exit, t_max) by kBoxExitScale (both ends conservative), and is inclusive at
//    tmin and tmax;
//  - the triangle test is the same Moller-Trumbore, two-sided, edges inclusive (FAST), or the
//    same watertight test, finished in double by the scalar code where it must be (ROBUST).
//
// The parts, each in the per-path namespace below (an anonymous one inside it):
//  - wide_boxes.h: ray values and the slab tests (Planes4, Planes8, BoxTester, BoxHit);
//  - wide_leaves.h: the triangle tests on packs of 4 and a leaf's any-hit test;
//  - wide_single.h: the single-ray step and traversals (any-hit, closest-hit) and visitors;
//  - wide_groups.h, wide_stream.h: the stream kernel, its group policies and occluder cache;
//  - here: the entry points and this path's kernel table (WidthKernels in simd.h).
#ifndef SRDH_SIMD_NS
#error "define SRDH_SIMD_NS before including wide_kernels_impl.h"
#endif

#include <cstddef>
#include <cstdint>

#include "core/simd/simd.h"
#include "core/simd/wide_single.h"
#include "core/simd/wide_stream.h"

namespace srdh::SRDH_SIMD_NS {
namespace {

// The instances, one per combination of switches: each is reached through a pointer (the
// tables in OccludedDispatch), so that each is compiled as a function of its own whatever the
// dispatch around it.

template <int W, bool kRobust, bool kCounted>
void OccludedEntry(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, WideCounters* c) {
  if constexpr (kCounted) OccludedCountedRange<W, kRobust>(t, scene, rays, n, occ, c);
  else OccludedRange<W, kRobust>(t, scene, rays, n, occ);
}

template <int W, bool kRobust, bool kCounted>
void StreamEntryPoint(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, const StreamParams& p,
                      StreamCounters* c) {
  OccludedStream<W, kRobust, kCounted, typename GroupFor<W, kRobust>::type>(t, scene, rays, n, occ, p, c);
}

/// The one any-hit entry point of a width: the options pick the instance, once per call.
template <int W>
void OccludedDispatch(WideView<W> t, const Scene& scene, const Ray* rays, size_t n, uint8_t* occ, const WideOptions& o) {
  using OneByOne = void (*)(WideView<W>, const Scene&, const Ray*, size_t, uint8_t*, WideCounters*);
  using Streamed = void (*)(WideView<W>, const Scene&, const Ray*, size_t, uint8_t*, const StreamParams&, StreamCounters*);
  // [precision][counted]
  static constexpr OneByOne kOneByOne[2][2] = {{OccludedEntry<W, false, false>, OccludedEntry<W, false, true>},
                                               {OccludedEntry<W, true, false>, OccludedEntry<W, true, true>}};
  static constexpr Streamed kStreamed[2][2] = {{StreamEntryPoint<W, false, false>, StreamEntryPoint<W, false, true>},
                                               {StreamEntryPoint<W, true, false>, StreamEntryPoint<W, true, true>}};
  const int robust = o.precision == Precision::kRobust ? 1 : 0;
  if (o.stream) {
    kStreamed[robust][o.stream_counters ? 1 : 0](t, scene, rays, n, occ, *o.stream, o.stream_counters);
  } else if (o.leaf_visit) {
    for (size_t i = 0; i < n; ++i) occ[i] = RecordLeaves<W>(t, scene, rays[i], o.leaf_visit, o.leaf_ctx);  // FAST only (WideOptions)
  } else {
    kOneByOne[robust][o.counters ? 1 : 0](t, scene, rays, n, occ, o.counters);
  }
}

template <int W>
WidthKernels<W> Table() {
  return {OccludedDispatch<W>, IntersectRange<W>};
}

}  // namespace

const WideKernels& Kernels() {
  static const WideKernels k = {Table<4>(), Table<8>()};
  return k;
}

}  // namespace srdh::SRDH_SIMD_NS
