// The occluder split: which triangles PickOccluders chooses and when none pays, and the SRDH
// build with it: valid trees, the same answers, the split where the rays concentrate.
#include <gtest/gtest.h>

#include "core/bvh/sah_builder.h"
#include "core/embree/embree_scene.h"
#include "core/scene/loaders.h"
#include "core/srdh/occluders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/workload/shadow_rays.h"
#include "test_env.h"

namespace srdh {
namespace {

/// Hits from per-ray lists of triangles.
RayHits HitsOf(const std::vector<std::vector<uint32_t>>& per_ray) {
  RayHits h;
  for (const auto& ts : per_ray) {
    h.triangles.insert(h.triangles.end(), ts.begin(), ts.end());
    h.offsets.push_back(h.triangles.size());
  }
  return h;
}

std::vector<uint32_t> Iota(uint32_t n) {
  std::vector<uint32_t> v(n);
  for (uint32_t i = 0; i < n; ++i) v[i] = i;
  return v;
}

TEST(PickOccludersTest, HeaviestOccludersFirstWhileTheyPay) {
  // 100 rays: triangle 5 stops 60, triangle 7 stops 30 (10 of them also hit 5), each of the
  // other 10 rays hits a triangle of its own.
  std::vector<std::vector<uint32_t>> per_ray(100);
  for (uint32_t r = 0; r < 60; ++r) per_ray[r].push_back(5);
  for (uint32_t r = 50; r < 80; ++r) per_ray[r].push_back(7);
  for (uint32_t r = 90; r < 100; ++r) per_ray[r].push_back(100 + r);
  const RayHits hits = HitsOf(per_ray);
  const std::vector<uint32_t> rays = Iota(100);
  const OccluderPick pick = PickOccluders(rays, hits, 1024, [](uint32_t) { return true; });
  ASSERT_EQ(pick.triangles, (std::vector<uint32_t>{5, 7}));  // a triangle of one ray pays nothing
  EXPECT_EQ(pick.rays_stopped, 80u);
  // gain = 80 (log2(1024) + 1) - 100 (c_b + 2 c_p)
  EXPECT_FLOAT_EQ(pick.gain, 80.0f * 11 - 100.0f * 3);
}

TEST(PickOccludersTest, NothingWhenNoTriangleStopsEnough) {
  std::vector<std::vector<uint32_t>> per_ray(100);
  for (uint32_t r = 0; r < 100; ++r) per_ray[r].push_back(r % 20);  // 5 rays each
  const RayHits hits = HitsOf(per_ray);
  const std::vector<uint32_t> rays = Iota(100);
  // 5 rays * (log2(64) + 1) = 35 < 100 (c_b + c_p): not even the best one pays its own test.
  EXPECT_TRUE(PickOccluders(rays, hits, 64, [](uint32_t) { return true; }).triangles.empty());
  // Triangles outside the node do not count, and a ray set with no hits gives nothing.
  std::vector<std::vector<uint32_t>> heavy(100, std::vector<uint32_t>{3});
  const RayHits all_three = HitsOf(heavy);
  EXPECT_EQ(PickOccluders(rays, all_three, 64, [](uint32_t) { return true; }).triangles, (std::vector<uint32_t>{3}));
  EXPECT_TRUE(PickOccluders(rays, all_three, 64, [](uint32_t t) { return t != 3; }).triangles.empty());
  EXPECT_TRUE(PickOccluders(rays, HitsOf(std::vector<std::vector<uint32_t>>(100)), 64, [](uint32_t) { return true; }).triangles.empty());
  // A node of one triangle cannot be split.
  EXPECT_TRUE(PickOccluders(rays, all_three, 1, [](uint32_t) { return true; }).triangles.empty());
}

TEST(PickOccludersTest, EachTriangleMustStopItsMinimumOfNewRays) {
  // 40 rays on triangle 1, 3 more on triangle 2: with a minimum of 4 new rays, 2 is left out
  // even where it would pay by the estimate.
  std::vector<std::vector<uint32_t>> per_ray(43);
  for (uint32_t r = 0; r < 40; ++r) per_ray[r].push_back(1);
  for (uint32_t r = 40; r < 43; ++r) per_ray[r].push_back(2);
  const RayHits hits = HitsOf(per_ray);
  const std::vector<uint32_t> rays = Iota(43);
  EXPECT_EQ(PickOccluders(rays, hits, 1 << 20, [](uint32_t) { return true; }).triangles, (std::vector<uint32_t>{1}));
  EXPECT_EQ(PickOccluders(rays, hits, 1 << 20, [](uint32_t) { return true; }, {.min_rays_per_triangle = 3}).triangles,
            (std::vector<uint32_t>{1, 2}));
}

TEST(OccluderSplitTest, BuildKeepsAnswersAndSplitsWhereRaysConcentrate) {
  const std::string dir = srdh::testing::BundledScenes() + "/room";
  Scene scene = *LoadScene(dir);
  Bvh sah = *BuildSahBvh(scene);
  auto embree = *EmbreeScene::Create(scene, {.robust = true, .context_filter = true});
  const View view = *LoadView(dir + "/view.json");
  RaySet set;
  set.rays = GenerateShadowRays(scene, sah, view, {.resolution = 32, .seed = 7})->rays;
  set.hits = *AllHitsEmbree(*embree, set.rays);
  const std::vector<Ray> eval = GenerateShadowRays(scene, sah, view, {.resolution = 64, .seed = 2})->rays;
  std::vector<uint8_t> want(eval.size());
  embree->Occluded(eval, EmbreeVariant::kOccluded1, want.data());
  for (bool occluders : {false, true}) {
    SCOPED_TRACE(occluders ? "occluders" : "planes");
    SrdhBuildOptions o;
    o.occluders = occluders;
    SrdhBuildStats st;
    Bvh tree = *BuildSrdhBvh(scene, set, o, &st);
    ASSERT_TRUE(ValidateBvh(tree, scene).ok());
    if (occluders) {
      EXPECT_GT(st.occluder_nodes, 0u);
      EXPECT_GE(st.occluder_triangles, st.occluder_nodes);
    } else {
      EXPECT_EQ(st.occluder_nodes, 0u);
    }
    std::vector<uint8_t> got(eval.size());
    TraceOccluded(tree, scene, eval, {.kernel = Kernel::kStored}, got.data());
    EXPECT_EQ(got, want);
  }
}

}  // namespace
}  // namespace srdh
