// srdh-bench-quantized's layout: a wide8 tree whose child boxes are quantized to 8 bits per
// plane against their node's box (an experiment: do quantized boxes
// measure faster, and on which scenes?). Not a shipped layout.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/wide.h"

namespace srdh::bench {

/// 128 bytes: the decoding grid (16 bytes) and the 8-bit planes (48) in the first cache line,
/// the children and the per-octant orders in the second.
struct alignas(64) QuantizedNode8 {
  float origin[3];   ///< the node box's minimum corner
  int8_t exponent[3];  ///< e per axis: a plane is origin + q * 2^e
  uint8_t count;
  uint8_t q[6][8];   ///< rows 0-2: children's min x y z; 3-5: max (empty slots: min 255, max 0)
  uint32_t child[8];
  uint8_t orders[WideOrder<8>::kArrayBytes];  ///< as WideNode<8>::orders (wide_encoding.h)
  uint8_t pad2[8];
};
static_assert(sizeof(QuantizedNode8) == 128);

struct QuantizedWide8 {
  std::vector<QuantizedNode8> nodes;
  std::vector<TrianglePack> packs;
  size_t MemoryBytes() const { return nodes.size() * sizeof(QuantizedNode8) + packs.size() * sizeof(TrianglePack); }
};

/// Quantizes `wide`'s child boxes outward; every decoded box contains its float box (checked:
/// an error names the node otherwise).
absl::StatusOr<QuantizedWide8> Quantize(const Wide8Bvh& wide);

/// Any-hit on the quantized tree with AVX2 (only where the CPU has it); returns the nodes
/// visited.
uint64_t OccludedQuantizedAvx2(const QuantizedWide8& t, const Scene& scene, std::span<const Ray> rays, uint8_t* occluded);

}  // namespace srdh::bench
