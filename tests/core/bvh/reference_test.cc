// FAST and ROBUST, on every layout and SIMD path, against the double-precision reference
// (tests/reference_tracer.h) where float is hardest: extreme scales and offsets, grazing rays,
// rays that start on a surface, degenerate triangles, tmax = +inf and denormal coordinates.
// Each disagreement is either ambiguous (within the float error bound: either answer is
// right) or a real error; there must be no real errors.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <functional>
#include <limits>
#include <random>
#include <string>

#include "core/bvh/intersect.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/scene/frame.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/trace/trace.h"
#include "closed_meshes.h"
#include "reference_tracer.h"
#include "ref_fixture.h"
#include "test_env.h"

namespace srdh {
namespace {

using namespace srdh::testing;

constexpr float kInfF = std::numeric_limits<float>::infinity();

struct Case {
  std::string name;
  Scene scene;
  std::vector<Ray> rays;
};

struct Tally {
  size_t rays = 0, ambiguous = 0, real_errors = 0;
};

/// Traces `c` with `precision` on the binary tree and both wide layouts on every SIMD path,
/// in the frame the scene chooses (ApplySceneFrame) unless `frame` is false; the reference
/// answers in world coordinates. Returns the worst layout's tally and prints the first real
/// errors.
/// With `reference_in_frame`, the reference answers the framed scene and rays instead (the
/// same problem where the move is exact, with the error bounds of small coordinates).
Tally Check(const Case& c, Precision precision, bool frame = true, bool reference_in_frame = false, bool rebase_far = false,
            AlphaMode alpha = AlphaMode::kExact) {
  Scene framed = c.scene;
  std::vector<Ray> framed_rays = c.rays;
  ApplySceneFrame(framed, {.rebase_far = rebase_far});
  EXPECT_TRUE(framed.frame.ToLocal(framed_rays).ok());
  const Scene& local = frame ? framed : c.scene;
  const std::vector<Ray>& rays = frame ? framed_rays : c.rays;
  const Scene& ref_scene = reference_in_frame ? framed : c.scene;
  const std::vector<Ray>& ref_rays = reference_in_frame ? framed_rays : c.rays;
  Bvh bvh = *BuildSahBvh(local);
  Wide4Bvh w4 = *CollapseBvh<4>(bvh, Kernel::kFrontToBack);
  Wide8Bvh w8 = *CollapseBvh<8>(bvh, Kernel::kFrontToBack);
  ReferenceOptions ro;
  if (precision == Precision::kFast) ro.edge_margin = kEdgeMargin;
  ro.alpha = alpha == AlphaMode::kExact;
  std::vector<Verdict> verdict(c.rays.size());
  for (size_t i = 0; i < c.rays.size(); ++i) verdict[i] = ReferenceOccluded(ref_scene, ref_rays[i], ro);
  Tally worst;
  auto tally = [&](const std::string& layout, const std::vector<uint8_t>& occ) {
    Tally t;
    t.rays = c.rays.size();
    for (size_t i = 0; i < c.rays.size(); ++i) {
      if (verdict[i] == Verdict::kAmbiguous) {
        ++t.ambiguous;
      } else if (!Allowed(verdict[i], occ[i])) {
        if (t.real_errors++ < 3) {
          const Ray& r = c.rays[i];
          std::printf("  %s %s %s ray %zu: answered %s, reference %s (org %a %a %a dir %a %a %a t [%a, %a])\n", c.name.c_str(),
                      layout.c_str(), precision == Precision::kFast ? "FAST" : "ROBUST", i, occ[i] ? "occluded" : "free",
                      VerdictName(verdict[i]), r.org.x, r.org.y, r.org.z, r.dir.x, r.dir.y, r.dir.z, r.tmin, r.tmax);
        }
      }
    }
    if (t.real_errors >= worst.real_errors) worst = t;
  };
  std::vector<uint8_t> occ(c.rays.size());
  TraceOccluded(bvh, local, rays, {.precision = precision, .alpha = alpha}, occ.data());
  tally("binary", occ);
  for (SimdPath path : SupportedSimdPaths()) {
    TraceOccluded(w4, local, rays, {.simd = path, .precision = precision, .alpha = alpha}, occ.data());
    tally("wide4 " + std::string(SimdPathName(path)), occ);
    TraceOccluded(w8, local, rays, {.simd = path, .precision = precision, .alpha = alpha}, occ.data());
    tally("wide8 " + std::string(SimdPathName(path)), occ);
  }
  return worst;
}

void Report(const std::vector<Case>& cases) {
  for (Precision p : {Precision::kFast, Precision::kRobust}) {
    for (const Case& c : cases) {
      Tally t = Check(c, p);
      std::printf("%-46s %-6s %6zu rays: %5zu ambiguous, %zu real errors\n", c.name.c_str(), p == Precision::kFast ? "FAST" : "ROBUST",
                  t.rays, t.ambiguous, t.real_errors);
      EXPECT_EQ(t.real_errors, 0u) << c.name << (p == Precision::kFast ? " FAST" : " ROBUST");
      EXPECT_LT(t.ambiguous, t.rays) << c.name << ": every ray ambiguous tests nothing";
    }
  }
}

std::string Where(const char* what, double scale, double offset) {
  char buf[96];
  std::snprintf(buf, sizeof buf, "%s scale %g offset %g", what, scale, offset);
  return buf;
}

/// A flat square [-1, 1]^2 at z = 0, tiled into n x n quads, scaled and offset.
Scene TiledPlane(int n, double scale, double offset) {
  Mesh m{"plane"};
  for (int y = 0; y <= n; ++y)
    for (int x = 0; x <= n; ++x) m.pos.insert(m.pos.end(), {2.0 * x / n - 1, 2.0 * y / n - 1, 0.0});
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) {
      uint32_t a = y * (n + 1) + x, b = a + 1, c = a + n + 1, d = c + 1;
      m.idx.insert(m.idx.end(), {a, b, d, a, d, c});
    }
  return Place(m, scale, offset);
}

Vec3 F(double x, double y, double z) { return {static_cast<float>(x), static_cast<float>(y), static_cast<float>(z)}; }

TEST(ReferenceTest, ClosedMeshesAtExtremeScalesAndOffsets) {
  std::vector<Case> cases;
  for (const Mesh& mesh : {Icosphere(2), TiledCube(6)})
    for (const Placement& p : LeakPlacements()) {
      Case c{Where(mesh.name.c_str(), p.scale, p.offset), Place(mesh, p.scale, p.offset), {}};
      c.rays = RaysFromInside(c.scene, p.scale, p.offset, 11);
      // The same rays with no far end.
      size_t n = c.rays.size();
      for (size_t i = 0; i < n; i += 4) {
        Ray r = c.rays[i];
        r.tmax = kInfF;
        c.rays.push_back(r);
      }
      cases.push_back(std::move(c));
    }
  Report(cases);
}

TEST(ReferenceTest, GrazingRaysAndRaysInThePlane) {
  std::vector<Case> cases;
  std::mt19937_64 rng(3);
  std::uniform_real_distribution<double> uni(-1, 1);
  for (double scale : {1e-3, 1.0, 1e4})
    for (double offset : {0.0, 1e3}) {
      Case c{Where("grazing plane", scale, offset), TiledPlane(8, scale, offset), {}};
      for (double slope : {0.0, 1e-7, 1e-5, 1e-3, 1e-1})
        for (int k = 0; k < 300; ++k) {
          // Aimed at a random point of the plane (or along it) from 2 units away in xy.
          double tx = uni(rng) * 0.9, ty = uni(rng) * 0.9, phi = uni(rng) * M_PI;
          double ox = tx - 2 * std::cos(phi), oy = ty - 2 * std::sin(phi), oz = 2 * slope * (k % 3 == 0 ? -1 : 1);
          Vec3 org = F(ox * scale + offset, oy * scale + offset, oz * scale + offset);
          Vec3 target = F(tx * scale + offset, ty * scale + offset, offset);
          c.rays.push_back({org, 0, target - org, k % 2 ? 2.0f : kInfF});
        }
      cases.push_back(std::move(c));
    }
  Report(cases);
}

TEST(ReferenceTest, RaysThatStartOnASurface) {
  std::vector<Case> cases;
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> uni(0, 1);
  for (double scale : {1e-3, 1.0, 1e4})
    for (double offset : {0.0, 1e4}) {
      // Two parallel planes 0.5 apart: a ray leaving the lower one toward the upper one is
      // occluded by it, and free when it leaves away from it; its own plane is at t ~ 0.
      Scene lower = TiledPlane(4, scale, offset), upper = TiledPlane(4, scale, offset);
      for (Vec3& p : upper.positions) p.z = static_cast<float>(offset + 0.5 * scale);
      Scene s = lower;
      uint32_t base = static_cast<uint32_t>(s.positions.size());
      s.positions.insert(s.positions.end(), upper.positions.begin(), upper.positions.end());
      for (uint32_t i : upper.indices) s.indices.push_back(base + i);
      Case c{Where("start on a surface", scale, offset), std::move(s), {}};
      for (int k = 0; k < 600; ++k) {
        Vec3 org = F((uni(rng) * 1.6 - 0.8) * scale + offset, (uni(rng) * 1.6 - 0.8) * scale + offset, offset);
        double up = k % 2 ? 1 : -1;
        Vec3 dir = F((uni(rng) - 0.5) * 0.2 * scale, (uni(rng) - 0.5) * 0.2 * scale, up * scale);
        float tmin = k % 3 == 0 ? 0.0f : 1e-4f;
        c.rays.push_back({org, tmin, dir, k % 5 == 0 ? kInfF : 10.0f});
      }
      cases.push_back(std::move(c));
    }
  Report(cases);
}

TEST(ReferenceTest, DegenerateTriangles) {
  // Zero-area triangles (a repeated vertex, three collinear vertices, all three equal) and
  // needles, in front of a solid wall at z = 2; rays from z = -1 aimed at the degenerate ones.
  std::mt19937_64 rng(9);
  std::uniform_real_distribution<double> uni(-1, 1);
  std::vector<Case> cases;
  for (double scale : {1e-3, 1.0, 1e4}) {
    Scene s = TiledPlane(2, 4 * scale, 0);
    for (Vec3& p : s.positions) p.z = static_cast<float>(2 * scale);
    std::vector<Vec3> targets;
    for (int k = 0; k < 60; ++k) {
      double x = uni(rng) * 0.8, y = uni(rng) * 0.8, dx = uni(rng) * 0.2, dy = uni(rng) * 0.2;
      Vec3 a = F(x * scale, y * scale, 0), b = F((x + dx) * scale, (y + dy) * scale, 0);
      Vec3 mid = F((x + dx / 2) * scale, (y + dy / 2) * scale, 0);
      Vec3 needle = F((x + dx / 2) * scale, (y + dy / 2 + 1e-6) * scale, 0);
      uint32_t base = static_cast<uint32_t>(s.positions.size());
      s.positions.insert(s.positions.end(), {a, b, mid, needle});
      int kind = k % 4;
      if (kind == 0) s.indices.insert(s.indices.end(), {base, base, base + 1});           // repeated vertex
      if (kind == 1) s.indices.insert(s.indices.end(), {base, base + 1, base + 2});       // collinear
      if (kind == 2) s.indices.insert(s.indices.end(), {base, base, base});               // a point
      if (kind == 3) s.indices.insert(s.indices.end(), {base, base + 1, base + 3});       // a needle
      targets.push_back(mid);
      targets.push_back(a);
    }
    Case c{Where("degenerate triangles", scale, 0), std::move(s), {}};
    for (const Vec3& t : targets)
      for (int k = 0; k < 4; ++k) {
        Vec3 org = F(uni(rng) * scale, uni(rng) * scale, -1 * scale);
        c.rays.push_back({org, 0, t - org, k % 2 ? 1.5f : kInfF});  // ends before the wall, or not
      }
    cases.push_back(std::move(c));
  }
  Report(cases);
}

TEST(ReferenceTest, DenormalAndTinyCoordinates) {
  // Meshes so small that their coordinates (1e-39), or the products the tests form (1e-25),
  // are below float's normal range.
  std::vector<Case> cases;
  for (double scale : {1e-25, 1e-39})
    for (const Mesh& mesh : {Icosphere(1), TiledCube(3)}) {
      Case c{Where(mesh.name.c_str(), scale, 0), Place(mesh, scale, 0), {}};
      c.rays = RaysFromInside(c.scene, scale, 0, 13);
      cases.push_back(std::move(c));
    }
  Report(cases);
}

TEST(ReferenceTest, TinyScenesAreWrongWithoutTheirFrame) {
  // What the frame fixes: without it, the products of 1e-25 coordinates underflow and rays
  // from inside a closed mesh go free.
  Case c{"icosphere scale 1e-25, no frame", Place(Icosphere(1), 1e-25, 0), {}};
  c.rays = RaysFromInside(c.scene, 1e-25, 0, 13);
  EXPECT_GT(Check(c, Precision::kFast, /*frame=*/false).real_errors, c.rays.size() / 4);
  EXPECT_EQ(Check(c, Precision::kFast).real_errors, 0u);
}

TEST(ReferenceTest, FarSceneRoomFar) {
  // The bundled room 1e7 from the origin: its view's shadow rays against the reference, in
  // world coordinates and in the frame relative to its centre.
  const RefFixture& f = LoadRefFixture("room-far");
  Case c{"room-far", *LoadScene(f.dir), f.rays};
  ASSERT_TRUE(SceneFrame::Choose(c.scene).Identity()) << "srdh does not rebase it";
  ASSERT_FALSE(SceneFrame::Choose(c.scene, {.rebase_far = true}).Identity()) << "1e7 from the origin is far";
  // The move to its centre is exact here, so the reference can also judge with the error
  // bounds of small coordinates: what tracing in world coordinates gets wrong by them is
  // what a centred frame would fix. It is nothing, which is why srdh does not rebase.
  for (Precision p : {Precision::kFast, Precision::kRobust}) {
    Tally world = Check(c, p, false, false, true), framed = Check(c, p, true, false, true);
    Tally world_tight = Check(c, p, false, true, true), framed_tight = Check(c, p, true, true, true);
    std::printf("room-far %-6s %zu rays. Judged in world bounds: %zu ambiguous, real errors %zu traced in world, %zu in the frame. "
                "Judged in the frame's bounds: %zu ambiguous, real errors %zu traced in world, %zu in the frame\n",
                p == Precision::kFast ? "FAST" : "ROBUST", framed.rays, framed.ambiguous, world.real_errors, framed.real_errors,
                framed_tight.ambiguous, world_tight.real_errors, framed_tight.real_errors);
    EXPECT_EQ(framed.real_errors, 0u);
    EXPECT_EQ(framed_tight.real_errors, 0u);
    EXPECT_EQ(world.real_errors, 0u) << "in world coordinates too, every error is within the bound";
    EXPECT_EQ(world_tight.real_errors, 0u) << "the tests subtract the ray origin first: the offset costs no precision";
  }
}

TEST(ReferenceTest, AlphaExactAndOpaqueOnTheFoliage) {
  // The bundled foliage's alpha-tested leaves: EXACT against the reference with masks, OPAQUE
  // against the reference with every triangle solid, on every layout and SIMD path.
  const RefFixture& f = LoadRefFixture("foliage");
  Case c{"foliage", *LoadScene(f.dir), f.rays};
  ASSERT_TRUE(c.scene.HasAlpha());
  for (Precision p : {Precision::kFast, Precision::kRobust})
    for (AlphaMode a : {AlphaMode::kExact, AlphaMode::kOpaque}) {
      Tally t = Check(c, p, true, false, false, a);
      std::printf("foliage %-6s alpha %-6s %zu rays: %zu ambiguous, %zu real errors\n", p == Precision::kFast ? "FAST" : "ROBUST",
                  a == AlphaMode::kExact ? "exact" : "opaque", t.rays, t.ambiguous, t.real_errors);
      EXPECT_EQ(t.real_errors, 0u);
    }
}

TEST(ReferenceTest, TheReferenceItselfSeesClosedMeshesClosed) {
  // The reference's own check: from inside a closed mesh, no ray is free.
  for (const Placement& p : LeakPlacements()) {
    Scene s = Place(Icosphere(1), p.scale, p.offset);
    size_t occluded = 0, n = 0;
    for (const Ray& r : RaysFromInside(s, p.scale, p.offset, 1)) {
      Verdict v = ReferenceOccluded(s, r);
      ASSERT_NE(v, Verdict::kFree) << Where("icosphere", p.scale, p.offset);
      occluded += v == Verdict::kOccluded, ++n;
    }
    EXPECT_GT(occluded, n / 2) << Where("icosphere", p.scale, p.offset) << ": most rays are clear hits";
  }
}

}  // namespace
}  // namespace srdh
