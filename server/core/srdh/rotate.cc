// Tree rotations under the exact cost of training rays (refine.h).
#include <tbb/concurrent_vector.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_invoke.h>
#include <tbb/task_arena.h>

#include <array>
#include <chrono>
#include <vector>

#include "absl/strings/str_cat.h"
#include "core/bvh/kernel.h"
#include "core/bvh/traverse.h"
#include "core/srdh/refine.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

constexpr size_t kParallelRays = 1024;
constexpr int kParallelDepth = 10;
constexpr Kernel kOrders[4] = {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront};

/// A node of the tree being rotated. Leaves keep their range of the input's leaf triangles.
struct TNode {
  Bounds3 box;
  TNode* child[2] = {nullptr, nullptr};
  uint8_t axis = 0, order = 0;
  uint32_t first = 0, count = 0;  ///< leaf: bvh.triangles[first, first + count)
  bool IsLeaf() const { return count != 0; }
};

/// The tree being rotated as the traversal skeleton (TraverseFrom in core/bvh/traverse.h)
/// walks it: a node is a pointer, its children are its own. Two stack entries more than
/// FlatTree's: rotations may deepen a subtree before Export checks the depth.
struct TNodeTree {
  using Ref = const TNode*;
  static constexpr int kStackSize = kMaxTreeDepth + 4;
  const TNode& At(Ref n) const { return *n; }
  static const float* Box(const TNode& n) { return &n.box.min.x; }
  static Ref Left(Ref, const TNode& n) { return n.child[0]; }
  static Ref Right(Ref, const TNode& n) { return n.child[1]; }
};

/// Each node's stored order (StoredKernel, on the rotated nodes).
struct TNodeStoredOrder {
  bool LeftFirst(const TNode& n, const RayPrecomp& r) const { return StoredLeftFirst(static_cast<Kernel>(n.order), n.axis, r); }
};

/// The any-hit leaf action on a rotated leaf: its range of the input's leaf triangles.
struct TNodeLeaf {
  AnyHitLeaf any;
  float TMax() const { return any.TMax(); }
  template <class Visit>
  bool operator()(const TNode& n, const RayPrecomp& r, Visit& visit) const {
    Node flat{};
    flat.offset = n.first;
    flat.count = static_cast<uint16_t>(n.count);
    return any(flat, r, visit);
  }
};

/// What a ray costs in a subtree it is popped at (its box test included), and whether it
/// finds a hit there.
struct Cost {
  uint32_t steps = 0;
  bool found = false;
};

/// The axis on which the children's centres lie farthest apart; the child with the smaller
/// centre on it goes left (as the builders do, so that front-to-back keeps its meaning).
void Arrange(TNode* n) {
  Vec3 a = n->child[0]->box.Center(), b = n->child[1]->box.Center();
  int axis = 0;
  float best = -1;
  for (int k = 0; k < 3; ++k)
    if (std::fabs(a[k] - b[k]) > best) best = std::fabs(a[k] - b[k]), axis = k;
  n->axis = static_cast<uint8_t>(axis);
  if (b[axis] < a[axis]) std::swap(n->child[0], n->child[1]);
}

Bounds3 Union(const Bounds3& a, const Bounds3& b) {
  Bounds3 u = a;
  u.Extend(b);
  return u;
}

class Rotator {
 public:
  Rotator(const Bvh& bvh, const Scene& scene, std::span<const Ray> rays, const RotateOptions& o)
      : bvh_(bvh), scene_(scene), o_(o), start_(std::chrono::steady_clock::now()) {
    for (const Ray& r : rays) pre_.emplace_back(r);
    root_ = Import();
  }

  bool OutOfTime() const {
    if (o_.cancel && o_.cancel->load(std::memory_order_relaxed)) return true;
    return o_.time_budget_ms > 0 && MsSince(start_) > o_.time_budget_ms;
  }

  uint64_t Pass() {
    rotations_ = 0;
    std::vector<uint32_t> all(pre_.size());
    for (uint32_t i = 0; i < all.size(); ++i) all[i] = i;
    Visit(root_, std::move(all), 0);
    return rotations_;
  }

  /// Depth-first flat layout, leaves' triangles copied in their new order.
  absl::StatusOr<Bvh> Export() const {
    Bvh out;
    out.nodes.reserve(bvh_.nodes.size());
    out.triangles.reserve(bvh_.triangles.size());
    int depth = 0;
    // Not the traversal skeleton: no ray, every node visited once, writing the flat layout.
    struct Item { const TNode* n; int depth; int64_t parent; };
    std::vector<Item> stack = {{root_, 1, -1}};
    while (!stack.empty()) {
      Item it = stack.back();
      stack.pop_back();
      if (it.depth > kMaxTreeDepth) return absl::ResourceExhaustedError("rotations made the tree deeper than the traversal allows");
      depth = std::max(depth, it.depth);
      uint32_t index = static_cast<uint32_t>(out.nodes.size());
      if (it.parent >= 0) out.nodes[it.parent].offset = index;  // a right child: its parent points here
      Node node{};
      node.SetBox(it.n->box);
      if (it.n->IsLeaf()) {
        node.offset = static_cast<uint32_t>(out.triangles.size());
        node.count = static_cast<uint16_t>(it.n->count);
        out.triangles.insert(out.triangles.end(), bvh_.triangles.begin() + it.n->first,
                             bvh_.triangles.begin() + it.n->first + it.n->count);
      } else {
        node.axis = it.n->axis;
        node.order = it.n->order;
        stack.push_back({it.n->child[1], it.depth + 1, index});
        stack.push_back({it.n->child[0], it.depth + 1, -1});
      }
      out.nodes.push_back(node);
    }
    out.depth = depth;
    return out;
  }

 private:
  /// The rotations' new nodes: the pool's elements never move, and growing it is safe from
  /// the passes' concurrent tasks.
  TNode* New() { return &*nodes_.grow_by(1); }

  /// The whole input as TNodes, in one array that never grows: TNode i is flat node i.
  TNode* Import() {
    const size_t n = bvh_.nodes.size();
    imported_.resize(n);
    TNode* base = imported_.data();
    for (size_t i = 0; i < n; ++i) {
      const Node& f = bvh_.nodes[i];
      TNode& t = base[i];
      t.box = f.Box();
      if (f.IsLeaf()) {
        t.first = f.offset;
        t.count = f.count;
        continue;
      }
      t.axis = f.axis;
      t.order = f.order;
      t.child[0] = base + i + 1;
      t.child[1] = base + f.offset;
    }
    return base;
  }

  bool LeftFirst(Kernel k, int axis, const RayPrecomp& r) const { return StoredLeftFirst(k, axis, r); }

  /// The any-hit traversal of the subtree at `start` under its stored orders.
  Cost Measure(const TNode* start, const RayPrecomp& r) const {
    TNodeLeaf leaf{AnyHitLeaf{bvh_, scene_, r.tmax}};
    TNodeStoredOrder stored;
    StepCountVisit steps;
    Cost c;
    c.found = TraverseFrom(TNodeTree{}, start, r, stored, leaf, steps);
    c.steps = steps.steps;
    return c;
  }

  /// One candidate shape at a node: its two children, each either an existing subtree
  /// (`part` index into the node's parts) or the new inner node over two parts.
  struct Shape {
    int a = -1, b = -1;   ///< parts under the node directly (b = -1: the new node is there)
    int p = -1, q = -1;   ///< parts under the new inner node (when there is one)
  };

  void Visit(TNode* n, std::vector<uint32_t> rays, int depth) {
    if (n->IsLeaf() || rays.empty() || OutOfTime()) return;
    std::vector<uint32_t> inside;
    for (uint32_t r : rays) {
      float t;
      if (IntersectBox(&n->box.min.x, pre_[r], pre_[r].tmax, &t)) inside.push_back(r);
    }
    std::vector<uint32_t>().swap(rays);
    // The parts: children, and grandchildren of an inner child. Part 0 = child 0, 1 = child 1,
    // 2, 3 = child 0's children, 4, 5 = child 1's children.
    TNode* parts[6] = {n->child[0], n->child[1], nullptr, nullptr, nullptr, nullptr};
    if (!n->child[0]->IsLeaf()) parts[2] = n->child[0]->child[0], parts[3] = n->child[0]->child[1];
    if (!n->child[1]->IsLeaf()) parts[4] = n->child[1]->child[0], parts[5] = n->child[1]->child[1];
    bool any_rotation = parts[2] || parts[4];
    // Whether each ray finds a hit in each child of the node's final shape, when TryRotations
    // measured it already (else measured here).
    std::vector<std::array<uint8_t, 2>> found;
    if (any_rotation && inside.size() >= static_cast<size_t>(std::max(1, o_.min_rays))) TryRotations(n, parts, inside, &found);
    // Route the rays to the children under the node's (possibly new) shape and order.
    std::vector<uint32_t> to[2];
    for (size_t k = 0; k < inside.size(); ++k) {
      const uint32_t r = inside[k];
      bool lf = LeftFirst(static_cast<Kernel>(n->order), n->axis, pre_[r]);
      int first = lf ? 0 : 1;
      to[first].push_back(r);
      bool hit = found.empty() ? Measure(n->child[first], pre_[r]).found : found[k][first] != 0;
      if (!hit) to[1 - first].push_back(r);
    }
    // Disjoint subtrees: the top levels in parallel, whatever their ray counts.
    if (depth < kParallelDepth)
      tbb::parallel_invoke([&] { Visit(n->child[0], std::move(to[0]), depth + 1); },
                           [&] { Visit(n->child[1], std::move(to[1]), depth + 1); });
    else
      Visit(n->child[0], std::move(to[0]), depth + 1), Visit(n->child[1], std::move(to[1]), depth + 1);
  }

  /// Cost and hit in an inner node whose two children cost `a` and `b` (the traversal's own
  /// count: one step for the node, its box, then its children in its stored order).
  Cost Combine(const TNode* node, const Cost& a, const Cost& b, const RayPrecomp& r) const {
    Cost out;
    out.steps = 1;
    float t;
    if (!IntersectBox(&node->box.min.x, r, r.tmax, &t)) return out;
    bool lf = LeftFirst(static_cast<Kernel>(node->order), node->axis, r);
    const Cost& f = lf ? a : b;
    const Cost& s = lf ? b : a;
    out.steps += f.steps + (f.found ? 0 : s.steps);
    out.found = f.found || s.found;
    return out;
  }

  /// Kensler's four rotations: the node keeps part `direct` and a new inner node over parts
  /// `p` and `q`.
  struct Candidate {
    int direct, p, q;
  };
  /// The cheapest rotation found so far, and the arrangement Export will see for it.
  struct Rotation {
    uint64_t cost = 0;
    int candidate = -1;  ///< none: the current shape stays
    Kernel outer = Kernel::kLeftFirst, inner = Kernel::kLeftFirst;
    bool new_left = false, inner_swap = false;
    int outer_axis = 0, inner_axis = 0;
  };
  using PartCosts = std::vector<std::array<Cost, 6>>;

  /// Each ray's cost and hit in every part, measured once; an inner child's from its two
  /// children's (what its own traversal would count), not traversed again.
  PartCosts MeasureParts(TNode* const parts[6], const std::vector<uint32_t>& inside) {
    PartCosts cost(inside.size());
    auto measure = [&](size_t k) {
      const RayPrecomp& r = pre_[inside[k]];
      for (int p = 2; p < 6; ++p)
        if (parts[p]) cost[k][p] = Measure(parts[p], r);
      for (int c = 0; c < 2; ++c)
        cost[k][c] = parts[2 + 2 * c] ? Combine(parts[c], cost[k][2 + 2 * c], cost[k][3 + 2 * c], r) : Measure(parts[c], r);
    };
    if (inside.size() >= kParallelRays) tbb::parallel_for(size_t{0}, inside.size(), measure);
    else for (size_t k = 0; k < inside.size(); ++k) measure(k);
    return cost;
  }

  /// The current shape's cost under the current order: the bar a rotation must beat.
  uint64_t CurrentCost(const TNode* n, const PartCosts& cost, const std::vector<uint32_t>& inside) const {
    uint64_t current = 0;
    for (size_t k = 0; k < inside.size(); ++k) {
      bool lf = LeftFirst(static_cast<Kernel>(n->order), n->axis, pre_[inside[k]]);
      const Cost& f = cost[k][lf ? 0 : 1];
      current += f.steps + (f.found ? 0 : cost[k][lf ? 1 : 0].steps);
    }
    return current;
  }

  /// Candidate `ci` under every pair of orders (outer, inner); `best` takes the cheapest that
  /// beats it.
  void TryCandidate(const TNode* n, TNode* const parts[6], const Candidate& c, int ci, const PartCosts& cost,
                    const std::vector<uint32_t>& inside, Rotation* best) const {
    const size_t m = inside.size();
    Bounds3 inner_box = Union(parts[c.p]->box, parts[c.q]->box);
    // Arrangement of the new inner node and of the node, as Export will see them.
    TNode inner_probe;
    inner_probe.box = inner_box;
    inner_probe.child[0] = parts[c.p];
    inner_probe.child[1] = parts[c.q];
    Arrange(&inner_probe);
    bool inner_swap = inner_probe.child[0] != parts[c.p];
    int ip = inner_swap ? c.q : c.p, iq = inner_swap ? c.p : c.q;  // left, right of the new node
    TNode outer_probe;
    outer_probe.box = n->box;
    outer_probe.child[0] = parts[c.direct];
    outer_probe.child[1] = &inner_probe;
    Arrange(&outer_probe);
    bool new_left = outer_probe.child[0] == &inner_probe;
    // Per ray: whether it enters the new node's box.
    std::vector<uint8_t> enters(m);
    for (size_t k = 0; k < m; ++k) {
      float t;
      enters[k] = IntersectBox(&inner_box.min.x, pre_[inside[k]], pre_[inside[k]].tmax, &t);
    }
    for (Kernel inner_order : kOrders) {
      // Cost and hit of the new node per ray.
      std::vector<Cost> in(m);
      for (size_t k = 0; k < m; ++k) {
        in[k].steps = 1;
        if (!enters[k]) continue;
        bool lf = LeftFirst(inner_order, inner_probe.axis, pre_[inside[k]]);
        const Cost& f = cost[k][lf ? ip : iq];
        const Cost& s = cost[k][lf ? iq : ip];
        in[k].steps += f.steps + (f.found ? 0 : s.steps);
        in[k].found = f.found || s.found;
      }
      for (Kernel outer_order : kOrders) {
        uint64_t total = 0;
        for (size_t k = 0; k < m && total < best->cost; ++k) {
          bool new_first = LeftFirst(outer_order, outer_probe.axis, pre_[inside[k]]) == new_left;
          const Cost& d = cost[k][c.direct];
          if (new_first) total += in[k].steps + (in[k].found ? 0 : d.steps);
          else total += d.steps + (d.found ? 0 : in[k].steps);
        }
        if (total < best->cost)
          *best = {total, ci, outer_order, inner_order, new_left, inner_swap, outer_probe.axis, inner_probe.axis};
      }
    }
  }

  /// Rebuilds `n` as rotation `r` and writes, per ray, whether each of its children finds a hit.
  void ApplyRotation(TNode* n, TNode* const parts[6], const Candidate& c, const Rotation& r, const PartCosts& cost,
                     const std::vector<uint32_t>& inside, std::vector<std::array<uint8_t, 2>>* found) {
    TNode* inner = New();
    inner->box = Union(parts[c.p]->box, parts[c.q]->box);
    inner->child[0] = parts[r.inner_swap ? c.q : c.p];
    inner->child[1] = parts[r.inner_swap ? c.p : c.q];
    inner->axis = static_cast<uint8_t>(r.inner_axis);
    inner->order = static_cast<uint8_t>(r.inner);
    n->child[r.new_left ? 0 : 1] = inner;
    n->child[r.new_left ? 1 : 0] = parts[c.direct];
    n->axis = static_cast<uint8_t>(r.outer_axis);
    n->order = static_cast<uint8_t>(r.outer);
    for (size_t k = 0; k < inside.size(); ++k) {
      float t;
      const bool enters = IntersectBox(&inner->box.min.x, pre_[inside[k]], pre_[inside[k]].tmax, &t);
      const uint8_t in_new = enters && (cost[k][c.p].found || cost[k][c.q].found), in_direct = cost[k][c.direct].found;
      (*found)[k] = r.new_left ? std::array<uint8_t, 2>{in_new, in_direct} : std::array<uint8_t, 2>{in_direct, in_new};
    }
    ++rotations_;
  }

  void TryRotations(TNode* n, TNode* const parts[6], const std::vector<uint32_t>& inside, std::vector<std::array<uint8_t, 2>>* found) {
    const PartCosts cost = MeasureParts(parts, inside);
    std::vector<Candidate> candidates;
    if (parts[4]) candidates.push_back({4, 0, 5}), candidates.push_back({5, 0, 4});  // child 0 swapped into child 1
    if (parts[2]) candidates.push_back({2, 1, 3}), candidates.push_back({3, 1, 2});  // child 1 swapped into child 0
    Rotation best;
    best.cost = CurrentCost(n, cost, inside);
    for (size_t ci = 0; ci < candidates.size(); ++ci) TryCandidate(n, parts, candidates[ci], static_cast<int>(ci), cost, inside, &best);
    found->resize(inside.size());
    if (best.candidate < 0) {
      for (size_t k = 0; k < inside.size(); ++k) (*found)[k] = {cost[k][0].found, cost[k][1].found};
      return;
    }
    ApplyRotation(n, parts, candidates[best.candidate], best, cost, inside, found);
  }

  const Bvh& bvh_;
  const Scene& scene_;
  const RotateOptions o_;
  std::chrono::steady_clock::time_point start_;
  std::vector<RayPrecomp> pre_;
  std::vector<TNode> imported_;         // the input, node for node
  tbb::concurrent_vector<TNode> nodes_;  // nodes the rotations made
  TNode* root_ = nullptr;
  std::atomic<uint64_t> rotations_{0};
};

}  // namespace

absl::StatusOr<RefineStats> RotateByExactCost(Bvh& bvh, const Scene& scene, std::span<const Ray> rays, const RotateOptions& options) {
  if (bvh.nodes.empty()) return absl::InvalidArgumentError("cannot rotate an empty tree");
  auto start = std::chrono::steady_clock::now();
  RefineStats stats;
  absl::Status status;
  tbb::task_arena arena(options.threads > 0 ? options.threads : tbb::task_arena::automatic);
  arena.execute([&] {
    stats.steps_before = StoredSteps(bvh, scene, rays);
    stats.steps_after = stats.steps_before;
    Rotator rotator(bvh, scene, rays, options);
    for (int p = 0; p < options.max_passes && !rotator.OutOfTime(); ++p) {
      uint64_t changed = rotator.Pass();
      ++stats.passes;
      stats.nodes_changed += changed;
      if (changed == 0) break;
    }
    if (stats.nodes_changed == 0) return;
    absl::StatusOr<Bvh> out = rotator.Export();
    if (!out.ok()) return;  // too deep: keep the input
    uint64_t after = StoredSteps(*out, scene, rays);
    if (after < stats.steps_before) {
      bvh = std::move(*out);
      stats.steps_after = after;
    } else {
      stats.nodes_changed = 0;
    }
  });
  if (options.cancel && options.cancel->load()) return absl::CancelledError("rotation cancelled");
  stats.ms = MsSince(start);
  return stats;
}

}  // namespace srdh
