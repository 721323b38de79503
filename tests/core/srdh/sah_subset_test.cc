// The SAH tree restricted to a subset of its triangles (SahSubsets): every triangle of the
// subset in exactly one leaf and no other, boxes refit exactly, no deeper than the SAH tree,
// the whole set giving back the SAH tree's own nodes, and refused where the tree references
// a triangle twice (spatial splits).
#include <gtest/gtest.h>

#include <map>
#include <random>
#include <set>

#include "core/bvh/sah_builder.h"
#include "core/scene/loaders.h"
#include "core/srdh/sah_subset.h"
#include "tbb/concurrent_vector.h"
#include "test_env.h"

namespace srdh {
namespace {

struct Restricted {
  tbb::concurrent_vector<BuildNode> nodes;
  size_t inner = 0, leaves = 0;
  BuildNode* root = nullptr;
};

std::unique_ptr<Restricted> Restrict(const SahSubsets& s, std::vector<uint32_t>& ids, const std::vector<Bounds3>& boxes, int max_leaf = 8) {
  auto r = std::make_unique<Restricted>();
  std::mutex mu;
  SahSubsets::Sink sink{[&] { return &*r->nodes.grow_by(1); },
                        [&](BuildNode*) { std::lock_guard<std::mutex> l(mu); ++r->inner; },
                        [&](BuildNode*) { std::lock_guard<std::mutex> l(mu); ++r->leaves; }};
  r->root = s.Restrict(ids, boxes, {.max_leaf_size = max_leaf}, sink);
  return r;
}

/// Walks the restricted tree: its triangles in leaf order, each child box checked against
/// the union of its triangles' boxes; returns the depth.
int Walk(const BuildNode* n, const std::vector<Bounds3>& boxes, std::vector<uint32_t>* seen, Bounds3* box) {
  if (!n->child[0]) {
    Bounds3 b;
    for (uint32_t i = 0; i < n->count; ++i) {
      seen->push_back(n->triangles[i]);
      b.Extend(boxes[n->triangles[i]]);
    }
    *box = b;
    return 1;
  }
  EXPECT_NE(n->child[1], nullptr);
  Bounds3 b0, b1;
  const int d0 = Walk(n->child[0], boxes, seen, &b0);  // left first: the leaf order
  const int d = std::max(d0, Walk(n->child[1], boxes, seen, &b1));
  for (int k = 0; k < 2; ++k) {
    const Bounds3& got = n->child_box[k];
    const Bounds3& want = k ? b1 : b0;
    EXPECT_TRUE(got.min.x == want.min.x && got.min.y == want.min.y && got.min.z == want.min.z && got.max.x == want.max.x &&
                got.max.y == want.max.y && got.max.z == want.max.z);
  }
  *box = b0;
  box->Extend(b1);
  return d + 1;
}

TEST(SahSubsetsTest, RestrictionsKeepEachTriangleOnceWithExactBoxes) {
  const std::string dir = srdh::testing::BundledScenes() + "/room";
  Scene scene = *LoadScene(dir);
  Bvh sah = *BuildSahBvh(scene);
  std::unique_ptr<SahSubsets> s = SahSubsets::Of(sah, scene.TriangleCount());
  ASSERT_NE(s, nullptr);
  std::vector<Bounds3> boxes(scene.TriangleCount());
  for (uint32_t t = 0; t < boxes.size(); ++t) boxes[t] = scene.TriangleBounds(t);
  std::mt19937 rng(5);
  std::vector<std::vector<uint32_t>> subsets;
  std::vector<uint32_t> all(scene.TriangleCount());
  for (uint32_t t = 0; t < all.size(); ++t) all[t] = t;
  subsets.push_back(all);
  for (int every : {2, 3, 17}) {
    std::vector<uint32_t> v;
    for (uint32_t t = 0; t < all.size(); t += every) v.push_back(t);
    std::shuffle(v.begin(), v.end(), rng);
    subsets.push_back(v);
  }
  subsets.push_back({all.back()});
  for (std::vector<uint32_t> ids : subsets) {
    SCOPED_TRACE(ids.size());
    const std::set<uint32_t> want(ids.begin(), ids.end());
    std::unique_ptr<Restricted> r = Restrict(*s, ids, boxes);
    ASSERT_NE(r->root, nullptr);
    std::vector<uint32_t> seen;
    Bounds3 box;
    int depth = Walk(r->root, boxes, &seen, &box);
    EXPECT_LE(depth, s->depth());
    EXPECT_EQ(seen, ids);  // the leaves point into `ids`, in its new order
    EXPECT_EQ(std::set<uint32_t>(seen.begin(), seen.end()), want);
    EXPECT_EQ(seen.size(), want.size());
    EXPECT_EQ(r->leaves, r->inner + 1);
    if (ids.size() == all.size()) {
      // The whole set: the SAH tree's own nodes, leaf for leaf.
      size_t sah_leaves = 0;
      for (const Node& n : sah.nodes) sah_leaves += n.IsLeaf();
      EXPECT_EQ(r->leaves, sah_leaves);
      EXPECT_EQ(r->inner + r->leaves, sah.nodes.size());
      EXPECT_EQ(depth, s->depth());
    }
  }
}

TEST(SahSubsetsTest, ATreeThatReferencesATriangleTwiceIsRefused) {
  Scene scene = *LoadScene(srdh::testing::BundledScenes() + "/room");
  Bvh sah = *BuildSahBvh(scene);
  EXPECT_NE(SahSubsets::Of(sah, scene.TriangleCount()), nullptr);
  EXPECT_EQ(SahSubsets::Of(sah, scene.TriangleCount() + 1), nullptr);  // a triangle no leaf holds
  Bvh twice = sah;
  twice.triangles.back() = twice.triangles.front();
  EXPECT_EQ(SahSubsets::Of(twice, scene.TriangleCount()), nullptr);
  Bvh split = *BuildSahBvh(scene, {.spatial_splits = true});
  if (split.triangles.size() != scene.TriangleCount()) EXPECT_EQ(SahSubsets::Of(split, scene.TriangleCount()), nullptr);
}

}  // namespace
}  // namespace srdh
