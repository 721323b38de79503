// Run-time choice of the SIMD path. One binary runs on any x86-64 CPU: the wide traversal is
// compiled three times (SSE4.1, AVX2+FMA, AVX-512), each in its own translation unit and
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
#include "core/rays/ray.h"
#include "core/scene/scene.h"

namespace srdh {

enum class SimdPath : uint8_t { kSse = 0, kAvx2 = 1, kAvx512 = 2 };

std::string_view SimdPathName(SimdPath p);                 ///< sse4.1, avx2, avx512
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

/// The kernels of one path. Every function takes a range of rays (already validated).
struct WideKernels {
  void (*occluded4)(WideView<4>, const Scene&, const Ray*, size_t, uint8_t* occluded);
  void (*occluded8)(WideView<8>, const Scene&, const Ray*, size_t, uint8_t* occluded);
  void (*occluded4_counted)(WideView<4>, const Scene&, const Ray*, size_t, uint8_t*, WideCounters*);
  void (*occluded8_counted)(WideView<8>, const Scene&, const Ray*, size_t, uint8_t*, WideCounters*);
  void (*intersect4)(WideView<4>, const Scene&, const Ray*, size_t, Hit* hits);
  void (*intersect8)(WideView<8>, const Scene&, const Ray*, size_t, Hit* hits);
  bool (*leaves4)(WideView<4>, const Scene&, const Ray&, LeafVisitFn, void* ctx);
  bool (*leaves8)(WideView<8>, const Scene&, const Ray&, LeafVisitFn, void* ctx);
  /// Precision::kRobust: the same traversal, the watertight triangle test.
  void (*occluded4_robust)(WideView<4>, const Scene&, const Ray*, size_t, uint8_t* occluded);
  void (*occluded8_robust)(WideView<8>, const Scene&, const Ray*, size_t, uint8_t* occluded);
  void (*occluded4_counted_robust)(WideView<4>, const Scene&, const Ray*, size_t, uint8_t*, WideCounters*);
  void (*occluded8_counted_robust)(WideView<8>, const Scene&, const Ray*, size_t, uint8_t*, WideCounters*);
  /// The stream kernel (answers identical to the single-ray kernel's), indexed by
  /// 2 * robust + counted; the counted ones add to the StreamCounters they are given.
  void (*stream4[4])(WideView<4>, const Scene&, const Ray*, size_t, uint8_t*, const StreamParams&, StreamCounters*);
  void (*stream8[4])(WideView<8>, const Scene&, const Ray*, size_t, uint8_t*, const StreamParams&, StreamCounters*);
};

/// The kernels of `p` (which the CPU must support).
const WideKernels& KernelsFor(SimdPath p);

namespace simd_sse { const WideKernels& Kernels(); }
namespace simd_avx2 { const WideKernels& Kernels(); }
namespace simd_avx512 { const WideKernels& Kernels(); }

}  // namespace srdh
