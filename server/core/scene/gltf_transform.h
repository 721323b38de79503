// The node transforms of the glTF loader: glTF's column-major 4x4 matrices, a node's local
// transform (its matrix, or translation * rotation * scale) and a point carried through one.
#pragma once

#include <tiny_gltf.h>

#include <algorithm>
#include <array>

#include "core/geometry.h"

namespace srdh::gltf {

using Mat4 = std::array<double, 16>;  // column-major, as glTF stores it

inline constexpr Mat4 kIdentity = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
inline Mat4 Multiply(const Mat4& a, const Mat4& b) {
  Mat4 r{};
  for (int c = 0; c < 4; ++c)
    for (int row = 0; row < 4; ++row) {
      double s = 0;
      for (int k = 0; k < 4; ++k) s += a[k * 4 + row] * b[c * 4 + k];
      r[c * 4 + row] = s;
    }
  return r;
}

/// The node's local transform: its matrix, or T * R * S.
inline Mat4 LocalMatrix(const tinygltf::Node& n) {
  if (n.matrix.size() == 16) {
    Mat4 m;
    std::copy(n.matrix.begin(), n.matrix.end(), m.begin());
    return m;
  }
  Mat4 m = kIdentity;
  if (n.rotation.size() == 4) {
    double x = n.rotation[0], y = n.rotation[1], z = n.rotation[2], w = n.rotation[3];
    m = {1 - 2 * (y * y + z * z), 2 * (x * y + z * w),     2 * (x * z - y * w),     0,
         2 * (x * y - z * w),     1 - 2 * (x * x + z * z), 2 * (y * z + x * w),     0,
         2 * (x * z + y * w),     2 * (y * z - x * w),     1 - 2 * (x * x + y * y), 0,
         0,                       0,                       0,                       1};
  }
  if (n.scale.size() == 3)
    for (int c = 0; c < 3; ++c)
      for (int row = 0; row < 3; ++row) m[c * 4 + row] *= n.scale[c];
  if (n.translation.size() == 3)
    for (int row = 0; row < 3; ++row) m[12 + row] = n.translation[row];
  return m;
}

inline Vec3 TransformPoint(const Mat4& m, const float* p) {
  double r[3];
  for (int row = 0; row < 3; ++row)
    r[row] = m[row] * p[0] + m[4 + row] * p[1] + m[8 + row] * p[2] + m[12 + row];
  return {static_cast<float>(r[0]), static_cast<float>(r[1]), static_cast<float>(r[2])};
}

}  // namespace srdh::gltf
