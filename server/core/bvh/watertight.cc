// Out-of-line entry points of the watertight test for the per-ISA wide kernels, which may
// share code with the rest only through plain data and out-of-line calls (an inline function
// compiled with AVX-512 in one of them could be the copy the linker keeps for all).
#include "core/bvh/watertight.h"

#include "core/bvh/intersect.h"

namespace srdh {

WatertightRay MakeWatertightRay(const Ray& ray) { return WatertightRay(ray); }

bool WatertightHit(const Scene& scene, uint32_t triangle, const WatertightRay& ray, float t_max, float* t, float* u, float* v) {
  return IntersectTriangleWatertight(ray, scene.Vertex(triangle, 0), scene.Vertex(triangle, 1), scene.Vertex(triangle, 2), t_max,
                                     t, u, v);
}

}  // namespace srdh
