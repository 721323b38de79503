#include <algorithm>
#include <chrono>
#include <unordered_map>
#include <limits>

#include "absl/strings/str_cat.h"
#include "core/bvh/intersect.h"
#include "core/bvh/kernel.h"
#include "core/bvh/traverse.h"
#include "core/bvh/wide.h"

namespace srdh {
namespace {

/// What the binary traversal under `kernel` decides at `node` for rays of `octant`.
bool LeftFirstFor(Kernel kernel, const Node& node, uint32_t octant) {
  Kernel k = kernel == Kernel::kStored ? static_cast<Kernel>(node.order) : kernel;
  bool neg = (octant >> node.axis) & 1;
  switch (k) {
    case Kernel::kRightFirst: return false;
    case Kernel::kFrontToBack: return !neg;
    case Kernel::kBackToFront: return neg;
    default: return true;
  }
}

template <int W>
class Collapser {
 public:
  Collapser(const Bvh& bvh, Kernel kernel, WideBvh<W>& out) : bvh_(bvh), kernel_(kernel), out_(out) {}

  /// Fills nodes[index] from the treelet rooted at binary node `bin`. A node's inner
  /// children are allocated next to each other, so that the siblings a ray goes on to share
  /// pages and cache-line prefetches.
  absl::Status Emit(uint32_t bin, uint32_t index, int depth) {
    if (depth > kMaxTreeDepth) return absl::ResourceExhaustedError(absl::StrCat("wide tree deeper than ", kMaxTreeDepth));
    out_.depth = std::max(out_.depth, depth);
    // The treelet: open the inner child of largest area until W children.
    uint32_t children[W];
    int count = 0;
    const Node& root = bvh_.nodes[bin];
    if (root.IsLeaf()) {
      children[count++] = bin;
    } else {
      children[count++] = bin + 1;
      children[count++] = root.offset;
      while (count < W) {
        int pick = -1;
        float area = -1;
        for (int i = 0; i < count; ++i) {
          const Node& c = bvh_.nodes[children[i]];
          if (c.IsLeaf()) continue;
          float a = c.Box().Area();
          if (a > area) area = a, pick = i;
        }
        if (pick < 0) break;
        uint32_t b = children[pick];
        for (int i = count; i > pick + 1; --i) children[i] = children[i - 1];
        children[pick] = b + 1;
        children[pick + 1] = bvh_.nodes[b].offset;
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
    if (!root.IsLeaf())
      for (uint32_t oct = 0; oct < 8; ++oct) {
        int k = 0;
        Walk(bin, oct, children, count, &orders[oct], &k);
      }
    // Positions past the children name the empty slots, so that a traversal may read all W.
    for (uint32_t oct = 0; oct < 8; ++oct)
      for (int k = count; k < W; ++k) orders[oct] |= static_cast<uint32_t>(k) << (WideNode<W>::kSlotBits * k);
    bool same = true;
    for (uint32_t oct = 0; oct < 8; ++oct) {
      same = same && orders[oct] == orders[0];
      for (int b = 0; b < WideNode<W>::kOrderBytes; ++b)
        node.orders[WideNode<W>::kOrderBytes * oct + b] = static_cast<uint8_t>(orders[oct] >> (8 * b));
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
      if (!(node.child[s] & kWideLeafBit))
        if (absl::Status st = Emit(kids[s], node.child[s], depth + 1); !st.ok()) return st;
    return absl::OkStatus();
  }

 private:
  /// Depth-first from `b` in the binary traversal's order: appends the slot of each treelet
  /// child reached.
  void Walk(uint32_t b, uint32_t octant, const uint32_t* children, int count, uint32_t* word, int* k) {
    for (int s = 0; s < count; ++s)
      if (children[s] == b) {
        *word |= static_cast<uint32_t>(s) << (WideNode<W>::kSlotBits * (*k)++);
        return;
      }
    const Node& n = bvh_.nodes[b];
    uint32_t left = b + 1, right = n.offset;
    bool lf = LeftFirstFor(kernel_, n, octant);
    Walk(lf ? left : right, octant, children, count, word, k);
    Walk(lf ? right : left, octant, children, count, word, k);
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
    return kWideLeafBit | (packs << 24) | first;
  }

  const Bvh& bvh_;
  Kernel kernel_;
  WideBvh<W>& out_;
};

}  // namespace

template <int W>
absl::StatusOr<WideBvh<W>> CollapseBvh(const Bvh& bvh, Kernel kernel) {
  if (kernel == Kernel::kRandom)
    return absl::InvalidArgumentError("the wide layout stores one order per node; kernel 'random' has none");
  if (bvh.nodes.empty()) return absl::InvalidArgumentError("empty tree");
  auto t0 = std::chrono::steady_clock::now();
  WideBvh<W> out;
  out.nodes.reserve(bvh.nodes.size() / (W - 1) + 1);
  out.packs.reserve(bvh.triangles.size() / 2 + 1);
  Collapser<W> c(bvh, kernel, out);
  out.nodes.resize(1);
  if (absl::Status s = c.Emit(0, 0, 1); !s.ok()) return s;
  out.nodes.shrink_to_fit();
  out.packs.shrink_to_fit();
  out.build_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  return out;
}

template <int W>
absl::Status ValidateWide(const WideBvh<W>& wide, const Bvh& source, const Scene& scene, bool allow_duplicates) {
  std::vector<uint32_t> seen(scene.TriangleCount(), 0);
  uint64_t lanes = 0;
  for (size_t i = 0; i < wide.nodes.size(); ++i) {
    const WideNode<W>& n = wide.nodes[i];
    if (n.count < 1 || n.count > W) return absl::InternalError(absl::StrCat("wide node ", i, ": ", int(n.count), " children"));
    for (uint32_t oct = 0; oct < 8; ++oct) {  // each octant's order a permutation of the children
      uint32_t word = 0, used = 0;
      for (int b = 0; b < WideNode<W>::kOrderBytes; ++b) word |= uint32_t(n.orders[WideNode<W>::kOrderBytes * oct + b]) << (8 * b);
      for (int k = 0; k < W; ++k) used |= 1u << ((word >> (WideNode<W>::kSlotBits * k)) & (W - 1));
      if (used != (1u << W) - 1) return absl::InternalError(absl::StrCat("wide node ", i, ": octant ", oct, "'s order is no permutation"));
    }
    for (int s = 0; s < W; ++s) {
      uint32_t ref = n.child[s];
      if (s >= n.count) {
        if (ref != kWideEmpty || n.bounds[0][s] <= n.bounds[3][s])
          return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": unused slot not empty"));
        continue;
      }
      Bounds3 box{{n.bounds[0][s], n.bounds[1][s], n.bounds[2][s]}, {n.bounds[3][s], n.bounds[4][s], n.bounds[5][s]}};
      if (ref & kWideLeafBit) {
        uint32_t first = ref & 0xffffff, packs = (ref >> 24) & 0x7f;
        if (packs == 0 || first + packs > wide.packs.size())
          return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": leaf packs out of range"));
        for (uint32_t p = first; p < first + packs; ++p)
          for (int lane = 0; lane < 4; ++lane) {
            uint32_t id = wide.packs[p].id[lane];
            if (id == kWideEmpty) continue;
            uint32_t tri = id & ~LeafTriangle::kAlphaBit;
            if (tri >= seen.size()) return absl::InternalError(absl::StrCat("pack ", p, ": triangle ", tri, " out of range"));
            ++seen[tri];
            ++lanes;
            for (int c = 0; c < 3; ++c) {
              Vec3 v = scene.Vertex(tri, c);
              Bounds3 grown = box;
              grown.Extend(v);
              if (!(grown.min.x == box.min.x && grown.min.y == box.min.y && grown.min.z == box.min.z &&
                    grown.max.x == box.max.x && grown.max.y == box.max.y && grown.max.z == box.max.z) && !allow_duplicates)
                return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": triangle ", tri, " outside its leaf box"));
            }
          }
      } else {
        if (ref >= wide.nodes.size() || ref <= i)
          return absl::InternalError(absl::StrCat("wide node ", i, " slot ", s, ": child ", ref, " out of range"));
        const WideNode<W>& c = wide.nodes[ref];
        for (int cs = 0; cs < c.count; ++cs) {
          Bounds3 inner{{c.bounds[0][cs], c.bounds[1][cs], c.bounds[2][cs]}, {c.bounds[3][cs], c.bounds[4][cs], c.bounds[5][cs]}};
          if (!box.Contains(inner))
            return absl::InternalError(absl::StrCat("wide node ", ref, " slot ", cs, ": box outside its parent's box"));
        }
      }
    }
  }
  if (lanes != source.triangles.size())
    return absl::InternalError(absl::StrCat(lanes, " triangles in packs, the binary tree has ", source.triangles.size()));
  for (size_t t = 0; t < seen.size(); ++t) {
    if (seen[t] == 0) return absl::InternalError(absl::StrCat("triangle ", t, " is in no leaf"));
    if (seen[t] > 1 && !allow_duplicates) return absl::InternalError(absl::StrCat("triangle ", t, " is in ", seen[t], " leaves"));
  }
  return absl::OkStatus();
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
    const uint32_t octant = r.dir_neg[0] | (r.dir_neg[1] << 1) | (r.dir_neg[2] << 2);
    stack.assign(1, {0, 0, 0});
    while (!stack.empty()) {
      const Entry e = stack.back();
      stack.pop_back();
      if (e.ref & kWideLeafBit) {
        bool stops = false;
        const TrianglePack* p = wide.packs.data() + (e.ref & 0xffffff);
        for (uint32_t k = 0, n = (e.ref >> 24) & 0x7f; k < n && !stops; ++k)
          for (int lane = 0; lane < 4 && !stops; ++lane) {
            const uint32_t id = p[k].id[lane];
            if (id == kWideEmpty) continue;
            LeafTriangle tri{{p[k].v0[0][lane], p[k].v0[1][lane], p[k].v0[2][lane]},
                             {p[k].v1[0][lane], p[k].v1[1][lane], p[k].v1[2][lane]},
                             {p[k].v2[0][lane], p[k].v2[1][lane], p[k].v2[2][lane]}, id};
            float t, u, v;
            stops = IntersectTriangle(tri, r, r.tmax, &t, &u, &v) && (!tri.AlphaTested() || scene.AlphaPasses(tri.SceneId(), u, v));
          }
        if (stops) {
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
      uint32_t order;
      if constexpr (W == 8) {
        order = n.orders[3 * octant] | (n.orders[3 * octant + 1] << 8) | (n.orders[3 * octant + 2] << 16);
      } else {
        order = n.orders[octant];
      }
      uint32_t slots[W];
      int hits = 0;
      for (int k = 0; k < W; ++k) {
        const uint32_t slot = (order >> (WideNode<W>::kSlotBits * k)) & (W - 1);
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
template absl::Status ValidateWide<4>(const WideBvh<4>&, const Bvh&, const Scene&, bool);
template absl::Status ValidateWide<8>(const WideBvh<8>&, const Bvh&, const Scene&, bool);
template void LearnOccluders<4>(WideBvh<4>&, const Scene&, std::span<const Ray>, int);
template void LearnOccluders<8>(WideBvh<8>&, const Scene&, std::span<const Ray>, int);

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
