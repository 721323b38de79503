// The wide collapse for the rays (CollapseBvhForRays): the same answers as the binary tree
// on every ray (its leaves, boxes and triangles are the binary tree's; only which nodes each
// wide node opens and the order of its children change), WideCost equal to the counted
// kernel's counters, a training cost never above the greedy collapse's, and lower where the
// rays say so.
#include <gtest/gtest.h>

#include <cstring>

#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/workload/shadow_rays.h"
#include "test_env.h"

namespace srdh {
namespace {

struct Case {
  Scene scene;
  Bvh sah, srdh;
  std::vector<Ray> train, eval;
};

Case Load(const std::string& dir) {
  Case c;
  c.scene = *LoadScene(dir);
  c.sah = *BuildSahBvh(c.scene);
  View view = *LoadView(dir + "/view.json");
  auto embree = *EmbreeScene::Create(c.scene, {.robust = true, .context_filter = true});
  RaySet set;
  set.rays = GenerateShadowRays(c.scene, c.sah, view, {.resolution = 16, .seed = 7})->rays;
  set.hits = *AllHitsEmbree(*embree, set.rays);
  SrdhBuildOptions o;
  ChooseFallbackOrder(c.sah, c.scene, set.rays, &o);
  c.srdh = *BuildSrdhBvh(c.scene, set, o);
  c.train = set.rays;
  c.eval = GenerateShadowRays(c.scene, c.sah, view, {.resolution = 48, .seed = 2})->rays;
  return c;
}

template <int W>
void Check(const Case& c, const std::string& name, uint64_t* greedy_total, uint64_t* chosen_total) {
  SCOPED_TRACE(name + " wide" + std::to_string(W));
  CollapseForRaysStats st;
  absl::StatusOr<WideBvh<W>> w = CollapseBvhForRays<W>(c.srdh, Kernel::kStored, c.scene, c.train, {}, &st);
  ASSERT_TRUE(w.ok()) << w.status();
  ASSERT_TRUE(ValidateWide(*w, c.srdh, c.scene).ok()) << ValidateWide(*w, c.srdh, c.scene);
  WideBvh<W> greedy = *CollapseBvh<W>(c.srdh, Kernel::kStored);
  // (a) the same answers as the binary tree, on the training rays and on others, every path.
  for (const std::vector<Ray>* rays : {&c.train, &c.eval}) {
    std::vector<uint8_t> want(rays->size()), got(rays->size());
    TraceOccluded(c.srdh, c.scene, *rays, {.kernel = Kernel::kStored}, want.data());
    for (SimdPath p : SupportedSimdPaths()) {
      TraceOccluded(*w, c.scene, *rays, {.simd = p}, got.data());
      ASSERT_EQ(want, got) << SimdPathName(p);
      TraceOccludedStream(*w, c.scene, *rays, {.simd = p}, got.data());
      ASSERT_EQ(want, got) << SimdPathName(p) << " stream";
    }
  }
  // WideCost is the counted kernel's count, exactly.
  for (const WideBvh<W>* t : {&*w, &greedy}) {
    std::vector<uint8_t> occ(c.train.size());
    WideCounters kernel;
    TraceOccluded(*t, c.scene, c.train, {}, occ.data(), &kernel);
    WideCounters cost = WideCost(*t, c.scene, c.train);
    EXPECT_EQ(kernel.nodes_visited, cost.nodes_visited);
    EXPECT_EQ(kernel.boxes_tested, cost.boxes_tested);
    EXPECT_EQ(kernel.leaves_visited, cost.leaves_visited);
    EXPECT_EQ(kernel.triangles_tested, cost.triangles_tested);
  }
  // (b) never above the greedy collapse on the training rays.
  WideCounters g = WideCost(greedy, c.scene, c.train), mine = WideCost(*w, c.scene, c.train);
  // The greedy treelets are judged from the binary reach counts without being built: exact.
  EXPECT_EQ(g.nodes_visited, st.greedy.nodes_visited);
  EXPECT_EQ(g.leaves_visited, st.greedy.leaves_visited);
  EXPECT_EQ(mine.nodes_visited, st.chosen.nodes_visited);
  // And so are the treelets for the rays: without reordering, the tree built costs what was judged.
  CollapseForRaysStats plain;
  WideBvh<W> unordered = *CollapseBvhForRays<W>(c.srdh, Kernel::kStored, c.scene, c.train, {.reorder = false}, &plain);
  WideCounters built = WideCost(unordered, c.scene, c.train);
  const WideCounters& judged = plain.kept_greedy ? plain.greedy : plain.treelets;
  EXPECT_EQ(built.nodes_visited, judged.nodes_visited);
  EXPECT_EQ(built.leaves_visited, judged.leaves_visited);
  EXPECT_LE(mine.nodes_visited + mine.leaves_visited, g.nodes_visited + g.leaves_visited);
  *greedy_total += g.nodes_visited;
  *chosen_total += mine.nodes_visited;
}

TEST(WideCollapseTest, SameAnswersAndNeverAboveGreedyOnBundledScenes) {
  uint64_t greedy = 0, chosen = 0;
  for (const std::string& name : srdh::testing::BundledSceneNames()) {
    Case c = Load(srdh::testing::BundledScenes() + "/" + name);
    Check<4>(c, name, &greedy, &chosen);
    Check<8>(c, name, &greedy, &chosen);
  }
  EXPECT_LT(chosen, greedy);
}

TEST(WideCollapseTest, FewerNodesOnTheRoom) {
  // (c) the room (94% of its shadow rays occluded): the rays reach a few subtrees deeply, and
  // the treelets follow them.
  Case c = Load(srdh::testing::BundledScenes() + "/room");
  CollapseForRaysStats st;
  Wide8Bvh w = *CollapseBvhForRays<8>(c.srdh, Kernel::kStored, c.scene, c.train, {}, &st);
  EXPECT_LT(st.chosen.nodes_visited, st.greedy.nodes_visited);
  // and on rays it never saw
  WideCounters mine, greedy;
  std::vector<uint8_t> occ(c.eval.size());
  TraceOccluded(w, c.scene, c.eval, {}, occ.data(), &mine);
  TraceOccluded(*CollapseBvh<8>(c.srdh, Kernel::kStored), c.scene, c.eval, {}, occ.data(), &greedy);
  EXPECT_LT(mine.nodes_visited, greedy.nodes_visited);
}

/// The greedy collapse by its definition, checked node by node: from each wide node's binary
/// root, the inner child of largest box area opened (the first in binary order on a tie)
/// until W children, the children in binary order, each with its binary node's box.
template <int W>
void ExpectGreedy(const WideBvh<W>& w, const Bvh& bvh, uint32_t wide, uint32_t bin, int* checked) {
  std::vector<uint32_t> kids;
  if (bvh.nodes[bin].IsLeaf()) kids = {bin};
  else kids = {bin + 1, bvh.nodes[bin].offset};
  while (!bvh.nodes[bin].IsLeaf() && kids.size() < W) {
    int pick = -1;
    float area = -1;
    for (size_t i = 0; i < kids.size(); ++i)
      if (!bvh.nodes[kids[i]].IsLeaf() && bvh.nodes[kids[i]].Box().Area() > area) area = bvh.nodes[kids[i]].Box().Area(), pick = int(i);
    if (pick < 0) break;
    const uint32_t b = kids[pick];
    kids[pick] = b + 1;
    kids.insert(kids.begin() + pick + 1, bvh.nodes[b].offset);
  }
  const WideNode<W>& n = w.nodes[wide];
  ASSERT_EQ(n.count, kids.size()) << "wide node " << wide;
  ++*checked;
  for (size_t s = 0; s < kids.size(); ++s) {
    const Node& c = bvh.nodes[kids[s]];
    for (int a = 0; a < 6; ++a) ASSERT_EQ(n.bounds[a][s], c.bounds[a]) << "wide node " << wide << " slot " << s;
    const bool leaf = IsWideLeaf(n.child[s]);
    ASSERT_EQ(leaf, c.IsLeaf());
    if (leaf) ASSERT_EQ(LeafPackCount(n.child[s]), (c.count + 3u) / 4);
    else ExpectGreedy(w, bvh, n.child[s], kids[s], checked);
  }
}

TEST(WideCollapseTest, TheGreedyCollapseOpensTheLargestChildFirst) {
  for (const std::string& name : srdh::testing::BundledSceneNames()) {
    SCOPED_TRACE(name);
    Case c = Load(srdh::testing::BundledScenes() + "/" + name);
    for (const Bvh* bvh : {&c.sah, &c.srdh}) {
      int checked4 = 0, checked8 = 0;
      ExpectGreedy(*CollapseBvh<4>(*bvh, Kernel::kStored), *bvh, 0, 0, &checked4);
      ExpectGreedy(*CollapseBvh<8>(*bvh, Kernel::kStored), *bvh, 0, 0, &checked8);
      EXPECT_EQ(size_t(checked4), CollapseBvh<4>(*bvh, Kernel::kStored)->nodes.size());
      EXPECT_EQ(size_t(checked8), CollapseBvh<8>(*bvh, Kernel::kStored)->nodes.size());
    }
  }
}

TEST(WideCollapseTest, KernelRandomIsRefusedWithRaysToo) {
  Case c = Load(srdh::testing::BundledScenes() + "/room");
  EXPECT_FALSE(CollapseBvhForRays<8>(c.srdh, Kernel::kRandom, c.scene, c.train).ok());
  EXPECT_FALSE(CollapseBvhForRays<8>(c.srdh, Kernel::kRandom, c.scene, {}).ok());
}

TEST(WideCollapseTest, NoRaysIsTheGreedyCollapse) {
  Case c = Load(srdh::testing::BundledScenes() + "/room");
  Wide8Bvh a = *CollapseBvhForRays<8>(c.srdh, Kernel::kStored, c.scene, {});
  Wide8Bvh b = *CollapseBvh<8>(c.srdh, Kernel::kStored);
  ASSERT_EQ(a.nodes.size(), b.nodes.size());
  EXPECT_EQ(0, std::memcmp(a.nodes.data(), b.nodes.data(), a.nodes.size() * sizeof(Wide8Bvh::nodes[0])));
}

}  // namespace
}  // namespace srdh
