// The all-hits pass and the SRDH tree: answers, invariants, cost against the SAH tree,
// and degenerate ray sets.
#include <gtest/gtest.h>

#include <memory>

#include "core/bvh/sah_builder.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "test_env.h"

namespace srdh {
namespace {

struct Loaded {
  Scene scene;
  Bvh sah;
  std::unique_ptr<EmbreeScene> embree;
  std::vector<Ray> ref_rays;  ///< ref64.rays, shared scenes only
  std::vector<uint8_t> ref_occ, dont_care;
};

std::unique_ptr<Loaded> Load(const std::string& dir, bool shared) {
  auto l = std::make_unique<Loaded>();
  l->scene = *LoadScene(dir);
  l->sah = *BuildSahBvh(l->scene);
  l->embree = *EmbreeScene::Create(l->scene, {.robust = true, .context_filter = true});
  if (shared) {
    l->ref_rays = *ReadRaysFile(dir + "/ref64.rays");
    l->ref_occ = *ReadOccFile(dir + "/ref64.occ");
    l->dont_care = *ReadFileBytes(dir + "/ref64.dc");
  }
  return l;
}

std::vector<Ray> ViewRays(const Loaded& l, const std::string& dir, int res) {
  View view = *LoadView(dir + "/view.json");
  return GenerateShadowRays(l.scene, l.sah, view, {.resolution = res})->rays;
}

RaySet Train(const Loaded& l, std::vector<Ray> rays) {
  RaySet set;
  set.rays = std::move(rays);
  set.hits = *AllHitsEmbree(*l.embree, set.rays);
  return set;
}

Bvh BuildSrdh(const Loaded& l, const RaySet& set, SrdhBuildOptions o = {}, SrdhBuildStats* stats = nullptr) {
  o.fallback_kernel = BestSahKernel(l.sah, l.scene, set.rays);
  absl::StatusOr<Bvh> bvh = BuildSrdhBvh(l.scene, set, o, stats);
  EXPECT_TRUE(bvh.ok()) << bvh.status();
  absl::Status valid = ValidateBvh(*bvh, l.scene);
  EXPECT_TRUE(valid.ok()) << valid;
  return std::move(*bvh);
}

/// Our answers on the SRDH tree with stored kernels against Embree's (robust).
size_t DisagreementsWithEmbree(const Loaded& l, const Bvh& tree, const std::vector<Ray>& rays) {
  std::vector<uint8_t> ours(rays.size()), theirs(rays.size());
  TraceOccluded(tree, l.scene, rays, {.kernel = Kernel::kStored}, ours.data());
  l.embree->Occluded(rays, EmbreeVariant::kOccluded1, theirs.data());
  size_t n = 0;
  for (size_t i = 0; i < rays.size(); ++i) n += ours[i] != theirs[i];
  return n;
}

TEST(AllHitsTest, OursAndEmbreeRecordTheSameHits) {
  SRDH_NEED_SHARED_SCENES();
  std::string dir = srdh::testing::SharedScenes();
  for (const std::string& name : {std::string("living-room"), std::string("sponza-dabrovic")}) {
    auto l = Load(dir + "/" + name, true);
    RayHits ours = *AllHits(l->sah, l->scene, l->ref_rays);
    RayHits theirs = *AllHitsEmbree(*l->embree, l->ref_rays);
    ASSERT_EQ(ours.RayCount(), l->ref_rays.size());
    size_t differ = 0;
    for (size_t i = 0; i < ours.RayCount(); ++i) {
      auto a = ours.Of(i), b = theirs.Of(i);
      differ += !std::equal(a.begin(), a.end(), b.begin(), b.end());
      // A ray is occluded exactly when it has a hit (ambiguous rays aside).
      if (!l->dont_care[i]) {
        EXPECT_EQ(!a.empty(), l->ref_occ[i] == 1) << name << " ray " << i;
      }
    }
    EXPECT_LE(differ, ours.RayCount() / 1000) << name;
    EXPECT_GT(ours.triangles.size(), ours.RayCount() / 4) << "rays do hit several triangles";
  }
}

TEST(AllHitsTest, MemoryBoundIsEnforced) {
  SRDH_NEED_SHARED_SCENES();
  auto l = Load(srdh::testing::SharedScenes() + "/bedroom", true);
  absl::StatusOr<RayHits> hits = AllHits(l->sah, l->scene, l->ref_rays, {.max_hits = 100});
  ASSERT_EQ(hits.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(hits.status().message().find("100"), absl::string_view::npos);
}

class SrdhSharedTest : public ::testing::TestWithParam<std::string> {};

TEST_P(SrdhSharedTest, AnswersEqualEmbreeOnRef64) {
  SRDH_NEED_SHARED_SCENES();
  std::string dir = srdh::testing::SharedScenes() + "/" + GetParam();
  auto l = Load(dir, true);
  const RaySet set = Train(*l, ViewRays(*l, dir, 16));
  // Silent subtrees built afresh, and restricted from the SAH tree.
  for (const Bvh* sah : {static_cast<const Bvh*>(nullptr), static_cast<const Bvh*>(&l->sah)}) {
    SCOPED_TRACE(sah ? "restricted SAH subtrees" : "fresh SAH subtrees");
    SrdhBuildStats st;
    Bvh tree = BuildSrdh(*l, set, {.sah_tree = sah}, &st);
    if (sah) EXPECT_GT(st.restricted_subtrees, 0u);
    else EXPECT_EQ(st.restricted_subtrees, 0u);
    EXPECT_EQ(DisagreementsWithEmbree(*l, tree, l->ref_rays), 0u);
    std::vector<uint8_t> ours(l->ref_rays.size());
    TraceOccluded(tree, l->scene, l->ref_rays, {.kernel = Kernel::kStored}, ours.data());
    for (size_t i = 0; i < ours.size(); ++i)
      if (!l->dont_care[i]) {
        ASSERT_EQ(ours[i], l->ref_occ[i]) << "ray " << i;
      }
  }
  // With the occluder split beside the planes: the same answers.
  Bvh occluders = BuildSrdh(*l, set, {.occluders = true});
  EXPECT_EQ(DisagreementsWithEmbree(*l, occluders, l->ref_rays), 0u);
}

INSTANTIATE_TEST_SUITE_P(AllShared, SrdhSharedTest, ::testing::ValuesIn(srdh::testing::SharedSceneNames()),
                         [](const auto& info) {
                           std::string n = info.param;
                           for (char& c : n) if (c == '-') c = '_';
                           return n;
                         });

TEST(SrdhCostTest, NoWorseThanSahFrontToBackOnItsTrainingRays) {
  SRDH_NEED_SHARED_SCENES();
  struct Case { std::string dir; bool shared; };
  std::vector<Case> cases = {{srdh::testing::BundledScenes() + "/room", false},
                             {srdh::testing::BundledScenes() + "/foliage", false},
                             {srdh::testing::SharedScenes() + "/bedroom", true},
                             {srdh::testing::SharedScenes() + "/sponza-dabrovic", true}};
  for (const Case& c : cases) {
    auto l = Load(c.dir, c.shared);
    RaySet set = Train(*l, ViewRays(*l, c.dir, 64));
    // The default build (exact miss weights). The area-ratio variant is measured in
    // tests/bench/RESULTS.md: it loses to SAH front-to-back on Sponza's own 64x64 rays.
    {
      Bvh tree = BuildSrdh(*l, set);
      std::vector<uint8_t> occ(set.rays.size());
      TraceStats srdh = TraceOccluded(tree, l->scene, set.rays, {.kernel = Kernel::kStored}, occ.data());
      TraceStats sah = TraceOccluded(l->sah, l->scene, set.rays, {.kernel = Kernel::kFrontToBack}, occ.data());
      // The cost model's units: c_b per step plus c_p per triangle test, both 1.
      uint64_t srdh_cost = srdh.counters.traversal_steps + srdh.counters.triangles_tested;
      uint64_t sah_cost = sah.counters.traversal_steps + sah.counters.triangles_tested;
      EXPECT_LE(srdh.counters.traversal_steps, sah.counters.traversal_steps) << c.dir;
      EXPECT_LE(srdh_cost, sah_cost) << c.dir;
      EXPECT_EQ(srdh.occluded, sah.occluded) << c.dir;
    }
  }
}

TEST(SrdhDegenerateTest, DegenerateRaySetsBuildValidTreesThatAnswerCorrectly) {
  SRDH_NEED_SHARED_SCENES();
  std::string dir = srdh::testing::SharedScenes() + "/sponza-dabrovic";
  auto l = Load(dir, true);
  std::vector<Ray> view = ViewRays(*l, dir, 32);
  std::vector<uint8_t> occ(view.size());
  l->embree->Occluded(view, EmbreeVariant::kOccluded1, occ.data());
  std::vector<Ray> occluded, free;
  for (size_t i = 0; i < view.size(); ++i) (occ[i] ? occluded : free).push_back(view[i]);
  ASSERT_FALSE(occluded.empty());
  ASSERT_FALSE(free.empty());
  std::map<std::string, std::vector<Ray>> sets = {
      {"empty", {}},
      {"one ray", {view[0]}},
      {"all unoccluded", free},
      {"all occluded", occluded},
      {"all identical", std::vector<Ray>(500, occluded[0])},
  };
  for (const auto& [what, rays] : sets) {
    SCOPED_TRACE(what);
    Bvh tree = BuildSrdh(*l, Train(*l, rays));
    EXPECT_EQ(DisagreementsWithEmbree(*l, tree, l->ref_rays), 0u);
    EXPECT_EQ(DisagreementsWithEmbree(*l, tree, view), 0u);
  }
}

TEST(SrdhOptionsTest, MismatchedRaySetIsAnError) {
  auto l = Load(srdh::testing::BundledScenes() + "/room", false);
  RaySet set;
  set.rays = {Ray{{0, 0, 0}, 0, {0, 0, 1}, 1}};  // no hits recorded
  absl::StatusOr<Bvh> bvh = BuildSrdhBvh(l->scene, set);
  EXPECT_EQ(bvh.status().code(), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace srdh
