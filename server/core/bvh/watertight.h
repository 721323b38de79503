// The watertight ray/triangle test (intersect.h) behind out-of-line calls, for code compiled
// with other instruction sets (server/core/simd/).
#pragma once

#include <cstdint>

#include "core/bvh/intersect.h"  // WatertightRay: plain data here; its inline functions are not called
#include "core/bvh/wide.h"

namespace srdh {

WatertightRay MakeWatertightRay(const Ray& ray);

/// IntersectTriangleWatertight on lane `lane` of a wide leaf's pack.
bool WatertightHit(const WatertightRay& ray, const TrianglePack& pack, int lane, float t_max, float* t, float* u, float* v);

}  // namespace srdh
