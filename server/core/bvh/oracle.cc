#include "core/bvh/oracle.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_reduce.h>
#include <tbb/task_arena.h>

#include "core/bvh/intersect.h"
#include "core/device/embree_device.h"

namespace srdh {
namespace {

struct Outcome {
  bool hit;
  uint64_t steps;  ///< with a hit: fewest steps to find one; without: steps to look everywhere
};

Outcome Solve(const Bvh& bvh, const Scene& scene, const RayPrecomp& r, uint32_t index) {
  const Node& node = bvh.nodes[index];
  float t_entry;
  if (!IntersectBox(node, r, r.tmax, &t_entry)) return {false, 1};
  if (node.IsLeaf()) {
    for (uint32_t i = node.offset; i < node.offset + node.count; ++i) {
      const LeafTriangle& tri = bvh.triangles[i];
      float t, u, v;
      if (IntersectTriangle(tri, r, r.tmax, &t, &u, &v) &&
          (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v)))
        return {true, 1};
    }
    return {false, 1};
  }
  Outcome left = Solve(bvh, scene, r, index + 1);
  Outcome right = Solve(bvh, scene, r, node.offset);
  if (left.hit && right.hit) return {true, 1 + std::min(left.steps, right.steps)};
  if (left.hit) return {true, 1 + left.steps};    // left first; right first would add right.steps
  if (right.hit) return {true, 1 + right.steps};
  return {false, 1 + left.steps + right.steps};
}

}  // namespace

uint64_t OracleSteps(const Bvh& bvh, const Scene& scene, const Ray& ray) {
  return Solve(bvh, scene, RayPrecomp(ray), 0).steps;
}

uint64_t OracleSteps(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, int threads) {
  tbb::task_arena arena(threads > 0 ? threads : tbb::task_arena::automatic);
  return arena.execute([&] {
    return tbb::parallel_reduce(
        tbb::blocked_range<size_t>(0, rays.size(), 1024), uint64_t{0},
        [&](const tbb::blocked_range<size_t>& range, uint64_t sum) {
          FlushToZeroScope flush_to_zero;
          for (size_t i = range.begin(); i < range.end(); ++i) sum += OracleSteps(bvh, scene, rays[i]);
          return sum;
        },
        [](uint64_t a, uint64_t b) { return a + b; });
  });
}

Bvh LargerAreaFirst(const Bvh& bvh) {
  Bvh out = bvh;
  for (size_t i = 0; i < out.nodes.size(); ++i) {
    Node& n = out.nodes[i];
    if (n.IsLeaf()) continue;
    bool left = out.nodes[i + 1].Box().Area() >= out.nodes[n.offset].Box().Area();
    n.order = static_cast<uint8_t>(left ? Kernel::kLeftFirst : Kernel::kRightFirst);
  }
  return out;
}

}  // namespace srdh
