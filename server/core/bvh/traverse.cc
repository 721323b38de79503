#include "core/bvh/traverse.h"

namespace srdh {

std::string_view KernelName(Kernel k) {
  switch (k) {
    case Kernel::kLeftFirst: return "left";
    case Kernel::kRightFirst: return "right";
    case Kernel::kFrontToBack: return "front-to-back";
    case Kernel::kBackToFront: return "back-to-front";
    case Kernel::kRandom: return "random";
    case Kernel::kStored: return "stored";
  }
  return "?";
}

std::optional<Kernel> ParseKernel(std::string_view name) {
  for (Kernel k : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack,
                   Kernel::kBackToFront, Kernel::kRandom, Kernel::kStored})
    if (name == KernelName(k)) return k;
  if (name == "left-first") return Kernel::kLeftFirst;
  if (name == "right-first") return Kernel::kRightFirst;
  return std::nullopt;
}

Hit Intersect(const Bvh& bvh, const Scene& scene, const Ray& ray, TraversalCounters& counters) {
  RayPrecomp r(ray);
  uint32_t stack[kMaxTreeDepth + 2];
  int top = 0;
  stack[top++] = 0;
  Hit best;
  float t_best = ray.tmax;
  TraversalCounters c;
  while (top > 0) {
    uint32_t index = stack[--top];
    const Node& node = bvh.nodes[index];
    ++c.traversal_steps;
    float t_entry;
    if (!IntersectBox(node, r, t_best, &t_entry)) continue;
    if (node.IsLeaf()) {
      ++c.leaves_visited;
      for (uint32_t i = node.offset; i < node.offset + node.count; ++i) {
        const LeafTriangle& tri = bvh.triangles[i];
        ++c.triangles_tested;
        float t, u, v;
        if (IntersectTriangle(tri, r, t_best, &t, &u, &v) &&
            (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v))) {
          t_best = t;
          best = {t, tri.SceneId(), u, v};
        }
      }
      continue;
    }
    bool left_near = r.dir_neg[node.axis] == 0;
    uint32_t left = index + 1, right = node.offset;
    stack[top++] = left_near ? right : left;
    stack[top++] = left_near ? left : right;
  }
  counters += c;
  return best;
}

}  // namespace srdh
