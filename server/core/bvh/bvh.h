// A flattened binary BVH over a scene's triangles, and what can be said about one.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "core/bvh/node.h"
#include "core/scene/scene.h"

namespace srdh {

/// A flattened tree: nodes in depth-first order (root at 0), triangles in leaf order.
struct Bvh {
  std::vector<Node> nodes;
  std::vector<LeafTriangle> triangles;
  int depth = 0;  ///< levels, a lone leaf is depth 1

  size_t MemoryBytes() const {
    return nodes.size() * sizeof(Node) + triangles.size() * sizeof(LeafTriangle);
  }
  size_t LeafCount() const;
  /// The SAH cost with c_b = c_p = 1: sum over inner nodes of A(N)/A(root) plus, over
  /// leaves, A(N)/A(root) times the triangle count.
  double SahCost() const;
};

/// The leaf-order triangle record for a scene triangle.
LeafTriangle MakeLeafTriangle(const Scene& scene, uint32_t triangle);

/// Checks the invariants every builder must keep: node links in range and depth-first,
/// each child's box inside its parent's, each leaf's box holding its triangles, and each
/// scene triangle in exactly one leaf (at least one when `allow_duplicates`, as spatial
/// splits do). The message names the first broken node.
absl::Status ValidateBvh(const Bvh& bvh, const Scene& scene, bool allow_duplicates = false);

}  // namespace srdh
