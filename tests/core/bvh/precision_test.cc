// Precision: closed meshes that no ray from inside may leave, at scales from 1e-6 to 1e6 and
// offsets up to 1e7; FAST (Moller-Trumbore) against ROBUST (watertight) on every layout and
// SIMD path, and Embree in both its modes. Plus rays that once leaked.
#include <gtest/gtest.h>
#include <pmmintrin.h>
#include <xmmintrin.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <map>
#include <random>
#include <string>

#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/embree/embree_scene.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/trace/trace.h"
#include "closed_meshes.h"
#include "ref_fixture.h"
#include "test_env.h"

namespace srdh {
namespace {

using namespace srdh::testing;

size_t Leaks(const std::vector<uint8_t>& occ) {
  size_t n = 0;
  for (uint8_t o : occ) n += !o;
  return n;
}

TEST(PrecisionTest, RobustLetsNoRayOutOfAClosedMeshOnAnyLayout) {
  std::vector<Placement> placements = LeakPlacements();
  size_t total = 0, fast_leaks = 0, embree_fast_leaks = 0, embree_robust_leaks = 0;
  for (const Mesh& mesh : {Icosphere(3), TiledCube(12)}) {
    for (const Placement& p : placements) {
      Scene scene = Place(mesh, p.scale, p.offset);
      ASSERT_TRUE(scene.Validate().ok());
      Bvh bvh = *BuildSahBvh(scene);
      Wide4Bvh w4 = *CollapseBvh<4>(bvh, Kernel::kFrontToBack);
      Wide8Bvh w8 = *CollapseBvh<8>(bvh, Kernel::kFrontToBack);
      std::vector<Ray> rays = RaysFromInside(scene, p.scale, p.offset, 7);
      std::vector<uint8_t> occ(rays.size());
      std::string where = mesh.name + " scale " + std::to_string(p.scale) + " offset " + std::to_string(p.offset);
      TraceOccluded(bvh, scene, rays, {.precision = Precision::kRobust}, occ.data());
      EXPECT_EQ(Leaks(occ), 0u) << where << ": binary ROBUST";
      for (SimdPath path : SupportedSimdPaths()) {
        TraceOccluded(w4, scene, rays, {.simd = path, .precision = Precision::kRobust}, occ.data());
        EXPECT_EQ(Leaks(occ), 0u) << where << ": wide4 ROBUST " << SimdPathName(path);
        TraceOccluded(w8, scene, rays, {.simd = path, .precision = Precision::kRobust}, occ.data());
        EXPECT_EQ(Leaks(occ), 0u) << where << ": wide8 ROBUST " << SimdPathName(path);
      }
      TraceOccluded(bvh, scene, rays, {}, occ.data());
      size_t fast = Leaks(occ);
      auto fast_embree = *EmbreeScene::Create(scene, {.robust = false});
      auto robust_embree = *EmbreeScene::Create(scene, {.robust = true});
      fast_embree->Occluded(rays, EmbreeVariant::kOccluded1, occ.data());
      size_t ef = Leaks(occ);
      robust_embree->Occluded(rays, EmbreeVariant::kOccluded1, occ.data());
      size_t er = Leaks(occ);
      std::printf("%-40s %6zu rays: leaks FAST %4zu, ROBUST 0, Embree fast %4zu, Embree robust %zu\n", where.c_str(), rays.size(),
                  fast, ef, er);
      EXPECT_LE(fast, ef) << where << ": FAST lets out no more than Embree's fast mode";
      total += rays.size(), fast_leaks += fast, embree_fast_leaks += ef, embree_robust_leaks += er;
    }
  }
  std::printf("per million rays: FAST %.0f, ROBUST 0, Embree fast %.0f, Embree robust %.0f (%zu rays)\n", 1e6 * fast_leaks / total,
              1e6 * embree_fast_leaks / total, 1e6 * embree_robust_leaks / total, total);
  EXPECT_LT(1e6 * fast_leaks / total, 1000.0) << "FAST's edge margin closes nearly every gap (249 per million when measured)";
}

TEST(PrecisionTest, FlushToZeroIsRestoredAfterTracing) {
  Scene scene = *LoadScene(srdh::testing::BundledScenes() + "/room");
  Bvh bvh = *BuildSahBvh(scene);
  Wide8Bvh w8 = *CollapseBvh<8>(bvh, Kernel::kFrontToBack);
  std::vector<Ray> rays(2000, Ray{{0.5f, 0.5f, 0.5f}, 0, {0.3f, 1, 0.2f}, 100});
  std::vector<uint8_t> occ(rays.size());
  const unsigned int before = _mm_getcsr();
  ASSERT_EQ(before & (_MM_FLUSH_ZERO_MASK | _MM_DENORMALS_ZERO_MASK), 0u) << "a test thread starts with denormals on";
  TraceOccluded(bvh, scene, rays, {.threads = 1}, occ.data());
  EXPECT_EQ(_mm_getcsr(), before) << "binary, on the calling thread";
  TraceOccluded(w8, scene, rays, {.threads = 1, .precision = Precision::kRobust}, occ.data());
  EXPECT_EQ(_mm_getcsr(), before) << "wide, on the calling thread";
  volatile float tiny = 1e-39f;  // a denormal: still one after tracing
  EXPECT_GT(tiny * 1.0f, 0.0f);
}

/// Three bedroom shadow rays (32-byte records, hex, as in a .rays file) that were reported
/// as called free by our traversal while Embree in both modes calls them occluded. On this code
/// every tree, order, layout, SIMD path and precision calls them occluded; ray 2's nearest hit
/// lies 7e-6 (barycentric) from an edge, where FAST misses that triangle and finds its neighbour.
TEST(PrecisionTest, BedroomRaysOnceReportedFreeAreOccludedEverywhere) {
  SRDH_NEED_SHARED_SCENES();
  const char* hex[] = {"0aff07c038549a3f5d13163f00000000e8d7623f3b9d443e48fbd7be7b988c40",
                       "d5082a3e4a0cea3e47cadc3e00000000d7dbe03e186a143ff7b12fbf84611e40",
                       "087be7bf7d44d63d0677913f00000000c4fc3c3f5ab2a83ea6ae16bffbab8240"};
  std::vector<Ray> rays;
  for (const char* h : hex) {
    uint8_t b[32];
    for (int i = 0; i < 32; ++i) b[i] = static_cast<uint8_t>(std::stoi(std::string(h + 2 * i, 2), nullptr, 16));
    Ray r;
    std::memcpy(&r, b, sizeof r);
    rays.push_back(r);
  }
  Scene scene = *LoadScene(srdh::testing::SharedScenes() + "/bedroom");
  Bvh bvh = *BuildSahBvh(scene);
  auto embree = *EmbreeScene::Create(scene, {.robust = false});
  std::vector<uint8_t> occ(rays.size());
  embree->Occluded(rays, EmbreeVariant::kOccluded1, occ.data());
  EXPECT_EQ(Leaks(occ), 0u) << "Embree's fast mode";
  for (Precision precision : {Precision::kFast, Precision::kRobust})
    for (Kernel k : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront, Kernel::kRandom}) {
      TraceOccluded(bvh, scene, rays, {.kernel = k, .precision = precision}, occ.data());
      EXPECT_EQ(Leaks(occ), 0u) << KernelName(k) << " binary, precision " << static_cast<int>(precision);
      if (k == Kernel::kRandom) continue;
      Wide4Bvh w4 = *CollapseBvh<4>(bvh, k);
      Wide8Bvh w8 = *CollapseBvh<8>(bvh, k);
      for (SimdPath path : SupportedSimdPaths()) {
        TraceOccluded(w4, scene, rays, {.simd = path, .precision = precision}, occ.data());
        EXPECT_EQ(Leaks(occ), 0u) << KernelName(k) << " wide4 " << SimdPathName(path);
        TraceOccluded(w8, scene, rays, {.simd = path, .precision = precision}, occ.data());
        EXPECT_EQ(Leaks(occ), 0u) << KernelName(k) << " wide8 " << SimdPathName(path);
      }
    }
}

/// ROBUST agrees with the reference answers wherever a ray is not ambiguous, and the wide
/// layouts give exactly the binary tree's ROBUST answers.
class PrecisionSceneTest : public ::testing::TestWithParam<std::string> {};

TEST_P(PrecisionSceneTest, RobustMatchesTheReferenceAndEveryLayoutAgrees) {
  SRDH_NEED_SCENE(GetParam());
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture(GetParam());
  Scene scene = *LoadScene(f.dir);
  Bvh bvh = *BuildSahBvh(scene);
  std::vector<uint8_t> binary(f.rays.size()), wide(f.rays.size());
  TraceOccluded(bvh, scene, f.rays, {.precision = Precision::kRobust}, binary.data());
  EXPECT_EQ(f.WrongAnswers(binary), 0u);
  Wide8Bvh w8 = *CollapseBvh<8>(bvh, Kernel::kFrontToBack);
  Wide4Bvh w4 = *CollapseBvh<4>(bvh, Kernel::kFrontToBack);
  for (SimdPath path : SupportedSimdPaths()) {
    TraceOccluded(w8, scene, f.rays, {.simd = path, .precision = Precision::kRobust}, wide.data());
    EXPECT_EQ(wide, binary) << "wide8 " << SimdPathName(path);
    TraceOccluded(w4, scene, f.rays, {.simd = path, .precision = Precision::kRobust}, wide.data());
    EXPECT_EQ(wide, binary) << "wide4 " << SimdPathName(path);
  }
}

INSTANTIATE_TEST_SUITE_P(AllScenes, PrecisionSceneTest, ::testing::ValuesIn(srdh::testing::AllSceneNames()), [](const auto& info) {
  std::string n = info.param;
  for (char& ch : n)
    if (ch == '-') ch = '_';
  return n;
});

}  // namespace
}  // namespace srdh
