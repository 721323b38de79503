// Precision: closed meshes that no ray from inside may leave, at scales from 1e-6 to 1e6 and
// offsets up to 1e7; FAST (Moller-Trumbore) against ROBUST (watertight) on every layout and
// SIMD path, and Embree in both its modes. Plus rays that once leaked.
#include <gtest/gtest.h>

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
#include "core/trace.h"
#include "ref_fixture.h"
#include "test_env.h"

namespace srdh {
namespace {

struct Mesh {
  std::string name;
  std::vector<double> pos;  ///< xyz in double, before the float conversion
  std::vector<uint32_t> idx;
};

/// An icosahedron subdivided `levels` times onto the unit sphere: closed, shared vertices.
Mesh Icosphere(int levels) {
  const double t = (1 + std::sqrt(5.0)) / 2;
  Mesh m{"icosphere"};
  double v[12][3] = {{-1, t, 0}, {1, t, 0}, {-1, -t, 0}, {1, -t, 0}, {0, -1, t}, {0, 1, t},
                     {0, -1, -t}, {0, 1, -t}, {t, 0, -1}, {t, 0, 1}, {-t, 0, -1}, {-t, 0, 1}};
  for (auto& p : v) {
    double l = std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
    for (double c : p) m.pos.push_back(c / l);
  }
  m.idx = {0, 11, 5, 0, 5, 1, 0, 1, 7, 0, 7, 10, 0, 10, 11, 1, 5, 9, 5, 11, 4, 11, 10, 2, 10, 7, 6, 7, 1, 8,
           3, 9, 4, 3, 4, 2, 3, 2, 6, 3, 6, 8, 3, 8, 9, 4, 9, 5, 2, 4, 11, 6, 2, 10, 8, 6, 7, 9, 8, 1};
  for (int l = 0; l < levels; ++l) {
    std::map<std::pair<uint32_t, uint32_t>, uint32_t> mid;
    auto middle = [&](uint32_t a, uint32_t b) {
      auto key = std::minmax(a, b);
      auto it = mid.find(key);
      if (it != mid.end()) return it->second;
      double p[3], len = 0;
      for (int c = 0; c < 3; ++c) p[c] = (m.pos[3 * a + c] + m.pos[3 * b + c]) / 2, len += p[c] * p[c];
      for (double& c : p) m.pos.push_back(c / std::sqrt(len));
      uint32_t i = static_cast<uint32_t>(m.pos.size() / 3 - 1);
      mid[key] = i;
      return i;
    };
    std::vector<uint32_t> next;
    for (size_t f = 0; f < m.idx.size(); f += 3) {
      uint32_t a = m.idx[f], b = m.idx[f + 1], c = m.idx[f + 2];
      uint32_t ab = middle(a, b), bc = middle(b, c), ca = middle(c, a);
      next.insert(next.end(), {a, ab, ca, b, bc, ab, c, ca, bc, ab, bc, ca});
    }
    m.idx = std::move(next);
  }
  return m;
}

/// A cube [-1, 1]^3 whose faces are n x n grids of quads, two triangles each, vertices shared.
Mesh TiledCube(int n) {
  Mesh m{"tiled-cube"};
  std::map<std::tuple<int, int, int>, uint32_t> vid;
  auto vertex = [&](int x, int y, int z) {  // grid coordinates 0..n
    auto key = std::make_tuple(x, y, z);
    auto it = vid.find(key);
    if (it != vid.end()) return it->second;
    m.pos.insert(m.pos.end(), {2.0 * x / n - 1, 2.0 * y / n - 1, 2.0 * z / n - 1});
    uint32_t i = static_cast<uint32_t>(m.pos.size() / 3 - 1);
    vid[key] = i;
    return i;
  };
  for (int axis = 0; axis < 3; ++axis)
    for (int side = 0; side <= n; side += n)
      for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) {
          auto at = [&](int a, int b) {
            int c[3];
            c[axis] = side, c[(axis + 1) % 3] = a, c[(axis + 2) % 3] = b;
            return vertex(c[0], c[1], c[2]);
          };
          uint32_t p00 = at(i, j), p10 = at(i + 1, j), p01 = at(i, j + 1), p11 = at(i + 1, j + 1);
          m.idx.insert(m.idx.end(), {p00, p10, p11, p00, p11, p01});
        }
  return m;
}

Scene Place(const Mesh& m, double scale, double offset) {
  Scene s;
  s.source = m.name;
  for (size_t i = 0; i < m.pos.size(); i += 3)
    s.positions.push_back({static_cast<float>(m.pos[i] * scale + offset), static_cast<float>(m.pos[i + 1] * scale + offset),
                           static_cast<float>(m.pos[i + 2] * scale + offset)});
  s.indices = m.idx;
  return s;
}

/// Rays from inside the mesh aimed exactly at its (float) vertices, at points on its edges
/// (midpoints and random ones) and at random points of its triangles, each with tmax = 2:
/// twice as far as its target, so every one of them must be occluded.
std::vector<Ray> RaysFromInside(const Scene& s, double scale, double offset, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> uni(0, 1);
  std::vector<Ray> rays;
  auto aim = [&](Vec3 org, Vec3 target) {
    Vec3 d = target - org;
    if (d.x == 0 && d.y == 0 && d.z == 0) return;
    rays.push_back({org, 0.0f, d, 2.0f});
  };
  std::vector<Vec3> origins = {{static_cast<float>(offset), static_cast<float>(offset), static_cast<float>(offset)}};
  for (int k = 0; k < 3; ++k)
    origins.push_back({static_cast<float>(offset + scale * (uni(rng) - 0.5) * 0.6), static_cast<float>(offset + scale * (uni(rng) - 0.5) * 0.6),
                       static_cast<float>(offset + scale * (uni(rng) - 0.5) * 0.6)});
  for (const Vec3& o : origins) {
    for (const Vec3& v : s.positions) aim(o, v);
    for (size_t f = 0; f < s.indices.size(); f += 3)
      for (int e = 0; e < 3; ++e) {
        Vec3 a = s.positions[s.indices[f + e]], b = s.positions[s.indices[f + (e + 1) % 3]];
        float w = e == 0 ? 0.5f : static_cast<float>(uni(rng));
        aim(o, a + w * (b - a));
      }
    for (int k = 0; k < 500; ++k) {
      size_t f = 3 * (rng() % (s.indices.size() / 3));
      double u = uni(rng), v = uni(rng);
      if (u + v > 1) u = 1 - u, v = 1 - v;
      Vec3 a = s.positions[s.indices[f]], b = s.positions[s.indices[f + 1]], c = s.positions[s.indices[f + 2]];
      aim(o, a + static_cast<float>(u) * (b - a) + static_cast<float>(v) * (c - a));
    }
  }
  return rays;
}

size_t Leaks(const std::vector<uint8_t>& occ) {
  size_t n = 0;
  for (uint8_t o : occ) n += !o;
  return n;
}

TEST(PrecisionTest, RobustLetsNoRayOutOfAClosedMeshOnAnyLayout) {
  struct Placement { double scale, offset; };
  std::vector<Placement> placements;
  for (double scale : {1e-6, 1e-3, 1.0, 1e3, 1e6})
    for (double offset : {0.0, 1e3, 1e5, 1e7})
      if (offset == 0 || scale >= offset * 1e-4) placements.push_back({scale, offset});  // representable in float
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
      total += rays.size(), fast_leaks += fast, embree_fast_leaks += ef, embree_robust_leaks += er;
    }
  }
  std::printf("per million rays: FAST %.0f, ROBUST 0, Embree fast %.0f, Embree robust %.0f (%zu rays)\n", 1e6 * fast_leaks / total,
              1e6 * embree_fast_leaks / total, 1e6 * embree_robust_leaks / total, total);
}

/// Three bedroom shadow rays (32-byte records, hex, as in a .rays file) that issue 11 reported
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
