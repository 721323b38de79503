// The build representation every builder produces, and its flattening into a Bvh.
#pragma once

#include <cstdint>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"

namespace srdh {

/// A node of a tree under construction (pbrt's BVHBuildNode idea: the build form is kept
/// apart from the flat traversal form). A leaf has count > 0 and `triangles`; an inner
/// node has two children and their boxes.
struct BuildNode {
  BuildNode* child[2] = {nullptr, nullptr};
  Bounds3 child_box[2];
  const uint32_t* triangles = nullptr;  ///< scene triangle ids of a leaf
  uint32_t count = 0;
  int8_t axis = -1;                     ///< split axis; -1: derive from the child boxes
  uint8_t order = static_cast<uint8_t>(Kernel::kFrontToBack);  ///< stored kernel
  /// When set, a left/right-first `order` means "lower/upper centre first" after
  /// flattening, not "child[0]/child[1] first" (for subtrees whose child order is arbitrary).
  bool geometric_order = false;
};

/// Flattens depth-first. Children are swapped where needed so that the left child has the
/// smaller box centre on the node's axis (which is derived, when not given, as the axis on
/// which the child centres lie farthest apart); a stored left/right-first order is swapped
/// with them so that its meaning is kept. Fails if the tree is deeper than kMaxTreeDepth.
absl::StatusOr<Bvh> FlattenBuildTree(const BuildNode* root, const Bounds3& root_box,
                                     const Scene& scene);

}  // namespace srdh
