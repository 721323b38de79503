// Run-time choice of the SIMD path. One binary runs on any x86-64 CPU: the wide traversal is
// compiled three times (SSE2; AVX2 with FMA and BMI2; AVX-512 F, VL, DQ, BW), each in its own translation unit and
// namespace, and the best path the CPU supports is picked at start. SRDH_SIMD (or a tool's
// --simd flag) forces a path, so that tests can run every path the CPU has.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "core/bvh/wide.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

enum class SimdPath : uint8_t { kSse = 0, kAvx2 = 1, kAvx512 = 2 };

std::string_view SimdPathName(SimdPath p);                 ///< sse2, avx2, avx512
std::optional<SimdPath> ParseSimdPath(std::string_view s);  ///< those names, or sse, avx-512
bool CpuSupports(SimdPath p);
std::vector<SimdPath> SupportedSimdPaths();                 ///< in increasing order
/// The path in use: the forced one, else SRDH_SIMD when set and supported, else the best.
SimdPath ActiveSimdPath();
/// Forces a path for the whole process; FAILED_PRECONDITION if the CPU lacks it.
absl::Status ForceSimdPath(SimdPath p);
/// Parses and forces `name` ("auto" restores the default); INVALID_ARGUMENT naming it.
absl::Status ForceSimdPath(std::string_view name);
/// One line for logs: the path in use, and what the CPU supports.
std::string SimdSummary();

/// A wide tree as the kernels see it: raw pointers only, so that the kernels' translation
/// units instantiate nothing shared with the rest of the program (no ODR clash between
/// copies compiled for different instruction sets).
template <int W>
struct WideView {
  const WideNode<W>* nodes;
  const TrianglePack* packs;
  const OccluderLeaf* hot = nullptr;   ///< 8 * kMaxHotLeaves, the learned test-first set
  const uint8_t* hot_count = nullptr;  ///< per octant
};

/// Called with each leaf's first pack, in visiting order (tests' leaf-order check).
using LeafVisitFn = void (*)(void* ctx, uint32_t first_pack, uint32_t packs);

/// How one call of the any-hit kernel runs: every switch it has, read once per call to pick
/// the template instance compiled for that combination (the hot loops keep their
/// specialisation; nothing is decided per node), so a new switch adds no table entry. Plain
/// data: the kernels only read it.
struct WideOptions {
  /// kRobust: the watertight triangle test, the same traversal.
  Precision precision = Precision::kFast;
  /// Set: the rays as octant ray streams with these parameters (the same answers, bit for
  /// bit); null: one ray at a time.
  const StreamParams* stream = nullptr;
  /// One ray at a time, set: the counted variant of the same code adds its exact work here.
  WideCounters* counters = nullptr;
  /// Streams, set: the counted stream variant adds its exact work here.
  StreamCounters* stream_counters = nullptr;
  /// One ray at a time, set: each leaf reported in visiting order, to leaf_visit(leaf_ctx,
  /// ...), always at kFast (the leaf order does not depend on the triangle test; no extra
  /// instance is compiled), and counters are not kept.
  LeafVisitFn leaf_visit = nullptr;
  void* leaf_ctx = nullptr;
};

/// The kernels of one width on one path. Every function takes a range of rays (already
/// validated).
template <int W>
struct WidthKernels {
  /// Any-hit, occluded[i] for rays[i], run as `options` says.
  void (*occluded)(WideView<W>, const Scene&, const Ray*, size_t, uint8_t* occluded, const WideOptions& options);
  /// Closest hits (FAST), into hits[i].
  void (*intersect)(WideView<W>, const Scene&, const Ray*, size_t, Hit* hits);
};

/// The kernels of one path, both widths.
struct WideKernels {
  WidthKernels<4> w4;
  WidthKernels<8> w8;
  template <int W>
  const WidthKernels<W>& Width() const {
    if constexpr (W == 4) return w4;
    else return w8;
  }
};

/// The kernels of `p` (which the CPU must support).
const WideKernels& KernelsFor(SimdPath p);

namespace simd_sse { const WideKernels& Kernels(); }
namespace simd_avx2 { const WideKernels& Kernels(); }
namespace simd_avx512 { const WideKernels& Kernels(); }

}  // namespace srdh
