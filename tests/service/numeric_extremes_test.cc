// Numerical extremes against a real server, on every configuration a query can name (the SAH
// tree on each layout and Embree, each precision): a far triangle that must not change the
// answers about the rest of the scene, geometry beyond the range rays are held to, ray
// directions down to float's smallest denormal, and a scene so small that ordinary rays start
// beyond float's range in its frame.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <array>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "client/client.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;

constexpr float kInf = std::numeric_limits<float>::infinity();

/// The unit cube [0,1]^3 as 12 triangles, scaled by `scale`, and `extra` triangles after it.
struct Mesh {
  std::vector<float> positions;
  std::vector<uint32_t> indices;
};
Mesh Cube(float scale) {
  Mesh m;
  for (int i = 0; i < 8; ++i) {
    m.positions.push_back(scale * (i & 1));
    m.positions.push_back(scale * ((i >> 1) & 1));
    m.positions.push_back(scale * ((i >> 2) & 1));
  }
  const uint32_t faces[6][4] = {{0, 1, 3, 2}, {4, 5, 7, 6}, {0, 1, 5, 4}, {2, 3, 7, 6}, {0, 2, 6, 4}, {1, 3, 7, 5}};
  for (const auto& f : faces) {
    for (uint32_t k : {f[0], f[1], f[2], f[0], f[2], f[3]}) m.indices.push_back(k);
  }
  return m;
}
void AddTriangle(Mesh& m, float x, float y, float z) {
  uint32_t base = static_cast<uint32_t>(m.positions.size() / 3);
  for (float p : {x, y, z, x + 1, y, z, x, y + 1, z}) m.positions.push_back(p);
  for (uint32_t k = 0; k < 3; ++k) m.indices.push_back(base + k);
}

std::string Rays(const std::vector<std::array<float, 8>>& rays) {
  return std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * 32);
}

struct Config {
  v1::Tree tree;
  v1::Layout layout;
  v1::Precision precision;
  std::string Name() const {
    return absl::StrCat(v1::Tree_Name(tree), "/", v1::Layout_Name(layout), "/", v1::Precision_Name(precision));
  }
};
std::vector<Config> EveryConfig() {
  std::vector<Config> out;
  for (v1::Precision p : {v1::PRECISION_FAST, v1::PRECISION_ROBUST}) {
    for (v1::Layout l : {v1::LAYOUT_BINARY, v1::LAYOUT_WIDE, v1::LAYOUT_STREAM}) out.push_back({v1::TREE_SAH, l, p});
    out.push_back({v1::TREE_EMBREE, v1::LAYOUT_DEFAULT, p});
    out.push_back({v1::TREE_AUTO, v1::LAYOUT_DEFAULT, p});
  }
  return out;
}

/// How many of `rays` each configuration finds occluded.
void ExpectOccludedEverywhere(client::Client& c, const std::string& id, const std::string& rays, uint64_t want) {
  for (const Config& k : EveryConfig()) {
    auto r = c.Occluded(id, rays, k.tree, v1::KERNEL_FRONT_TO_BACK, false, k.layout, k.precision);
    ASSERT_TRUE(r.ok()) << k.Name() << ": " << r.status();
    EXPECT_EQ(r->occluded_count(), want) << k.Name();
  }
}

/// 1,024 rays from below the cube (of side `scale`) straight up into its bottom face.
std::string RaysIntoTheCube(float scale) {
  std::vector<std::array<float, 8>> rays;
  for (int i = 0; i < 32; ++i)
    for (int j = 0; j < 32; ++j) rays.push_back({scale * (i + 0.5f) / 32, scale * (j + 0.5f) / 32, -scale, 0, 0, 0, scale, 2});
  return Rays(rays);
}

class NumericExtremesTest : public ::testing::Test {
 protected:
  TempDir dir;
  ServerProcess server{dir / "data", {"--auto-rebuild", "false"}};
  client::Client c{server.Address()};
};

TEST_F(NumericExtremesTest, AFarTriangleDoesNotChangeTheAnswersAboutTheRest) {
  ASSERT_TRUE(server.ok()) << server.Log();
  // Just past 2^60: the scene is stored scaled down, by 2^-1 only, so the cube keeps its
  // precision and every configuration finds all 1,024 hits, as Embree does.
  Mesh m = Cube(1);
  AddTriangle(m, 1.7e18f, 0, 0);
  auto info = c.UploadMesh(m.positions, m.indices, "far triangle");
  ASSERT_TRUE(info.ok()) << info.status();
  bool half = false;
  for (const std::string& ch : info->choices()) half |= absl::StrContains(ch, "scale 2^-1;");
  EXPECT_TRUE(half) << "GetScene.choices names the frame: " << ::testing::PrintToString(info->choices());
  ExpectOccludedEverywhere(c, info->scene_id(), RaysIntoTheCube(1), 1024);
  auto hits = c.Intersect(info->scene_id(), RaysIntoTheCube(1));
  ASSERT_TRUE(hits.ok()) << hits.status();
  const float* t = reinterpret_cast<const float*>(hits->t().data());
  for (int i = 0; i < 1024; ++i) ASSERT_NEAR(t[i], 1.0f, 1e-6f) << "ray " << i;

  // Beyond the range rays are held to: refused at upload, naming the vertex.
  for (float far : {2.3e18f, 1.8e19f, 1e38f}) {
    Mesh beyond = Cube(1);
    AddTriangle(beyond, far, 0, 0);
    auto r = c.UploadMesh(beyond.positions, beyond.indices, "beyond");
    ASSERT_FALSE(r.ok()) << far;
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
    EXPECT_THAT(std::string(r.status().message()), HasSubstr("vertex 8 has a coordinate beyond +-1.844e18")) << far;
  }
}

TEST_F(NumericExtremesTest, TinyDirectionsAreAnsweredRightOnEveryConfiguration) {
  ASSERT_TRUE(server.ok()) << server.Log();
  Mesh m = Cube(1);
  auto info = c.UploadMesh(m.positions, m.indices, "cube");
  ASSERT_TRUE(info.ok()) << info.status();
  // Origin (0.3, 0.6, -1), direction (0, 0, d): the bottom face at t = 1/d. Down to the
  // smallest denormal; tmax inf, and tmax just past the hit.
  for (float d : {1e-30f, 1e-37f, 1e-38f, 1e-40f, 1e-45f}) {
    SCOPED_TRACE(d);
    const float t_hit = 1.0f / d;  // inf for the denormals: their hit lies beyond float's t
    std::vector<std::array<float, 8>> rays = {{0.3f, 0.6f, -1, 0, 0, 0, d, kInf}};
    if (std::isfinite(t_hit)) {
      rays.push_back({0.3f, 0.6f, -1, 0, 0, 0, d, 1.01f * t_hit});
      rays.push_back({0.3f, 0.6f, -1, 0, 0, 0, d, 0.99f * t_hit});  // ends short: not occluded
    }
    auto want = std::isfinite(t_hit) ? 2u : 1u;
    ExpectOccludedEverywhere(c, info->scene_id(), Rays(rays), want);
    auto hits = c.Intersect(info->scene_id(), Rays({rays[0]}));
    if (std::isfinite(t_hit)) {
      ASSERT_TRUE(hits.ok()) << hits.status();
      float t;
      std::memcpy(&t, hits->t().data(), 4);
      EXPECT_NEAR(t / t_hit, 1.0, 1e-6);
    } else {
      ASSERT_FALSE(hits.ok());
      EXPECT_EQ(hits.status().code(), absl::StatusCode::kInvalidArgument);
      EXPECT_THAT(std::string(hits.status().message()), HasSubstr("ray 0: its closest hit lies at t ="));
    }
  }
}

TEST_F(NumericExtremesTest, ASceneOfExtent1e40AnswersOrdinaryRays) {
  ASSERT_TRUE(server.ok()) << server.Log();
  const float s = 1e-40f;  // a denormal: the positions keep only a few bits, exactly scaled
  Mesh m = Cube(s);
  auto info = c.UploadMesh(m.positions, m.indices, "speck");
  ASSERT_TRUE(info.ok()) << info.status();
  // Ordinary rays, from an ordinary distance, that pass it by: answered, as misses.
  std::vector<std::array<float, 8>> by;
  for (int i = 0; i < 16; ++i) by.push_back({0.3f + i, 0.6f, -1, 0, 0, 0, 1, kInf});
  ExpectOccludedEverywhere(c, info->scene_id(), Rays(by), 0);
  auto hits = c.Intersect(info->scene_id(), Rays(by));
  ASSERT_TRUE(hits.ok()) << hits.status();
  ASSERT_EQ(hits->triangle().size(), 16u * 4);
  for (int i = 0; i < 16; ++i) {
    uint32_t tri;
    std::memcpy(&tri, hits->triangle().data() + 4 * i, 4);
    EXPECT_EQ(tri, 0xffffffffu) << "ray " << i << " is a miss";
  }
  // Rays at its own scale still hit it.
  std::vector<std::array<float, 8>> near;
  for (int i = 0; i < 4; ++i) near.push_back({s * 0.5f, s * 0.5f, -s, 0, 0.1f * i, 0, 1, kInf});
  ExpectOccludedEverywhere(c, info->scene_id(), Rays(near), 4);
  // One aimed at it from an ordinary distance cannot be traced in float: refused by name.
  auto aimed = c.Occluded(info->scene_id(), Rays({{0, 0, -1, 0, 0, 0, 1, kInf}}));
  ASSERT_FALSE(aimed.ok());
  EXPECT_EQ(aimed.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(aimed.status().message()), HasSubstr("ray 0: starts beyond float's range in the scene's frame"));
}

}  // namespace
}  // namespace srdh
