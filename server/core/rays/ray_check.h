// The rule every ray is held to before it is traced (ValidateRays, core/rays/ray_io.h), for one
// ray at a time without a branch: what a gather loop uses to keep the rays that pass.
#pragma once

#include <emmintrin.h>

#include <limits>

#include "core/ray.h"

namespace srdh {

/// Embree's FLT_LARGE (common/math/constants.h): a ray with a larger origin or direction
/// component fails Embree's ray.valid() assertion, which Debian's build keeps on.
constexpr float kMaxRayComponent = 1.844e18f;

/// Whether `r` passes ValidateRays' checks, on the two halves of the ray (ox oy oz tmin, dx dy
/// dz tmax) in SSE2, the x86-64 baseline. Each lane's test is false for NaN: |c| <= 1.844e18 for
/// the six components (which also excludes infinities), 0 <= tmin <= FLT_MAX, tmax >= tmin, and
/// |dx| + |dy| + |dz| > 0 (a sum of magnitudes is zero only when each is).
inline bool RayPassesChecks(const Ray& r) {
  const __m128 abs_mask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  const float big = std::numeric_limits<float>::max(), inf = std::numeric_limits<float>::infinity();
  const __m128 org_max = _mm_setr_ps(kMaxRayComponent, kMaxRayComponent, kMaxRayComponent, big);
  const __m128 org_min = _mm_setr_ps(-inf, -inf, -inf, 0);
  const __m128 dir_max = _mm_setr_ps(kMaxRayComponent, kMaxRayComponent, kMaxRayComponent, inf);
  const __m128 lane3 = _mm_castsi128_ps(_mm_setr_epi32(0, 0, 0, -1));
  const __m128 a = _mm_loadu_ps(&r.org.x), b = _mm_loadu_ps(&r.dir.x);
  // (-inf, -inf, -inf, tmin): lane 3 of the direction half's lower bound is tmax >= tmin.
  const __m128 dir_min = _mm_or_ps(_mm_and_ps(lane3, a), _mm_andnot_ps(lane3, _mm_set1_ps(-inf)));
  __m128 ok = _mm_and_ps(_mm_cmple_ps(_mm_and_ps(a, abs_mask), org_max), _mm_cmpge_ps(a, org_min));
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmple_ps(_mm_and_ps(b, abs_mask), dir_max), _mm_cmpge_ps(b, dir_min)));
  const __m128 m = _mm_and_ps(b, abs_mask);
  const __m128 length = _mm_add_ss(_mm_add_ss(m, _mm_shuffle_ps(m, m, 1)), _mm_movehl_ps(m, m));
  return _mm_movemask_ps(ok) == 0xf && (_mm_movemask_ps(_mm_cmpgt_ss(length, _mm_setzero_ps())) & 1);
}

/// RayPassesChecks for four rays given as columns (lane k of each register: ray k's ox, oy, oz,
/// tmin, dx, dy, dz, tmax), as a 4-bit mask (bit k: ray k passes). The same tests, in the same
/// order of additions for the direction's length, so that the two never disagree.
inline int RaysPassChecks4(__m128 ox, __m128 oy, __m128 oz, __m128 tmin, __m128 dx, __m128 dy, __m128 dz, __m128 tmax) {
  const __m128 abs_mask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  const __m128 limit = _mm_set1_ps(kMaxRayComponent), big = _mm_set1_ps(std::numeric_limits<float>::max()), zero = _mm_setzero_ps();
  const auto within = [&](__m128 v) { return _mm_cmple_ps(_mm_and_ps(v, abs_mask), limit); };  // false for NaN and inf
  __m128 ok = _mm_and_ps(_mm_and_ps(within(ox), within(oy)), within(oz));
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_and_ps(within(dx), within(dy)), within(dz)));
  ok = _mm_and_ps(ok, _mm_and_ps(_mm_cmpge_ps(tmin, zero), _mm_cmple_ps(tmin, big)));
  ok = _mm_and_ps(ok, _mm_cmpge_ps(tmax, tmin));
  const __m128 length = _mm_add_ps(_mm_add_ps(_mm_and_ps(dx, abs_mask), _mm_and_ps(dy, abs_mask)), _mm_and_ps(dz, abs_mask));
  return _mm_movemask_ps(_mm_and_ps(ok, _mm_cmpgt_ps(length, zero)));
}

}  // namespace srdh
