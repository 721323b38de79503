// Any-hit and closest-hit traversal of a flattened BVH.
#pragma once

#include <cstdint>

#include "core/bvh/bvh.h"
#include "core/bvh/intersect.h"
#include "core/bvh/kernel.h"
#include "core/scene/scene.h"

namespace srdh {

/// Exact work counters. `traversal_steps` counts node boxes tested, the paper's measure.
struct TraversalCounters {
  uint64_t traversal_steps = 0;
  uint64_t leaves_visited = 0;
  uint64_t triangles_tested = 0;

  TraversalCounters& operator+=(const TraversalCounters& o) {
    traversal_steps += o.traversal_steps;
    leaves_visited += o.leaves_visited;
    triangles_tested += o.triangles_tested;
    return *this;
  }
};

/// Deepest tree any traversal accepts; builders keep trees within it.
inline constexpr int kMaxTreeDepth = 120;

/// What a traversal reports as it goes: the counted variants count, the leaf-order check
/// records, the fast paths pass NoTraversalVisit and carry no counter.
struct NoTraversalVisit {
  void Step() {}
  void Leaf(const Node&) {}
  void Triangle() {}
};

struct CountingVisit {
  TraversalCounters c;
  void Step() { ++c.traversal_steps; }
  void Leaf(const Node&) { ++c.leaves_visited; }
  void Triangle() { ++c.triangles_tested; }
};

/// Counts traversal steps and nothing else: the builders' exact cost of a subtree.
struct StepCountVisit {
  uint32_t steps = 0;
  void Step() { ++steps; }
  template <class NodeT>
  void Leaf(const NodeT&) {}
  void Triangle() {}
};

/// The flat nodes of a Bvh as the skeleton walks them: a node is an index, its left child
/// follows it, its right child is at `offset`.
struct FlatTree {
  using Ref = uint32_t;
  static constexpr int kStackSize = kMaxTreeDepth + 2;
  const Node* nodes;
  const Node& At(Ref index) const { return nodes[index]; }
  static const float* Box(const Node& n) { return n.bounds; }
  static Ref Left(Ref index, const Node&) { return index + 1; }
  static Ref Right(Ref, const Node& n) { return n.offset; }
};

/// The binary traversal skeleton, which every binary traversal uses: a stack loop over a
/// tree's nodes from `start`, parameterised by
///  - the tree (FlatTree; a builder's own nodes bring their own: Ref, kStackSize, At, Box,
///    Left, Right, and nodes with IsLeaf()),
///  - the child-order policy (`kernel.LeftFirst(node, ray)`),
///  - the leaf action (`leaf(node, ray, visit)` tests the leaf's triangles and returns true
///    to stop; `leaf.TMax()` is the far end boxes are tested against, which a closest-hit
///    action shrinks),
///  - the visitor (counters, the leaf-order record, or nothing).
/// A node's box is tested when it is popped, and the second child is reached only after the
/// first child's subtree, so the step count follows the SRDH cost model exactly. Always
/// inlined: each caller gets the loop compiled for its own tree, kernel, leaf action and
/// visitor, with no call per node.
template <class Tree, class KernelT, class LeafAction, class Visit>
[[gnu::always_inline]] inline bool TraverseFrom(const Tree& tree, typename Tree::Ref start, const RayPrecomp& r, KernelT& kernel, LeafAction& leaf,
                  Visit& visit) {
  typename Tree::Ref stack[Tree::kStackSize];
  int top = 0;
  stack[top++] = start;
  while (top > 0) {
    const typename Tree::Ref ref = stack[--top];
    const auto& node = tree.At(ref);
    visit.Step();
    float t_entry;
    if (!IntersectBox(Tree::Box(node), r, leaf.TMax(), &t_entry)) continue;
    if (node.IsLeaf()) {
      visit.Leaf(node);
      if (leaf(node, r, visit)) return true;
      continue;
    }
    bool left_first = kernel.LeftFirst(node, r);
    const typename Tree::Ref left = Tree::Left(ref, node), right = Tree::Right(ref, node);
    stack[top++] = left_first ? right : left;
    stack[top++] = left_first ? left : right;
  }
  return false;
}

/// The skeleton over a whole flat tree, from the root.
template <class KernelT, class LeafAction, class Visit>
bool Traverse(const Bvh& bvh, const RayPrecomp& r, KernelT& kernel, LeafAction& leaf, Visit& visit) {
  return TraverseFrom(FlatTree{bvh.nodes.data()}, 0, r, kernel, leaf, visit);
}

/// Leaf action of the any-hit traversal: stop at the first triangle the alpha mask keeps.
struct AnyHitLeaf {
  const Bvh& bvh;
  const Scene& scene;
  float t_max;
  float TMax() const { return t_max; }
  template <class Visit>
  bool operator()(const Node& node, const RayPrecomp& r, Visit& visit) const {
    const LeafTriangle* tri = bvh.triangles.data() + node.offset;
    for (uint32_t i = 0; i < node.count; ++i) {
      visit.Triangle();
      float t, u, v;
      if (IntersectTriangle(tri[i], r, t_max, &t, &u, &v) &&
          (!tri[i].AlphaTested() || scene.AlphaPasses(tri[i].SceneId(), u, v)))
        return true;
    }
    return false;
  }
};

/// Leaf action of the any-hit traversal at Precision::kRobust: the watertight test on the
/// leaf's vertices (the scene's own floats, shared exactly by neighbouring triangles).
struct AnyHitLeafRobust {
  const Bvh& bvh;
  const Scene& scene;
  WatertightRay w;
  float TMax() const { return w.tmax; }
  template <class Visit>
  bool operator()(const Node& node, const RayPrecomp&, Visit& visit) const {
    const LeafTriangle* tri = bvh.triangles.data() + node.offset;
    for (uint32_t i = 0; i < node.count; ++i) {
      visit.Triangle();
      float t, u, v;
      if (IntersectTriangleWatertight(w, tri[i].v0, tri[i].v1, tri[i].v2, w.tmax, &t, &u, &v) &&
          (!tri[i].AlphaTested() || scene.AlphaPasses(tri[i].SceneId(), u, v)))
        return true;
    }
    return false;
  }
};

/// Leaf action of the all-hits traversal: every hit the alpha mask keeps, no early exit.
template <class Fn>
struct AllHitsLeaf {
  const Bvh& bvh;
  const Scene& scene;
  Fn& fn;
  float t_max;
  float TMax() const { return t_max; }
  template <class Visit>
  bool operator()(const Node& node, const RayPrecomp& r, Visit&) const {
    for (uint32_t i = node.offset; i < node.offset + node.count; ++i) {
      const LeafTriangle& tri = bvh.triangles[i];
      float t, u, v;
      if (IntersectTriangle(tri, r, t_max, &t, &u, &v) && (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v)))
        fn(tri.SceneId());
    }
    return false;
  }
};

/// Leaf action of the closest-hit traversal: keep the nearest hit, and test later boxes
/// against it. Ties take the later triangle in leaf order.
struct ClosestHitLeaf {
  const Bvh& bvh;
  const Scene& scene;
  float t_best;
  Hit best;
  float TMax() const { return t_best; }
  template <class Visit>
  bool operator()(const Node& node, const RayPrecomp& r, Visit& visit) {
    for (uint32_t i = node.offset; i < node.offset + node.count; ++i) {
      const LeafTriangle& tri = bvh.triangles[i];
      visit.Triangle();
      float t, u, v;
      if (IntersectTriangle(tri, r, t_best, &t, &u, &v) && (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v))) {
        t_best = t;
        best = {t, tri.SceneId(), u, v};
      }
    }
    return false;
  }
};

/// Whether the ray hits any triangle in [tmin, tmax] that its alpha mask does not cut away:
/// the paper's generalized kernel traversal.
template <class KernelT, class Visit>
bool OccludedVisit(const Bvh& bvh, const Scene& scene, const Ray& ray, KernelT& kernel, Visit& visit) {
  RayPrecomp r(ray);
  AnyHitLeaf leaf{bvh, scene, r.tmax};
  return Traverse(bvh, r, kernel, leaf, visit);
}

/// The counted any-hit traversal (the paper's step count).
template <class KernelT>
bool Occluded(const Bvh& bvh, const Scene& scene, const Ray& ray, KernelT& kernel,
              TraversalCounters& counters) {
  CountingVisit visit;
  bool hit = OccludedVisit(bvh, scene, ray, kernel, visit);
  counters += visit.c;
  return hit;
}

/// The same at Precision::kRobust: the same boxes and order, the watertight triangle test.
template <class KernelT>
bool OccludedRobust(const Bvh& bvh, const Scene& scene, const Ray& ray, KernelT& kernel, TraversalCounters& counters) {
  RayPrecomp r(ray);
  AnyHitLeafRobust leaf{bvh, scene, WatertightRay(ray)};
  CountingVisit visit;
  bool hit = Traverse(bvh, r, kernel, leaf, visit);
  counters += visit.c;
  return hit;
}

/// Calls fn(scene triangle id) for every hit in [tmin, tmax] that the alpha mask keeps:
/// the all-hits traversal (no early exit, no order). With spatial splits a triangle may be
/// reported more than once.
template <class Fn>
void ForEachHit(const Bvh& bvh, const Scene& scene, const Ray& ray, Fn&& fn) {
  RayPrecomp r(ray);
  AllHitsLeaf<Fn> leaf{bvh, scene, fn, r.tmax};
  LeftFirstKernel kernel;
  NoTraversalVisit none;
  Traverse(bvh, r, kernel, leaf, none);
}

/// The nearest hit in [tmin, tmax], alpha honoured; front-to-back, and a popped node whose
/// entry is beyond the nearest hit so far is skipped after its box test.
Hit Intersect(const Bvh& bvh, const Scene& scene, const Ray& ray, TraversalCounters& counters);

}  // namespace srdh
