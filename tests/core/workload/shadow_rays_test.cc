// Shadow-ray generation from a view.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cmath>

#include "core/bvh/sah_builder.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/trace/trace.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;

struct Generated {
  Scene scene;
  Bvh bvh;
  View view;
  ShadowRaySet set;
  double occluded_fraction = 0;
};

Generated Generate(const std::string& dir, int res) {
  Generated g;
  g.scene = *LoadScene(dir);
  g.bvh = *BuildSahBvh(g.scene);
  g.view = *LoadView(dir + "/view.json");
  g.set = *GenerateShadowRays(g.scene, g.bvh, g.view, {.resolution = res});
  std::vector<uint8_t> occ(g.set.rays.size());
  TraceStats st = TraceOccluded(g.bvh, g.scene, g.set.rays, {}, occ.data());
  g.occluded_fraction = double(st.occluded) / st.rays;
  return g;
}

TEST(ShadowRaysTest, OneValidRayPerLightPerHitPixel) {
  Generated g = Generate(srdh::testing::BundledScenes() + "/courtyard", 48);
  ASSERT_EQ(g.view.lights.size(), 2u);  // directional + environment
  EXPECT_EQ(g.set.rays.size(), g.set.primary_hits * 2);
  EXPECT_GT(g.set.primary_hits, 48u * 48 / 3);
  EXPECT_TRUE(ValidateRays(g.set.rays).ok());
  for (size_t i = 0; i < g.set.rays.size(); ++i) {
    const Ray& r = g.set.rays[i];
    EXPECT_NEAR(Length(r.dir), 1.0f, 1e-5f);
    EXPECT_TRUE(std::isinf(r.tmax));  // directional and environment lights are at infinity
    EXPECT_LT(g.set.pixel_of_ray[i], 48u * 48);
    if (i % 2 == 0) {
      // Within the sun's 0.27 degree cone around its direction.
      Vec3 sun = Normalize(Vec3{0.3f, 0.9f, 0.3f});
      EXPECT_GT(Dot(r.dir, sun), std::cos(0.28f * 3.14159265f / 180));
    }
  }
}

TEST(ShadowRaysTest, PointAndQuadRaysStopShortOfTheLight) {
  Generated g = Generate(srdh::testing::BundledScenes() + "/room", 32);
  ASSERT_EQ(g.view.lights[0].type, Light::Type::kQuad);
  const Light& quad = g.view.lights[0];
  for (size_t i = 0; i < g.set.rays.size(); i += 2) {
    const Ray& r = g.set.rays[i];
    ASSERT_TRUE(std::isfinite(r.tmax));
    Vec3 end = r.org + r.dir * (r.tmax / (1.0f - 1e-4f));  // the sampled light point
    EXPECT_NEAR(end.x, quad.corner.x, 1e-3f);               // on the quad's plane x = 24
    EXPECT_GE(end.y, quad.corner.y - 1e-3f);
    EXPECT_LE(end.y, quad.corner.y + quad.edge2.y + 1e-3f);
  }
}

TEST(ShadowRaysTest, OcclusionMatchesTheScenesDesign) {
  std::string dir = srdh::testing::BundledScenes();
  EXPECT_GT(Generate(dir + "/room", 64).occluded_fraction, 0.8);       // lit through a window
  EXPECT_LT(Generate(dir + "/courtyard", 64).occluded_fraction, 0.3);  // open
  double foliage = Generate(dir + "/foliage", 64).occluded_fraction;
  EXPECT_GT(foliage, 0.2);
  EXPECT_LT(foliage, 0.9);
}

TEST(ShadowRaysTest, ScaledRoomsGiveTheSameAnswers) {
  std::string dir = srdh::testing::BundledScenes();
  double base = Generate(dir + "/room", 64).occluded_fraction;
  EXPECT_NEAR(Generate(dir + "/room-tiny", 64).occluded_fraction, base, 0.005);
  EXPECT_NEAR(Generate(dir + "/room-huge", 64).occluded_fraction, base, 0.005);
  // At 1e7 the offset must exceed float32's spacing (1.0), so origins move farther.
  EXPECT_NEAR(Generate(dir + "/room-far", 64).occluded_fraction, base, 0.1);
}

TEST(ShadowRaysTest, MatchesTheReferenceOccludedFractionOnSharedScenes) {
  SRDH_NEED_SHARED_SCENES();
  // The shared scenes' README gives each scene's occluded fraction at 256x256; at 64x64
  // with our own light samples it must be close.
  const std::map<std::string, double> expected = {{"bedroom", 0.972}, {"classroom", 0.953},
                                                  {"staircase", 0.506}, {"stanford-bunny", 0.267}};
  for (const auto& [name, fraction] : expected)
    EXPECT_NEAR(Generate(srdh::testing::SharedScenes() + "/" + name, 64).occluded_fraction, fraction, 0.03) << name;
}

TEST(ShadowRaysTest, OffsetClearsFloatSpacingFarFromTheOrigin) {
  Vec3 p{1e7f, 5.0f, 1e7f};
  Vec3 o = OffsetOrigin(p, {1, 0, 0}, 20.0f);
  EXPECT_GT(o.x, p.x);                   // moved at least one ulp (1.0 at 1e7)
  EXPECT_EQ(o.y, p.y);
  Vec3 near = OffsetOrigin({1, 1, 1}, {0, 0, -1}, 1.0f);
  EXPECT_NEAR(near.z, 1 - 1e-4f, 1e-6f);  // the fixtures' 1e-4 of the diagonal dominates
}

TEST(ViewTest, BadViewsNameTheField) {
  auto err = [](const std::string& text) { return std::string(ParseView(text, "v.json").status().message()); };
  EXPECT_THAT(err("{"), HasSubstr("not valid JSON"));
  EXPECT_THAT(err(R"({"lights": []})"), HasSubstr("camera"));
  EXPECT_THAT(err(R"({"camera": {"eye": [0,0], "target": [0,0,1], "vfov_deg": 40}, "lights": [{"type":"point","position":[0,0,0]}]})"),
              HasSubstr("camera.eye"));
  EXPECT_THAT(err(R"({"camera": {"eye": [0,0,0], "target": [0,0,1], "vfov_deg": 40}, "lights": [{"type":"spot"}]})"),
              HasSubstr("lights[0].type: unknown light type 'spot'"));
  EXPECT_THAT(err(R"({"camera": {"eye": [0,0,0], "target": [0,0,1], "vfov_deg": 400}, "lights": [{"type":"environment"}]})"),
              HasSubstr("vfov_deg"));
}

}  // namespace
}  // namespace srdh
