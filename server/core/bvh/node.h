// The flat BVH node shared by every tree (SAH and SRDH) and every traversal.
#pragma once

#include <cstdint>

#include "core/geometry.h"

namespace srdh {

/// A child-order policy, kappa(N, r) in the paper: the probability that ray r visits the
/// left child of inner node N first. The first four can be stored in a node.
enum class Kernel : uint8_t {
  kLeftFirst = 0,    ///< kappa = 1
  kRightFirst = 1,   ///< kappa = 0
  kFrontToBack = 2,  ///< left first when the ray's direction on the split axis is >= 0
  kBackToFront = 3,  ///< the opposite
  kRandom = 4,       ///< kappa = 0.5, seeded per ray (traversal only, never stored)
  kStored = 5,       ///< each node's own `order` field (traversal only)
};

/// How exactly a ray/triangle hit is decided. FAST: Moller-Trumbore, edges widened by
/// kEdgeMargin (two triangles sharing an edge can still both miss a ray through it, rarely). ROBUST: the watertight test (Woop, Benthin, Wald 2013) on the scene's own
/// vertices, with the double-precision fallback. Box tests are conservative in both.
enum class Precision : uint8_t { kFast = 0, kRobust = 1 };

/// How alpha-tested triangles count. EXACT: a hit counts where the mask lets it (the
/// default). OPAQUE: every alpha-tested triangle is solid; faster, and wrong on foliage.
enum class AlphaMode : uint8_t { kExact = 0, kOpaque = 1 };

/// One node of a binary BVH in depth-first order: 32 bytes, two to a cache line.
/// An inner node's left child is the next node; its right child is at `offset`.
/// The builders put the child with the smaller box centre on `axis` on the left, so
/// front-to-back needs only the sign of the ray's direction on that axis.
struct alignas(32) Node {
  float bounds[6];      ///< 24 bytes: min x, y, z, then max x, y, z
  uint32_t offset;      ///< 4 bytes: inner: index of the right child; leaf: first triangle
  uint16_t count;       ///< 2 bytes: leaf: triangle count (> 0); inner: 0
  uint8_t axis;         ///< 1 byte: inner: split axis (0 x, 1 y, 2 z)
  uint8_t order;        ///< 1 byte: inner: the stored Kernel (kLeftFirst..kBackToFront)

  bool IsLeaf() const { return count != 0; }
  Bounds3 Box() const {
    return {{bounds[0], bounds[1], bounds[2]}, {bounds[3], bounds[4], bounds[5]}};
  }
  void SetBox(const Bounds3& b) {
    for (int a = 0; a < 3; ++a) {
      bounds[a] = b.min[a];
      bounds[3 + a] = b.max[a];
    }
  }
};
static_assert(sizeof(Node) == 32, "a node is 32 bytes");

/// A triangle as the traversal reads it, in leaf order: its three corners exactly as the
/// scene has them (Moller-Trumbore forms its edges v1 - v0 and v2 - v0 when it tests; the
/// watertight test needs the vertices themselves, the same floats in every triangle that
/// shares them), and the scene's triangle id.
struct LeafTriangle {
  Vec3 v0;       ///< 12 bytes
  Vec3 v1;       ///< 12 bytes
  Vec3 v2;       ///< 12 bytes
  uint32_t id;   ///< 4 bytes: scene triangle index, kAlphaBit set if alpha-tested
  static constexpr uint32_t kAlphaBit = 0x80000000u;
  uint32_t SceneId() const { return id & ~kAlphaBit; }
  bool AlphaTested() const { return (id & kAlphaBit) != 0; }
};
static_assert(sizeof(LeafTriangle) == 40);

}  // namespace srdh
