#include <algorithm>
#include <chrono>
#include <thread>
#include <unordered_map>
#include <limits>

#include "absl/strings/str_cat.h"
#include "core/bvh/intersect.h"
#include "core/bvh/kernel.h"
#include "core/bvh/traverse.h"
#include "core/bvh/wide.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

/// What the binary traversal under `kernel` decides at `node` for rays of `octant`.
bool LeftFirstFor(Kernel kernel, const Node& node, uint32_t octant) {
  Kernel k = kernel == Kernel::kStored ? static_cast<Kernel>(node.order) : kernel;
  bool neg = OctantNegative(octant, node.axis);
  switch (k) {
    case Kernel::kRightFirst: return false;
    case Kernel::kFrontToBack: return !neg;
    case Kernel::kBackToFront: return neg;
    default: return true;
  }
}

template <int W>
class Collapser {
  using Order = WideOrder<W>;

 public:
  /// `open`: the binary nodes each treelet opens (open[b] set: b's children go into the wide
  /// node instead of b; GreedyTreelets or ChooseTreelets).
  Collapser(const Bvh& bvh, Kernel kernel, WideBvh<W>& out, const std::vector<uint8_t>& open)
      : bvh_(bvh), kernel_(kernel), out_(out), open_(open) {}

  /// Fills nodes[index] from the treelet rooted at binary node `bin`. A node's inner
  /// children are allocated next to each other, so that the siblings a ray goes on to share
  /// pages and cache-line prefetches.
  absl::Status Emit(uint32_t bin, uint32_t index, int depth) {
    if (depth > kMaxTreeDepth) return absl::ResourceExhaustedError(absl::StrCat("wide tree deeper than ", kMaxTreeDepth));
    out_.depth = std::max(out_.depth, depth);
    uint32_t children[W];
    int count = 0;
    const Node& root = bvh_.nodes[bin];
    if (root.IsLeaf()) {
      children[count++] = bin;
    } else {
      children[count++] = bin + 1;
      children[count++] = root.offset;
      for (int i = 0; i < count;) {  // the treelet, children in binary order
        uint32_t b = children[i];
        if (bvh_.nodes[b].IsLeaf() || !open_[b] || count == W) {
          ++i;
          continue;
        }
        for (int j = count; j > i + 1; --j) children[j] = children[j - 1];
        children[i] = b + 1;
        children[i + 1] = bvh_.nodes[b].offset;
        ++count;
      }
    }
    WideNode<W> node{};
    for (int row = 0; row < 3; ++row)
      for (int s = 0; s < W; ++s) {
        node.bounds[row][s] = std::numeric_limits<float>::infinity();
        node.bounds[row + 3][s] = -std::numeric_limits<float>::infinity();
      }
    for (int s = 0; s < W; ++s) node.child[s] = kWideEmpty;
    node.count = static_cast<uint8_t>(count);
    // Orders per octant, from the binary decisions inside the treelet.
    uint32_t orders[8] = {};
    if (!root.IsLeaf()) Sequence(bin, children, count, orders);
    // Positions past the children name the empty slots, so that a traversal may read all W.
    for (uint32_t oct = 0; oct < 8; ++oct)
      for (int k = count; k < W; ++k) orders[oct] |= Order::AtPosition(static_cast<uint32_t>(k), k);
    bool same = true;
    for (uint32_t oct = 0; oct < 8; ++oct) {
      same = same && orders[oct] == orders[0];
      Order::Write(node.orders, oct, orders[oct]);
    }
    if (!same) {
      node.flags |= WideNode<W>::kPerOctant;
      ++out_.per_octant_nodes;
    }
    // Children: boxes as the binary tree has them; leaves to packs; inner ones next.
    uint32_t inner = 0;
    for (int s = 0; s < count; ++s) inner += !bvh_.nodes[children[s]].IsLeaf();
    uint32_t next = static_cast<uint32_t>(out_.nodes.size());
    out_.nodes.resize(next + inner);
    uint32_t kids[W];
    for (int s = 0; s < count; ++s) kids[s] = children[s];
    for (int s = 0; s < count; ++s) {
      const Node& c = bvh_.nodes[kids[s]];
      for (int a = 0; a < 6; ++a) node.bounds[a][s] = c.bounds[a];
      if (c.IsLeaf()) {
        absl::StatusOr<uint32_t> ref = EmitLeaf(c);
        if (!ref.ok()) return ref.status();
        node.child[s] = *ref;
      } else {
        node.child[s] = next++;
      }
    }
    out_.nodes[index] = node;
    for (int s = 0; s < count; ++s)
      if (!IsWideLeaf(node.child[s]))
        if (absl::Status st = Emit(kids[s], node.child[s], depth + 1); !st.ok()) return st;
    return absl::OkStatus();
  }

 private:
  /// The treelet children reached from `b` in the binary traversal's order, for every
  /// octant at once: word[octant] holds their slots in that order; returns how many.
  int Sequence(uint32_t b, const uint32_t* children, int count, uint32_t word[8]) const {
    for (int s = 0; s < count; ++s)
      if (children[s] == b) {
        for (int o = 0; o < 8; ++o) word[o] = static_cast<uint32_t>(s);
        return 1;
      }
    const Node& n = bvh_.nodes[b];
    uint32_t left[8], right[8];
    const int nl = Sequence(b + 1, children, count, left), nr = Sequence(n.offset, children, count, right);
    for (uint32_t o = 0; o < 8; ++o)
      word[o] = LeftFirstFor(kernel_, n, o) ? left[o] | Order::AtPosition(right[o], nl) : right[o] | Order::AtPosition(left[o], nr);
    return nl + nr;
  }

  absl::StatusOr<uint32_t> EmitLeaf(const Node& leaf) {
    uint32_t first = static_cast<uint32_t>(out_.packs.size());
    uint32_t packs = (leaf.count + 3) / 4;
    if (packs > kWideMaxPacks)
      return absl::ResourceExhaustedError(absl::StrCat("a leaf of ", leaf.count, " triangles is more than the wide layout's ", 4 * kWideMaxPacks));
    if (first + packs > kWideMaxFirstPack)
      return absl::ResourceExhaustedError("too many triangles for the wide layout (16M packs of 4)");
    for (uint32_t p = 0; p < packs; ++p) {
      TrianglePack pack{};
      for (int lane = 0; lane < 4; ++lane) {
        uint32_t i = 4 * p + lane;
        if (i >= leaf.count) {
          pack.id[lane] = kWideEmpty;  // zero edges: degenerate, never hit
          continue;
        }
        const LeafTriangle& t = bvh_.triangles[leaf.offset + i];
        for (int a = 0; a < 3; ++a) {
          pack.v0[a][lane] = t.v0[a];
          pack.v1[a][lane] = t.v1[a];
          pack.v2[a][lane] = t.v2[a];
        }
        pack.id[lane] = t.id;
      }
      out_.packs.push_back(pack);
    }
    ++out_.leaves;
    out_.triangles += leaf.count;
    return WideLeafRef(first, packs);
  }

  const Bvh& bvh_;
  Kernel kernel_;
  WideBvh<W>& out_;
  const std::vector<uint8_t>& open_;
};


uint32_t OctantOf(const RayPrecomp& r) { return DirectionOctant(r.dir_neg[0], r.dir_neg[1], r.dir_neg[2]); }

/// Whether a leaf (its child reference) stops the ray; every real triangle of its packs
/// counted into `tested`, as the counted kernel counts them.
bool LeafStops(const TrianglePack* packs, uint32_t ref, const Scene& scene, const RayPrecomp& r, uint64_t* tested) {
  bool stops = false;
  const TrianglePack* p = packs + LeafFirstPack(ref);
  for (uint32_t k = 0, n = LeafPackCount(ref); k < n; ++k)
    for (int lane = 0; lane < 4; ++lane) {
      const uint32_t id = p[k].id[lane];
      if (id == kWideEmpty) continue;
      ++*tested;
      if (stops) continue;
      LeafTriangle tri{{p[k].v0[0][lane], p[k].v0[1][lane], p[k].v0[2][lane]},
                       {p[k].v1[0][lane], p[k].v1[1][lane], p[k].v1[2][lane]},
                       {p[k].v2[0][lane], p[k].v2[1][lane], p[k].v2[2][lane]}, id};
      float t, u, v;
      stops = IntersectTriangle(tri, r, r.tmax, &t, &u, &v) && (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v));
    }
  return stops;
}

/// One ray's any-hit walk from `start` (a node or leaf reference) in the kernels' order, its
/// work added to `c`: true when a leaf stops it.
template <int W>
bool WalkWide(const WideBvh<W>& wide, const Scene& scene, const RayPrecomp& r, uint32_t start, WideCounters& c,
              std::vector<uint32_t>& stack) {
  const uint32_t octant = OctantOf(r);
  stack.assign(1, start);
  while (!stack.empty()) {
    const uint32_t ref = stack.back();
    stack.pop_back();
    if (IsWideLeaf(ref)) {
      ++c.leaves_visited;
      if (LeafStops(wide.packs.data(), ref, scene, r, &c.triangles_tested)) return true;
      continue;
    }
    const WideNode<W>& n = wide.nodes[ref];
    ++c.nodes_visited;
    c.boxes_tested += n.count;
    const uint32_t order = WideOrder<W>::Read(n.orders, octant);
    uint32_t slots[W];
    int hits = 0;
    for (int k = 0; k < W; ++k) {
      const uint32_t slot = WideOrder<W>::Slot(order, k);
      if (slot >= n.count) continue;
      float box[6], entry;
      for (int b = 0; b < 6; ++b) box[b] = n.bounds[b][slot];
      if (IntersectBox(box, r, r.tmax, &entry)) slots[hits++] = slot;
    }
    for (int k = hits - 1; k >= 0; --k) stack.push_back(n.child[slots[k]]);
  }
  return false;
}

/// How many of `rays` reach each binary node (its box hit and popped before a leaf stops
/// the ray) in the binary traversal under `kernel`: the wide traversal, whose orders keep the
/// binary ones, visits a wide node exactly when the binary traversal reaches its root.
std::vector<uint32_t> BinaryReach(const Bvh& bvh, Kernel kernel, const Scene& scene, std::span<const Ray> rays) {
  std::vector<uint32_t> n(bvh.nodes.size(), 0), stack;
  for (const Ray& ray : rays) {
    const RayPrecomp r(ray);
    const uint32_t octant = OctantOf(r);
    float t;
    if (!IntersectBox(bvh.nodes[0], r, r.tmax, &t)) continue;
    stack.assign(1, 0);
    bool stop = false;
    while (!stack.empty() && !stop) {
      const uint32_t b = stack.back();
      stack.pop_back();
      ++n[b];
      const Node& node = bvh.nodes[b];
      if (node.IsLeaf()) {
        for (uint32_t i = 0; i < node.count && !stop; ++i) {
          const LeafTriangle& tri = bvh.triangles[node.offset + i];
          float u, v;
          stop = IntersectTriangle(tri, r, r.tmax, &t, &u, &v) && (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v));
        }
        continue;
      }
      const bool lf = LeftFirstFor(kernel, node, octant);
      const uint32_t first = lf ? b + 1 : node.offset, second = lf ? node.offset : b + 1;
      if (IntersectBox(bvh.nodes[second], r, r.tmax, &t)) stack.push_back(second);
      if (IntersectBox(bvh.nodes[first], r, r.tmax, &t)) stack.push_back(first);
    }
  }
  return n;
}

/// The treelets that minimise the expected wide nodes visited: at each binary node the
/// expected rays reaching it (the training counts, blended top-down with area shares where
/// few rays reach), then an exact programme over (node, child slots left). Returns open[b].
template <int W>
std::vector<uint8_t> ChooseTreelets(const Bvh& bvh, const std::vector<float>& areas, const std::vector<uint32_t>& reach, float prior_rays) {
  const size_t nodes = bvh.nodes.size();
  const double rays = std::max<uint32_t>(1, reach[0]);
  const double root_area = std::max(1e-30f, areas[0]);
  std::vector<float> cost(nodes);
  std::vector<double> reach_share(nodes);  // the expected share of the rays that reach each node
  reach_share[0] = 1;
  for (size_t b = 0; b < nodes; ++b) {
    const Node& node = bvh.nodes[b];
    const double area = areas[b];
    cost[b] = static_cast<float>(rays * reach_share[b] + 1e-3 * rays * area / root_area);  // the area term breaks ties
    if (node.IsLeaf()) continue;
    const double n = reach[b];
    const double w = n == 0 ? 0 : prior_rays > 0 ? n / (n + prior_rays) : 1;
    for (uint32_t c : {uint32_t(b + 1), node.offset}) {
      const double ray_share = n > 0 ? reach[c] / n : 0;
      const double area_share = area > 0 ? areas[c] / area : 1;
      reach_share[c] = reach_share[b] * (w * ray_share + (1 - w) * area_share);
    }
  }
  // h[W*b + k-1]: the least cost of b's subtree when b is in a treelet with at most k slots
  // for b's part of it; pick: 0 when b is a slot (a wide node of its own), else the left's slots.
  std::vector<float> h(nodes * W, 0);
  std::vector<uint8_t> pick(nodes * W, 0), root_split(nodes, 1);
  for (size_t b = nodes; b-- > 0;) {
    const Node& node = bvh.nodes[b];
    if (b >= 8 && !bvh.nodes[b - 8].IsLeaf()) __builtin_prefetch(&h[W * bvh.nodes[b - 8].offset]);  // a right child's row is far away
    if (node.IsLeaf()) continue;
    const size_t l = b + 1, r = node.offset;
    auto split = [&](int k, uint8_t* best_a) {
      float best = std::numeric_limits<float>::infinity();
      for (int a = 1; a < k; ++a) {
        float v = h[W * l + a - 1] + h[W * r + k - a - 1];
        if (v < best) best = v, *best_a = static_cast<uint8_t>(a);
      }
      return best;
    };
    const float own = cost[b] + split(W, &root_split[b]);
    h[W * b] = own;
    for (int k = 2; k <= W; ++k) {
      uint8_t a = 0;
      const float v = split(k, &a);
      h[W * b + k - 1] = v < own ? v : own;
      pick[W * b + k - 1] = v < own ? a : 0;
    }
  }
  std::vector<uint8_t> open(nodes, 0);
  std::vector<std::pair<uint32_t, int>> work;  // (node, slots), inside a treelet
  std::vector<uint32_t> roots{0};
  while (!roots.empty()) {
    const uint32_t u = roots.back();
    roots.pop_back();
    if (bvh.nodes[u].IsLeaf()) continue;  // a wide node's own root is opened by Emit, and a slot of its parent's
    work.assign({{u + 1, root_split[u]}, {bvh.nodes[u].offset, W - root_split[u]}});
    while (!work.empty()) {
      auto [v, k] = work.back();
      work.pop_back();
      if (bvh.nodes[v].IsLeaf()) continue;
      const int a = k == 1 ? 0 : pick[W * v + k - 1];
      if (a == 0) {
        roots.push_back(v);
        continue;
      }
      open[v] = 1;
      work.push_back({v + 1, a});
      work.push_back({bvh.nodes[v].offset, k - a});
    }
  }
  return open;
}

/// Each node's box area (the greedy collapse and the treelets' area prior read them often).
std::vector<float> NodeAreas(const Bvh& bvh) {
  std::vector<float> a(bvh.nodes.size());
  for (size_t b = 0; b < a.size(); ++b) a[b] = bvh.nodes[b].Box().Area();
  return a;
}

/// The greedy treelets (as open[b], like ChooseTreelets): from each wide node's root, the
/// inner child of largest box area is opened until the node has W children.
template <int W>
std::vector<uint8_t> GreedyTreelets(const Bvh& bvh, const std::vector<float>& areas) {
  std::vector<uint8_t> open(bvh.nodes.size(), 0);
  std::vector<uint32_t> roots{0};
  while (!roots.empty()) {
    const uint32_t u = roots.back();
    roots.pop_back();
    if (bvh.nodes[u].IsLeaf()) continue;
    uint32_t children[W] = {u + 1, bvh.nodes[u].offset};
    int count = 2;
    while (count < W) {
      int pick = -1;
      float area = -1;
      for (int i = 0; i < count; ++i) {
        if (bvh.nodes[children[i]].IsLeaf()) continue;
        if (float a = areas[children[i]]; a > area) area = a, pick = i;
      }
      if (pick < 0) break;
      const uint32_t b = children[pick];  // replaced in place: ties go to the first in binary order
      open[b] = 1;
      for (int i = count; i > pick + 1; --i) children[i] = children[i - 1];
      children[pick] = b + 1;
      children[pick + 1] = bvh.nodes[b].offset;
      ++count;
    }
    for (int i = 0; i < count; ++i) roots.push_back(children[i]);
  }
  return open;
}

/// The exact nodes and leaves `rays` visit in the collapse with treelets `open` before any
/// reordering: the root for every ray, and each other wide node and each leaf as often as
/// the binary traversal reaches its binary root (`reach`).
WideCounters TreeletCost(const Bvh& bvh, const std::vector<uint8_t>& open, const std::vector<uint32_t>& reach, size_t rays) {
  WideCounters c;
  c.nodes_visited = rays;
  if (bvh.nodes[0].IsLeaf()) c.leaves_visited = reach[0];  // the root wide node's one child
  for (size_t b = 1; b < bvh.nodes.size(); ++b) {
    if (bvh.nodes[b].IsLeaf()) c.leaves_visited += reach[b];
    else if (!open[b]) c.nodes_visited += reach[b];
  }
  return c;
}

/// The wide tree whose nodes open the binary nodes `open` names, storage reserved exactly:
/// one wide node per inner binary node left closed (and the root), ceil(n/4) packs per leaf.
template <int W>
absl::StatusOr<WideBvh<W>> CollapseWithTreelets(const Bvh& bvh, Kernel kernel, const std::vector<uint8_t>& open) {
  WideBvh<W> out;
  size_t nodes = 1, packs = 0;
  for (size_t b = 1; b < bvh.nodes.size(); ++b) {
    const Node& n = bvh.nodes[b];
    if (n.IsLeaf()) packs += (n.count + 3) / 4;
    else nodes += !open[b];
  }
  if (bvh.nodes[0].IsLeaf()) packs += (bvh.nodes[0].count + 3) / 4;
  out.nodes.reserve(nodes);
  out.packs.reserve(packs);
  out.nodes.resize(1);
  Collapser<W> c(bvh, kernel, out, open);
  if (absl::Status s = c.Emit(0, 0, 1); !s.ok()) return s;
  out.nodes.shrink_to_fit();
  out.packs.shrink_to_fit();
  return out;
}

/// Chooses each wide node's per-octant child order again, top-down, by the exact cost
/// (nodes + leaves visited) of the training rays of that octant that reach it, the orders
/// below as they are: each change lowers the rays' total by exactly what it measured.
template <int W>
class Reorderer {
 public:
  Reorderer(WideBvh<W>& wide, const Scene& scene, std::span<const Ray> rays, int min_rays)
      : wide_(wide), scene_(scene), min_rays_(std::max(1, min_rays)) {
    for (const Ray& r : rays) rays_.emplace_back(r);
  }
  uint64_t Run() {
    std::vector<uint32_t> all(rays_.size());
    for (uint32_t i = 0; i < all.size(); ++i) all[i] = i;
    ReorderSubtree(0, all);
    wide_.per_octant_nodes = 0;
    for (WideNode<W>& n : wide_.nodes) {
      bool same = true;
      for (uint32_t o = 1; o < 8; ++o) same = same && WideOrder<W>::Read(n.orders, o) == WideOrder<W>::Read(n.orders, 0);
      n.flags = same ? n.flags & ~WideNode<W>::kPerOctant : n.flags | WideNode<W>::kPerOctant;
      wide_.per_octant_nodes += !same;
    }
    return changed_;
  }

 private:
  /// Chooses wide node `index`'s per-octant orders for the training rays `ids` that reach
  /// it, then goes on to each inner child with the rays that reach it in the chosen order.
  void ReorderSubtree(uint32_t index, const std::vector<uint32_t>& ids) {
    const int count = wide_.nodes[index].count;
    std::vector<std::vector<uint32_t>> reach(count);
    for (uint32_t o = 0; o < 8; ++o) {
      std::vector<uint32_t> octant_ids;
      for (uint32_t id : ids)
        if (OctantOf(rays_[id]) == o) octant_ids.push_back(id);
      if (octant_ids.empty()) continue;
      const WideNode<W>& n = wide_.nodes[index];
      // Per ray and slot: hit, the subtree's cost, whether it stops the ray.
      std::vector<float> cost(octant_ids.size() * W, 0);
      std::vector<uint8_t> hit(octant_ids.size() * W, 0), stops(octant_ids.size() * W, 0);
      double sum_cost[W] = {}, sum_stops[W] = {};
      for (size_t i = 0; i < octant_ids.size(); ++i)
        for (int s = 0; s < count; ++s) {
          float box[6], entry;
          for (int b = 0; b < 6; ++b) box[b] = n.bounds[b][s];
          if (!IntersectBox(box, rays_[octant_ids[i]], rays_[octant_ids[i]].tmax, &entry)) continue;
          WideCounters c;
          hit[W * i + s] = 1;
          stops[W * i + s] = WalkWide(wide_, scene_, rays_[octant_ids[i]], n.child[s], c, stack_);
          cost[W * i + s] = static_cast<float>(c.nodes_visited + c.leaves_visited);
          sum_cost[s] += cost[W * i + s];
          sum_stops[s] += stops[W * i + s];
        }
      const uint32_t word = WideOrder<W>::Read(n.orders, o);
      int perm[W];
      for (int k = 0; k < count; ++k) perm[k] = static_cast<int>(WideOrder<W>::Slot(word, k));
      auto eval = [&](const int* q) {
        double total = 0;
        for (size_t i = 0; i < octant_ids.size(); ++i)
          for (int k = 0; k < count; ++k) {
            const size_t e = W * i + q[k];
            if (!hit[e]) continue;
            total += cost[e];
            if (stops[e]) break;
          }
        return total;
      };
      if (static_cast<int>(octant_ids.size()) >= min_rays_ && count > 1) {
        const double current = eval(perm);
        int best[W], trial[W];
        std::copy(perm, perm + count, best);
        double best_cost = current;
        // Smith's rule (least cost per stopped ray first), then pairwise swaps while they gain.
        std::copy(perm, perm + count, trial);
        auto ratio = [&](int s) { return sum_stops[s] > 0 ? sum_cost[s] / sum_stops[s] : std::numeric_limits<double>::infinity(); };
        std::stable_sort(trial, trial + count, [&](int a, int b) { return ratio(a) < ratio(b); });
        if (double v = eval(trial); v < best_cost) best_cost = v, std::copy(trial, trial + count, best);
        for (bool gained = true; gained;) {
          gained = false;
          for (int a = 0; a < count; ++a)
            for (int b = a + 1; b < count; ++b) {
              std::swap(best[a], best[b]);
              if (double v = eval(best); v < best_cost) best_cost = v, gained = true;
              else std::swap(best[a], best[b]);
            }
        }
        if (best_cost < current) {
          uint32_t w = word & ~WideOrder<W>::FirstPositions(count);
          for (int k = 0; k < count; ++k) w |= WideOrder<W>::AtPosition(static_cast<uint32_t>(best[k]), k);
          WideOrder<W>::Write(wide_.nodes[index].orders, o, w);
          std::copy(best, best + count, perm);
          ++changed_;
        }
      }
      for (size_t i = 0; i < octant_ids.size(); ++i)
        for (int k = 0; k < count; ++k) {
          const size_t e = W * i + perm[k];
          if (!hit[e]) continue;
          reach[perm[k]].push_back(octant_ids[i]);
          if (stops[e]) break;
        }
    }
    for (int s = 0; s < count; ++s) {
      const uint32_t child = wide_.nodes[index].child[s];
      if (!IsWideLeaf(child) && !reach[s].empty()) ReorderSubtree(child, reach[s]);
    }
  }

  WideBvh<W>& wide_;
  const Scene& scene_;
  int min_rays_;
  std::vector<RayPrecomp> rays_;
  std::vector<uint32_t> stack_;
  uint64_t changed_ = 0;
};

}  // namespace

template <int W>
absl::StatusOr<WideBvh<W>> CollapseBvh(const Bvh& bvh, Kernel kernel) {
  if (kernel == Kernel::kRandom)
    return absl::InvalidArgumentError("the wide layout stores one order per node; kernel 'random' has none");
  if (bvh.nodes.empty()) return absl::InvalidArgumentError("empty tree");
  auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<WideBvh<W>> out = CollapseWithTreelets<W>(bvh, kernel, GreedyTreelets<W>(bvh, NodeAreas(bvh)));
  if (out.ok()) out->build_ms = MsSince(t0);
  return out;
}

template <int W>
WideCounters WideCost(const WideBvh<W>& wide, const Scene& scene, std::span<const Ray> rays) {
  WideCounters c;
  std::vector<uint32_t> stack;
  if (!wide.nodes.empty())
    for (const Ray& ray : rays) WalkWide(wide, scene, RayPrecomp(ray), 0, c, stack);
  return c;
}

template <int W>
absl::StatusOr<WideBvh<W>> CollapseBvhForRays(const Bvh& bvh, Kernel kernel, const Scene& scene, std::span<const Ray> rays,
                                             const CollapseForRaysOptions& o, CollapseForRaysStats* stats) {
  auto t0 = std::chrono::steady_clock::now();
  CollapseForRaysStats local;
  CollapseForRaysStats& st = stats ? *stats : local;
  st = {};
  if (rays.empty() || bvh.nodes.empty() || kernel == Kernel::kRandom) return CollapseBvh<W>(bvh, kernel);  // (its errors)
  // Both sets of treelets are judged before either is built: with the binary tree's orders a
  // wide node is visited exactly when the binary traversal reaches its root, so the reach
  // counts give each collapse's exact nodes and leaves on the rays.
  const std::vector<uint32_t> reach = BinaryReach(bvh, kernel, scene, rays);
  auto t1 = std::chrono::steady_clock::now();
  const std::vector<float> areas = NodeAreas(bvh);
  std::vector<uint8_t> greedy_open, open;
  {
    // The greedy treelets on a thread of their own, joined at the end of this scope (a join
    // ThreadSanitizer sees, where a TBB task's completion it cannot).
    std::jthread floor([&] {
      greedy_open = GreedyTreelets<W>(bvh, areas);
      st.greedy = TreeletCost(bvh, greedy_open, reach, rays.size());
    });
    open = ChooseTreelets<W>(bvh, areas, reach, o.prior_rays);
    st.treelets = TreeletCost(bvh, open, reach, rays.size());
  }
  st.kept_greedy = st.greedy.nodes_visited + st.greedy.leaves_visited <= st.treelets.nodes_visited + st.treelets.leaves_visited;
  if (st.kept_greedy) open = greedy_open;
  auto t2 = std::chrono::steady_clock::now();
  absl::StatusOr<WideBvh<W>> out = CollapseWithTreelets<W>(bvh, kernel, open);
  if (!out.ok()) return out.status();
  auto t3 = std::chrono::steady_clock::now();
  if (o.reorder) st.reordered = Reorderer<W>(*out, scene, rays, o.reorder_min_rays).Run();
  auto t4 = std::chrono::steady_clock::now();
  st.chosen = WideCost(*out, scene, rays);
  st.reach_ms = MsBetween(t0, t1);
  st.treelets_ms = MsBetween(t1, t2);
  st.emit_ms = MsBetween(t2, t3);
  st.reorder_ms = MsBetween(t3, t4);
  out->build_ms = MsSince(t0);
  return out;
}

template <int W>
void LearnOccluders(WideBvh<W>& wide, const Scene& scene, std::span<const Ray> rays, int per_octant) {
  per_octant = std::clamp(per_octant, 0, kMaxHotLeaves);
  for (uint8_t& c : wide.hot_count) c = 0;
  wide.hot_rays = rays.size();
  wide.hot_stopped = 0;
  if (wide.nodes.empty() || per_octant == 0) return;
  struct Seen {
    uint64_t rays = 0;
    OccluderLeaf leaf;
  };
  std::unordered_map<uint32_t, Seen> seen[8];
  struct Entry {
    uint32_t ref, parent, slot;
  };
  std::vector<Entry> stack;
  for (const Ray& ray : rays) {
    const RayPrecomp r(ray);
    const uint32_t octant = OctantOf(r);
    stack.assign(1, {0, 0, 0});
    while (!stack.empty()) {
      const Entry e = stack.back();
      stack.pop_back();
      if (IsWideLeaf(e.ref)) {
        uint64_t tested = 0;
        if (LeafStops(wide.packs.data(), e.ref, scene, r, &tested)) {
          Seen& s = seen[octant][e.ref];
          if (s.rays++ == 0) {
            const WideNode<W>& parent = wide.nodes[e.parent];
            for (int k = 0; k < 6; ++k) s.leaf.box[k] = parent.bounds[k][e.slot];
            s.leaf.ref = e.ref;
          }
          break;
        }
        continue;
      }
      const WideNode<W>& n = wide.nodes[e.ref];
      const uint32_t order = WideOrder<W>::Read(n.orders, octant);
      uint32_t slots[W];
      int hits = 0;
      for (int k = 0; k < W; ++k) {
        const uint32_t slot = WideOrder<W>::Slot(order, k);
        if (slot >= n.count || n.child[slot] == kWideEmpty) continue;
        float box[6], entry;
        for (int b = 0; b < 6; ++b) box[b] = n.bounds[b][slot];
        if (IntersectBox(box, r, r.tmax, &entry)) slots[hits++] = slot;
      }
      for (int k = hits - 1; k >= 0; --k) stack.push_back({n.child[slots[k]], e.ref, slots[k]});
    }
  }
  for (int o = 0; o < 8; ++o) {
    std::vector<const Seen*> best;
    for (const auto& [ref, s] : seen[o]) best.push_back(&s);
    std::sort(best.begin(), best.end(), [](const Seen* a, const Seen* b) { return a->rays != b->rays ? a->rays > b->rays : a->leaf.ref < b->leaf.ref; });
    const int n = std::min<int>(per_octant, static_cast<int>(best.size()));
    for (int k = 0; k < n; ++k) {
      wide.hot[kMaxHotLeaves * o + k] = best[k]->leaf;
      wide.hot_stopped += best[k]->rays;
    }
    wide.hot_count[o] = static_cast<uint8_t>(n);
  }
}

template absl::StatusOr<WideBvh<4>> CollapseBvh<4>(const Bvh&, Kernel);
template absl::StatusOr<WideBvh<8>> CollapseBvh<8>(const Bvh&, Kernel);
template void LearnOccluders<4>(WideBvh<4>&, const Scene&, std::span<const Ray>, int);
template void LearnOccluders<8>(WideBvh<8>&, const Scene&, std::span<const Ray>, int);
template absl::StatusOr<WideBvh<4>> CollapseBvhForRays<4>(const Bvh&, Kernel, const Scene&, std::span<const Ray>,
                                                        const CollapseForRaysOptions&, CollapseForRaysStats*);
template absl::StatusOr<WideBvh<8>> CollapseBvhForRays<8>(const Bvh&, Kernel, const Scene&, std::span<const Ray>,
                                                        const CollapseForRaysOptions&, CollapseForRaysStats*);
template WideCounters WideCost<4>(const WideBvh<4>&, const Scene&, std::span<const Ray>);
template WideCounters WideCost<8>(const WideBvh<8>&, const Scene&, std::span<const Ray>);

std::string_view LayoutName(Layout l) {
  switch (l) {
    case Layout::kBinary: return "binary";
    case Layout::kWide4: return "wide4";
    case Layout::kWide8: return "wide8";
  }
  return "?";
}

std::optional<Layout> ParseLayout(std::string_view name) {
  for (Layout l : {Layout::kBinary, Layout::kWide4, Layout::kWide8})
    if (name == LayoutName(l)) return l;
  return std::nullopt;
}

}  // namespace srdh
