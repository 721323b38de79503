// The ray, exactly as the wire and the .rays file carry it (docs/design.md).
#pragma once

#include <cstdint>

#include "core/geometry.h"

namespace srdh {

/// Eight little-endian float32: ox, oy, oz, tmin, dx, dy, dz, tmax. `dir` need not be
/// normalised; tmax may be +inf. A shadow ray is occluded when any triangle is hit with
/// t in [tmin, tmax].
struct Ray {
  Vec3 org;    ///< 12 bytes
  float tmin;  ///< 4 bytes
  Vec3 dir;    ///< 12 bytes
  float tmax;  ///< 4 bytes
};
static_assert(sizeof(Ray) == 32, "a ray is 32 bytes on the wire");

/// A closest hit: t, the scene triangle, barycentrics (b1, b2) of corners 1 and 2.
struct Hit {
  static constexpr uint32_t kNone = 0xffffffffu;
  float t = 0;
  uint32_t triangle = kNone;
  float u = 0, v = 0;
  bool Valid() const { return triangle != kNone; }
};

}  // namespace srdh
