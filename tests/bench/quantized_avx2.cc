// The quantized-box experiment of srdh-bench-quantized (built with the AVX2 path's flags; the
// benchmark calls it only where the CPU has AVX2). A wide8 node whose child boxes are 8-bit
// offsets from the node's box on a power-of-two grid: 128 bytes (two cache lines) instead of
// 256 (four). Boxes are quantized outward and checked after decoding, so they contain the
// float boxes and the any-hit answers are the same. The traversal is the shipped wide8 kernel's
// skeleton with the box test reading the quantized rows.
#define SRDH_SIMD_NS bench_quantized_avx2
#include "core/simd/wide_kernels_impl.h"
#include "core/device/embree_device.h"
#include "quantized.h"

#include <cmath>

namespace srdh::bench {

namespace {

using namespace srdh::bench_quantized_avx2;

/// Decodes one of the six rows (0-2 min x y z, 3-5 max) of a node's child boxes: origin +
/// q * 2^e, the same float operations as Quantize's check, so the decoded boxes are the ones
/// checked to contain the float boxes.
inline __m256 Row(const QuantizedNode8& n, int row) {
  const int axis = row % 3;
  __m256 q = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(n.q[row]))));
  const __m256 scale = _mm256_castsi256_ps(_mm256_set1_epi32((n.exponent[axis] + 127) << 23));  // 2^e
  return _mm256_add_ps(_mm256_set1_ps(n.origin[axis]), _mm256_mul_ps(q, scale));
}

inline uint32_t QuantizedMask(const QuantizedNode8& n, const RayS& r, const Ray8& v) {
  const __m256 inf = _mm256_set1_ps(__builtin_inff());
  const __m256 scale = _mm256_set1_ps(kBoxExitScale);
  __m256 nn[3], ff[3];
  for (int a = 0; a < 3; ++a) {
    nn[a] = _mm256_mul_ps(_mm256_sub_ps(Row(n, r.near_row[a]), v.org[a]), v.inv[a]);
    ff[a] = _mm256_mul_ps(_mm256_sub_ps(Row(n, r.far_row[a]), v.org[a]), v.inv[a]);
  }
  __m256 tnear = _mm256_max_ps(nn[0], _mm256_max_ps(nn[1], _mm256_max_ps(nn[2], v.tmin)));
  __m256 tfar = _mm256_min_ps(ff[0], _mm256_min_ps(ff[1], _mm256_min_ps(ff[2], inf)));
  tfar = _mm256_min_ps(_mm256_set1_ps(r.tmax), _mm256_mul_ps(tfar, scale));
  return static_cast<uint32_t>(_mm256_movemask_ps(_mm256_cmp_ps(tnear, tfar, _CMP_LE_OQ)));
}

bool OccludedOne(const QuantizedWide8& t, const Scene& scene, const Ray& ray, uint64_t* nodes) {
  uint32_t stack[kStackSize];
  int top = 0;
  RayS r(ray);
  Ray8 v(r);
  uint32_t ref = 0;
  for (;;) {
    if (IsWideLeaf(ref)) {
      if (LeafOccludes(t.packs.data(), ref, scene, r)) return true;
    } else {
      const QuantizedNode8& n = t.nodes[ref];
      ++*nodes;
      // Slots past `count` are empty; on an axis where the node box is flat their decoded
      // min and max can meet, so they are masked off here.
      uint32_t mask = QuantizedMask(n, r, v) & ((1u << n.count) - 1);
      if (mask != 0) {
        uint32_t order = WideOrder<8>::Load(n.orders, r.octant);
        uint32_t hit[8];
        int count = 0;
#pragma GCC unroll 8
        for (int k = 0; k < 8; ++k) {
          uint32_t slot = WideOrder<8>::Slot(order, 0);
          order >>= WideOrder<8>::kSlotBits;
          hit[count] = n.child[slot];
          count += (mask >> slot) & 1;
        }
        for (int k = count - 1; k > 0; --k) stack[top++] = hit[k];
        ref = hit[0];
        continue;
      }
    }
    if (top == 0) return false;
    ref = stack[--top];
  }
}

}  // namespace

uint64_t OccludedQuantizedAvx2(const QuantizedWide8& t, const Scene& scene, std::span<const Ray> rays, uint8_t* occluded) {
  FlushToZeroScope ftz;
  uint64_t nodes = 0;
  for (size_t i = 0; i < rays.size(); ++i) occluded[i] = OccludedOne(t, scene, rays[i], &nodes);
  return nodes;
}

}  // namespace srdh::bench
