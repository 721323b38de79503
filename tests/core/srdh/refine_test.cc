// Order refinement by the exact cost on training rays: it never raises the training cost,
// never changes an answer, starts no worse than the fixed order it was given, and the cost
// it reports is the traversal's own count.
#include <gtest/gtest.h>

#include <memory>

#include "core/bvh/oracle.h"
#include "core/bvh/sah_builder.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "core/bvh/bvh.h"
#include "core/srdh/refine.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "test_env.h"

namespace srdh {
namespace {

struct Case {
  Scene scene;
  Bvh sah;
  std::vector<Ray> train, eval;
};

std::unique_ptr<Case> Load(const std::string& dir) {
  auto c = std::make_unique<Case>();
  c->scene = *LoadScene(dir);
  c->sah = *BuildSahBvh(c->scene);
  View view = *LoadView(dir + "/view.json");
  c->train = GenerateShadowRays(c->scene, c->sah, view, {.resolution = 16, .seed = 7})->rays;
  c->eval = GenerateShadowRays(c->scene, c->sah, view, {.resolution = 48, .seed = 2})->rays;
  return c;
}

uint64_t FixedSteps(const Case& c, Kernel k, const std::vector<Ray>& rays) {
  std::vector<uint8_t> occ(rays.size());
  return TraceOccluded(c.sah, c.scene, rays, {.kernel = k}, occ.data()).counters.traversal_steps;
}

std::vector<uint8_t> Answers(const Bvh& bvh, const Case& c, const std::vector<Ray>& rays) {
  std::vector<uint8_t> occ(rays.size());
  TraceOccluded(bvh, c.scene, rays, {.kernel = Kernel::kStored}, occ.data());
  return occ;
}

class RefineTest : public ::testing::TestWithParam<std::string> {};

TEST_P(RefineTest, NeverRaisesTheTrainingCostAndNeverChangesAnAnswer) {
  SRDH_NEED_SCENE(GetParam());
  std::string dir = (srdh::testing::IsBundledScene(GetParam()) ? srdh::testing::BundledScenes() : srdh::testing::SharedScenes()) +
                    "/" + GetParam();
  std::unique_ptr<Case> c = Load(dir);
  for (Kernel start : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront}) {
    SCOPED_TRACE(std::string(KernelName(start)));
    Bvh tree = c->sah;
    StoreOrder(tree, start);
    EXPECT_EQ(StoredSteps(tree, c->scene, c->train), FixedSteps(*c, start, c->train)) << "a stored fixed order is that order";
    absl::StatusOr<RefineStats> s = RefineOrders(tree, c->scene, c->train);
    ASSERT_TRUE(s.ok()) << s.status();
    EXPECT_EQ(s->steps_before, FixedSteps(*c, start, c->train));
    EXPECT_LE(s->steps_after, s->steps_before);
    EXPECT_EQ(s->steps_after, StoredSteps(tree, c->scene, c->train)) << "the reported cost is the traversal's count";
    EXPECT_EQ(Answers(tree, *c, c->eval), Answers(c->sah, *c, c->eval)) << "orders change the work, not the answer";
    EXPECT_GE(s->steps_after, OracleSteps(c->sah, c->scene, c->train)) << "no order beats the oracle";
    std::printf("%s from %s: %llu -> %llu steps on %zu training rays, %d passes, %llu nodes changed, %.1f ms\n",
                GetParam().c_str(), std::string(KernelName(start)).c_str(), (unsigned long long)s->steps_before,
                (unsigned long long)s->steps_after, c->train.size(), s->passes, (unsigned long long)s->nodes_changed, s->ms);
  }
  // The SRDH tree refined: no worse on its training rays than built.
  RaySet set;
  set.rays = c->train;
  auto embree = *EmbreeScene::Create(c->scene, {.robust = true, .context_filter = true});
  set.hits = *AllHitsEmbree(*embree, set.rays);
  Bvh srdh = *BuildSrdhBvh(c->scene, set, {.fallback_kernel = BestSahKernel(c->sah, c->scene, set.rays)});
  std::vector<uint8_t> before = Answers(srdh, *c, c->eval);
  absl::StatusOr<RefineStats> s = RefineOrders(srdh, c->scene, c->train);
  ASSERT_TRUE(s.ok());
  EXPECT_LE(s->steps_after, s->steps_before);
  EXPECT_EQ(Answers(srdh, *c, c->eval), before);
}

TEST_P(RefineTest, RotationsNeverRaiseTheTrainingCostAndKeepTheTreeValid) {
  SRDH_NEED_SCENE(GetParam());
  std::string dir = (srdh::testing::IsBundledScene(GetParam()) ? srdh::testing::BundledScenes() : srdh::testing::SharedScenes()) +
                    "/" + GetParam();
  std::unique_ptr<Case> c = Load(dir);
  RaySet set;
  set.rays = c->train;
  auto embree = *EmbreeScene::Create(c->scene, {.robust = true, .context_filter = true});
  set.hits = *AllHitsEmbree(*embree, set.rays);
  SrdhBuildOptions o;
  o.rotate = o.refine = false;
  ChooseFallbackOrder(c->sah, c->scene, set.rays, &o);
  Bvh tree = *BuildSrdhBvh(c->scene, set, o);
  std::vector<uint8_t> before = Answers(tree, *c, c->eval);
  absl::StatusOr<RefineStats> s = RotateByExactCost(tree, c->scene, c->train);
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_LE(s->steps_after, s->steps_before);
  EXPECT_EQ(s->steps_after, StoredSteps(tree, c->scene, c->train));
  if (s->nodes_changed > 0) EXPECT_LT(s->steps_after, s->steps_before) << "kept only when strictly cheaper";
  absl::Status valid = ValidateBvh(tree, c->scene);
  EXPECT_TRUE(valid.ok()) << valid;
  EXPECT_EQ(Answers(tree, *c, c->eval), before) << "rotations change the work, not the answer";
  // And through the builder, which rotates then refines by default.
  SrdhBuildStats st;
  o.rotate = o.refine = true;
  Bvh built = *BuildSrdhBvh(c->scene, set, o, &st);
  EXPECT_LE(st.steps_refined, st.steps_built);
  EXPECT_EQ(st.steps_refined, StoredSteps(built, c->scene, c->train));
  EXPECT_TRUE(ValidateBvh(built, c->scene).ok());
  std::printf("%s: rotations %llu, training steps %llu -> %llu; built %llu -> rotated and refined %llu in %.1f ms\n",
              GetParam().c_str(), (unsigned long long)s->nodes_changed, (unsigned long long)s->steps_before,
              (unsigned long long)s->steps_after, (unsigned long long)st.steps_built, (unsigned long long)st.steps_refined,
              st.refine_ms);
}

INSTANTIATE_TEST_SUITE_P(AllScenes, RefineTest, ::testing::ValuesIn(srdh::testing::AllSceneNames()), [](const auto& info) {
  std::string n = info.param;
  for (char& ch : n)
    if (ch == '-') ch = '_';
  return n;
});

TEST(RefineTest, LeftRightOnlyStoresNoDirectionalOrder) {
  std::unique_ptr<Case> c = Load(srdh::testing::BundledScenes() + "/room");
  Bvh tree = c->sah;
  StoreOrder(tree, Kernel::kLeftFirst);
  ASSERT_TRUE(RefineOrders(tree, c->scene, c->train, {.all_kernels = false}).ok());
  for (const Node& n : tree.nodes)
    if (!n.IsLeaf()) EXPECT_LE(n.order, static_cast<uint8_t>(Kernel::kRightFirst));
}

TEST(RefineTest, RotationsHonourMinRaysAndCancel) {
  std::unique_ptr<Case> c = Load(srdh::testing::BundledScenes() + "/room");
  Bvh tree = c->sah;
  StoreOrder(tree, Kernel::kLeftFirst);
  absl::StatusOr<RefineStats> none = RotateByExactCost(tree, c->scene, c->train, {.min_rays = 1 << 30});
  ASSERT_TRUE(none.ok());
  EXPECT_EQ(none->nodes_changed, 0u) << "no node is reached by that many rays";
  EXPECT_EQ(none->steps_after, none->steps_before);
  std::atomic<bool> cancel{true};
  EXPECT_EQ(RotateByExactCost(tree, c->scene, c->train, {.cancel = &cancel}).status().code(), absl::StatusCode::kCancelled);
}

TEST(RefineTest, RefusesTreesWithoutStoredOrdersAndHonoursCancel) {
  std::unique_ptr<Case> c = Load(srdh::testing::BundledScenes() + "/room");
  Bvh tree = c->sah;
  for (Node& n : tree.nodes)
    if (!n.IsLeaf()) n.order = static_cast<uint8_t>(Kernel::kRandom);
  EXPECT_EQ(RefineOrders(tree, c->scene, c->train).status().code(), absl::StatusCode::kInvalidArgument);
  StoreOrder(tree, Kernel::kLeftFirst);
  std::atomic<bool> cancel{true};
  EXPECT_EQ(RefineOrders(tree, c->scene, c->train, {.cancel = &cancel}).status().code(), absl::StatusCode::kCancelled);
}

}  // namespace
}  // namespace srdh
