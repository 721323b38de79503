#include "core/bvh/bvh.h"

#include <utility>

#include "absl/strings/str_cat.h"

namespace srdh {

size_t Bvh::LeafCount() const {
  size_t n = 0;
  for (const Node& node : nodes) n += node.IsLeaf();
  return n;
}

double Bvh::SahCost() const {
  if (nodes.empty()) return 0;
  double root_area = nodes[0].Box().Area();
  if (root_area <= 0) return nodes[0].IsLeaf() ? nodes[0].count : 1;
  double cost = 0;
  for (const Node& node : nodes) {
    double p = node.Box().Area() / root_area;
    cost += node.IsLeaf() ? p * node.count : p;
  }
  return cost;
}

LeafTriangle MakeLeafTriangle(const Scene& scene, uint32_t triangle) {
  Vec3 v0 = scene.Vertex(triangle, 0);
  LeafTriangle t;
  t.v0 = v0;
  t.v1 = scene.Vertex(triangle, 1);
  t.v2 = scene.Vertex(triangle, 2);
  t.id = triangle | (scene.IsAlphaTested(triangle) ? LeafTriangle::kAlphaBit : 0u);
  return t;
}

absl::Status ValidateBvh(const Bvh& bvh, const Scene& scene, bool allow_duplicates) {
  if (bvh.nodes.empty()) return absl::InternalError("BVH has no nodes");
  std::vector<uint32_t> seen(scene.TriangleCount(), 0);
  std::vector<uint8_t> visited(bvh.nodes.size(), 0);
  std::vector<std::pair<uint32_t, int>> stack = {{0, 1}};
  int depth = 0;
  while (!stack.empty()) {
    auto [index, level] = stack.back();
    stack.pop_back();
    depth = std::max(depth, level);
    if (index >= bvh.nodes.size()) return absl::InternalError(absl::StrCat("node index ", index, " out of range"));
    if (visited[index]++) return absl::InternalError(absl::StrCat("node ", index, " is reached twice"));
    const Node& node = bvh.nodes[index];
    Bounds3 box = node.Box();
    if (node.IsLeaf()) {
      if (size_t{node.offset} + node.count > bvh.triangles.size())
        return absl::InternalError(absl::StrCat("leaf ", index, " triangles out of range"));
      for (uint32_t i = node.offset; i < node.offset + node.count; ++i) {
        uint32_t id = bvh.triangles[i].SceneId();
        if (id >= seen.size()) return absl::InternalError(absl::StrCat("leaf ", index, " names triangle ", id));
        ++seen[id];
        if (!allow_duplicates && !box.Contains(scene.TriangleBounds(id)))
          return absl::InternalError(absl::StrCat("leaf ", index, " box does not hold triangle ", id));
      }
      continue;
    }
    // The kernels index the ray's direction signs by the axis and dispatch on the order.
    if (node.axis > 2) return absl::InternalError(absl::StrCat("inner node ", index, " has split axis ", int(node.axis)));
    if (node.order > static_cast<uint8_t>(Kernel::kBackToFront))
      return absl::InternalError(absl::StrCat("inner node ", index, " stores order ", int(node.order)));
    uint32_t left = index + 1, right = node.offset;
    if (right <= left || right >= bvh.nodes.size())
      return absl::InternalError(absl::StrCat("inner node ", index, " has right child ", right));
    for (uint32_t child : {left, right}) {
      if (!box.Contains(bvh.nodes[child].Box()))
        return absl::InternalError(absl::StrCat("node ", child, " box is not inside its parent ", index));
    }
    stack.push_back({right, level + 1});
    stack.push_back({left, level + 1});
  }
  for (size_t i = 0; i < visited.size(); ++i)
    if (!visited[i]) return absl::InternalError(absl::StrCat("node ", i, " is not reachable"));
  for (size_t t = 0; t < seen.size(); ++t) {
    if (seen[t] == 0) return absl::InternalError(absl::StrCat("triangle ", t, " is in no leaf"));
    if (seen[t] > 1 && !allow_duplicates)
      return absl::InternalError(absl::StrCat("triangle ", t, " is in ", seen[t], " leaves"));
  }
  if (depth != bvh.depth)
    return absl::InternalError(absl::StrCat("recorded depth ", bvh.depth, " but the tree has ", depth));
  return absl::OkStatus();
}

}  // namespace srdh
