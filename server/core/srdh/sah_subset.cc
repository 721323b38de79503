#include "core/srdh/sah_subset.h"

#include <algorithm>

#include <tbb/parallel_invoke.h>
#include <tbb/parallel_sort.h>

namespace srdh {
namespace {
constexpr uint32_t kParallelTriangles = 4096;  // restrict both children concurrently above this
}  // namespace

std::unique_ptr<SahSubsets> SahSubsets::Of(const Bvh& sah, size_t triangles) {
  if (sah.nodes.empty() || sah.triangles.size() != triangles) return nullptr;
  auto s = std::unique_ptr<SahSubsets>(new SahSubsets());
  s->sah_ = &sah;
  constexpr uint32_t kNone = ~0u;
  s->pos_.assign(triangles, kNone);
  for (uint32_t i = 0; i < sah.triangles.size(); ++i) {
    const uint32_t t = sah.triangles[i].SceneId();
    if (t >= triangles || s->pos_[t] != kNone) return nullptr;  // out of range, or referenced twice
    s->pos_[t] = i;
  }
  // Depth-first layout (ValidateBvh checks it): an inner node's left child is next, its right
  // child's subtree follows the left one's, so a subtree's triangles are one range of
  // sah.triangles.
  const size_t n = sah.nodes.size();
  s->first_.resize(n);
  for (size_t b = n; b-- > 0;) s->first_[b] = sah.nodes[b].IsLeaf() ? sah.nodes[b].offset : s->first_[b + 1];
  return s;
}

struct SahSubsets::Context {
  const uint32_t* pos;
  uint32_t* ids;
  const std::vector<Bounds3>& boxes;
  const LeafRule& rule;
  const Sink& sink;
};

namespace {
/// Reports the nodes of the result, children first.
void Report(BuildNode* n, const SahSubsets::Sink& sink) {
  if (!n->child[0]) return sink.leaf_done(n);
  Report(n->child[0], sink);
  Report(n->child[1], sink);
  sink.inner_done(n);
}
}  // namespace

BuildNode* SahSubsets::Restrict(std::span<uint32_t> ids, const std::vector<Bounds3>& boxes, const LeafRule& rule,
                                const Sink& sink) const {
  std::vector<uint32_t> pos(ids.size());
  for (size_t i = 0; i < ids.size(); ++i) pos[i] = pos_[ids[i]];
  if (pos.size() >= kParallelTriangles) tbb::parallel_sort(pos.begin(), pos.end());
  else std::sort(pos.begin(), pos.end());
  for (size_t i = 0; i < ids.size(); ++i) ids[i] = sah_->triangles[pos[i]].SceneId();
  const Context c{pos.data(), ids.data(), boxes, rule, sink};
  float cost = 0;
  Bounds3 box;
  BuildNode* root = Visit(c, 0, 0, static_cast<uint32_t>(pos.size()), &box, &cost);
  Report(root, sink);
  return root;
}

BuildNode* SahSubsets::Visit(const Context& c, uint32_t b, uint32_t lo, uint32_t hi, Bounds3* box, float* cost) const {
  // c.pos[lo, hi): the subset's triangles in b's subtree, in sah.triangles order (never empty).
  for (;;) {
    const Node& node = sah_->nodes[b];
    if (node.IsLeaf()) {
      BuildNode* leaf = c.sink.new_node();
      leaf->triangles = c.ids + lo;
      leaf->count = hi - lo;
      Bounds3 bb;
      for (uint32_t i = lo; i < hi; ++i) bb.Extend(c.boxes[c.ids[i]]);
      *box = bb;
      *cost = c.rule.cost_triangle * (hi - lo);
      return leaf;
    }
    const uint32_t right = node.offset;
    const uint32_t split = static_cast<uint32_t>(std::lower_bound(c.pos + lo, c.pos + hi, first_[right]) - c.pos);
    if (split == lo) { b = right; continue; }  // nothing on the left: the right side stands in for b
    if (split == hi) { b = b + 1; continue; }
    BuildNode* n = c.sink.new_node();
    float costs[2];
    auto left = [&] { n->child[0] = Visit(c, b + 1, lo, split, &n->child_box[0], &costs[0]); };
    auto rest = [&] { n->child[1] = Visit(c, right, split, hi, &n->child_box[1], &costs[1]); };
    if (hi - lo >= kParallelTriangles) tbb::parallel_invoke(left, rest);
    else left(), rest();
    *box = n->child_box[0];
    box->Extend(n->child_box[1]);
    const float area = box->Area();
    *cost = c.rule.cost_box + (area > 0 ? (n->child_box[0].Area() * costs[0] + n->child_box[1].Area() * costs[1]) / area
                                         : costs[0] + costs[1]);
    const float leaf_cost = c.rule.cost_triangle * (hi - lo);
    if (!n->child[0]->child[0] && !n->child[1]->child[0] && hi - lo <= static_cast<uint32_t>(c.rule.max_leaf_size) &&
        leaf_cost <= *cost) {
      // One leaf instead (both children's triangles are ids[lo, hi)); the node is reused.
      *n = BuildNode{};
      n->triangles = c.ids + lo;
      n->count = hi - lo;
      *cost = leaf_cost;
      return n;
    }
    n->axis = -1;
    return n;
  }
}

}  // namespace srdh
