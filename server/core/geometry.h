// Small value types shared by the scene model, the builders and the traversal.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

namespace srdh {

/// A 3-component float vector. Plain data: 12 bytes, no padding.
struct Vec3 {
  float x = 0, y = 0, z = 0;

  float operator[](int i) const { return i == 0 ? x : (i == 1 ? y : z); }
  float& operator[](int i) { return i == 0 ? x : (i == 1 ? y : z); }
};
static_assert(sizeof(Vec3) == 12);

inline Vec3 operator+(Vec3 a, Vec3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline Vec3 operator-(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline Vec3 operator*(Vec3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline Vec3 operator*(float s, Vec3 a) { return a * s; }
inline Vec3 operator-(Vec3 a) { return {-a.x, -a.y, -a.z}; }
inline float Dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline Vec3 Cross(Vec3 a, Vec3 b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
inline float Length(Vec3 a) { return std::sqrt(Dot(a, a)); }
inline Vec3 Normalize(Vec3 a) {
  float len = Length(a);
  return len > 0 ? a * (1.0f / len) : a;
}
inline Vec3 Min(Vec3 a, Vec3 b) {
  return {std::min(a.x, b.x), std::min(a.y, b.y), std::min(a.z, b.z)};
}
inline Vec3 Max(Vec3 a, Vec3 b) {
  return {std::max(a.x, b.x), std::max(a.y, b.y), std::max(a.z, b.z)};
}
inline Vec3 Abs(Vec3 a) { return {std::fabs(a.x), std::fabs(a.y), std::fabs(a.z)}; }
inline bool IsFinite(Vec3 a) {
  return std::isfinite(a.x) && std::isfinite(a.y) && std::isfinite(a.z);
}

/// An axis-aligned box. Empty boxes have min > max on every axis.
struct Bounds3 {
  Vec3 min{std::numeric_limits<float>::infinity(), std::numeric_limits<float>::infinity(),
           std::numeric_limits<float>::infinity()};
  Vec3 max{-std::numeric_limits<float>::infinity(), -std::numeric_limits<float>::infinity(),
           -std::numeric_limits<float>::infinity()};

  void Extend(Vec3 p) {
    min = Min(min, p);
    max = Max(max, p);
  }
  void Extend(const Bounds3& b) {
    min = Min(min, b.min);
    max = Max(max, b.max);
  }
  bool Empty() const { return min.x > max.x || min.y > max.y || min.z > max.z; }
  Vec3 Extent() const { return max - min; }
  Vec3 Center() const { return (min + max) * 0.5f; }
  float Diagonal() const { return Empty() ? 0.0f : Length(Extent()); }
  /// Surface area; 0 for an empty box. The SAH's probability measure.
  float Area() const {
    if (Empty()) return 0.0f;
    Vec3 e = Extent();
    return 2.0f * (e.x * e.y + e.y * e.z + e.z * e.x);
  }
  /// True when `inner` lies inside this box (inclusive).
  bool Contains(const Bounds3& inner) const {
    return inner.min.x >= min.x && inner.min.y >= min.y && inner.min.z >= min.z &&
           inner.max.x <= max.x && inner.max.y <= max.y && inner.max.z <= max.z;
  }
  int LargestAxis() const {
    Vec3 e = Extent();
    return e.x >= e.y && e.x >= e.z ? 0 : (e.y >= e.z ? 1 : 2);
  }
};

static_assert(sizeof(Bounds3) == 24, "min then max, 6 contiguous floats");

}  // namespace srdh
