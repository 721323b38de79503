// Out-of-line entry points of the watertight test for the per-ISA wide kernels, which may
// share code with the rest only through plain data and out-of-line calls (an inline function
// compiled with AVX-512 in one of them could be the copy the linker keeps for all).
#include "core/bvh/watertight.h"

#include "core/bvh/intersect.h"

namespace srdh {

WatertightRay MakeWatertightRay(const Ray& ray) { return WatertightRay(ray); }

bool WatertightHit(const WatertightRay& ray, const TrianglePack& p, int lane, float t_max, float* t, float* u, float* v) {
  const Vec3 a{p.v0[0][lane], p.v0[1][lane], p.v0[2][lane]}, b{p.v1[0][lane], p.v1[1][lane], p.v1[2][lane]},
      c{p.v2[0][lane], p.v2[1][lane], p.v2[2][lane]};
  return IntersectTriangleWatertight(ray, a, b, c, t_max, t, u, v);
}

}  // namespace srdh
