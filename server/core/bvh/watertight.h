// The watertight ray/triangle test (intersect.h) behind out-of-line calls, for code compiled
// with other instruction sets (server/core/simd/).
#pragma once

#include <cstdint>

#include "core/bvh/intersect.h"  // WatertightRay: plain data here; its inline functions are not called
#include "core/scene/scene.h"

namespace srdh {

WatertightRay MakeWatertightRay(const Ray& ray);

/// IntersectTriangleWatertight on the scene's triangle `triangle`.
bool WatertightHit(const Scene& scene, uint32_t triangle, const WatertightRay& ray, float t_max, float* t, float* u, float* v);

}  // namespace srdh
