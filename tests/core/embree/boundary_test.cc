// One interval convention on every tree: a ray is occluded when our triangle test
// (core/bvh/intersect.h, FAST or ROBUST) accepts some triangle with t in [tmin, tmax], both
// ends inclusive, that its alpha mask keeps. Rays on the boundary of that rule: tmin = tmax =
// the hit's t, tmax one float step short of it, t = 0 from an origin on a face, rays through
// a vertex from 1e18 away or with |d| = 1e-30 or 1e18, and a sweep of random rays whose ends
// lie a few float steps either side of their hit. Every tree kind gives exactly the answer of
// the test applied to every triangle: the SAH and SRDH binary trees, their wide layouts on
// every SIMD path, and Embree through rtcOccluded1, rtcOccluded16 and rtcOccluded1M in both of
// its modes, with alpha-tested triangles and in AlphaMode::kOpaque; our own trees on every
// layout and SIMD path are held to the same cases.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <map>
#include <tuple>
#include <cstdio>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "closed_meshes.h"
#include "core/bvh/intersect.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/device/embree_device.h"
#include "core/embree/embree_scene.h"
#include "core/rays/ray_io.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"

namespace srdh {
namespace {

using srdh::testing::Icosphere;
using srdh::testing::Place;
using srdh::testing::TiledCube;

constexpr float kInf = std::numeric_limits<float>::infinity();

/// Our test on one triangle of the scene, in the float mode every traversal runs in.
bool TestTriangle(const Scene& s, uint32_t tri, const Ray& ray, Precision precision, float* t, float* u, float* v) {
  FlushToZeroScope ftz;
  if (precision == Precision::kRobust) {
    WatertightRay w(ray);
    return IntersectTriangleWatertight(w, s.Vertex(tri, 0), s.Vertex(tri, 1), s.Vertex(tri, 2), w.tmax, t, u, v);
  }
  LeafTriangle lt = MakeLeafTriangle(s, tri);
  RayPrecomp r(ray);
  return IntersectTriangle(lt, r, r.tmax, t, u, v);
}

/// The definition: some triangle's test accepts, and its alpha mask keeps the hit.
bool BruteForce(const Scene& s, const Ray& ray, Precision precision, bool opaque) {
  for (uint32_t tri = 0; tri < s.TriangleCount(); ++tri) {
    float t, u, v;
    if (TestTriangle(s, tri, ray, precision, &t, &u, &v) && (opaque || s.AlphaPasses(tri, u, v))) return true;
  }
  return false;
}

/// A ray's case family, for messages and the counts.
struct Case {
  Ray ray;
  std::string what;
  /// The hit lies 0.05 (barycentric) or more inside its triangle, or the ray is answered by
  /// the reference tree: Embree without exact_edges must agree too. Else only with it.
  bool interior = true;
};

/// Whether barycentrics (u, v) lie 0.05 or more inside the triangle.
bool Inside(float u, float v) { return std::min({u, v, 1 - u - v}) >= 0.05f; }

/// The boundary cases of a ray aimed at triangle `tri` (which it must hit first and only,
/// as from inside a convex mesh): t = th exactly, one step either side, at both ends.
void AddIntervalCases(const Scene& s, uint32_t tri, Ray ray, Precision precision, std::vector<Case>* out) {
  float th, u, v;
  ray.tmin = 0, ray.tmax = kInf;
  if (!TestTriangle(s, tri, ray, precision, &th, &u, &v)) return;
  const bool interior = Inside(u, v);
  auto add = [&](float tmin, float tmax, const char* what) {
    if (!(tmin <= tmax)) return;
    Ray r = ray;
    r.tmin = tmin, r.tmax = tmax;
    out->push_back({r, what, interior});
  };
  const float up = std::nextafter(th, kInf), down = std::nextafter(th, 0.0f);
  add(th, th, "a: tmin = tmax = t");
  add(up, up, "a: tmin = tmax = one step past t");
  add(down, down, "a: tmin = tmax = one step short of t");
  add(0, th, "b: tmax = t");
  add(0, down, "b: tmax one step short of t");
  add(th, kInf, "b: tmin = t");
  add(up, kInf, "b: tmin one step past t");
}

Vec3 Scaled(Vec3 d, float k) { return {d.x * k, d.y * k, d.z * k}; }

/// Every case for `scene`: vertices, edge points and face points from inside origins, with the
/// direction at several magnitudes; rays through vertices from 1e18 away; rays starting on a
/// face; random near-boundary rays. `inside` is a point inside the (convex) mesh.
std::vector<Case> Cases(const Scene& s, Vec3 inside, Precision precision, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<float> uni(0, 1);
  std::vector<Case> cases;
  // Targets: vertices, edge midpoints, random face points.
  struct Target {
    Vec3 p;
    uint32_t tri;  ///< a triangle it lies on
    bool interior;
  };
  std::vector<Target> targets;
  for (uint32_t tri = 0; tri < s.TriangleCount(); ++tri) {
    Vec3 a = s.Vertex(tri, 0), b = s.Vertex(tri, 1), c = s.Vertex(tri, 2);
    if (tri % 7 == 0) targets.push_back({a, tri, false});
    if (tri % 5 == 0) targets.push_back({a + 0.5f * (b - a), tri, false});
    float x = uni(rng), y = uni(rng);
    if (x + y > 1) x = 1 - x, y = 1 - y;
    x = 0.05f + 0.9f * x, y = 0.05f + 0.9f * y;
    if (x + y > 0.95f) x *= 0.5f, y *= 0.5f;
    targets.push_back({a + x * (b - a) + y * (c - a), tri, true});
  }
  for (const auto& [p, tri, interior] : targets) {
    Vec3 d = p - inside;
    for (float k : {1.0f, 1e-30f, 3.7e-20f, 1e18f / std::max({std::fabs(d.x), std::fabs(d.y), std::fabs(d.z)})}) {
      Ray r{inside, 0, Scaled(d, k), kInf};
      // The triangle hit is the one the test accepts nearest (targets on edges hit two).
      float best = kInf;
      uint32_t first = tri;
      for (uint32_t t2 = 0; t2 < s.TriangleCount(); ++t2) {
        float t, u, v;
        if (TestTriangle(s, t2, r, precision, &t, &u, &v) && t < best) best = t, first = t2;
      }
      cases.push_back({r, "c: from inside, |d| scaled", interior});
      AddIntervalCases(s, first, r, precision, &cases);
    }
    // c: through the point from 1e18 away, along a random and an axis-aligned direction.
    for (int axis = -1; axis < 3; ++axis) {
      Vec3 dir = axis < 0 ? Normalize(Vec3{uni(rng) - 0.5f, uni(rng) - 0.5f, uni(rng) - 0.5f}) : Vec3{0, 0, 0};
      if (axis >= 0) dir[axis] = 1;
      Vec3 org = p - Scaled(dir, 1e18f);
      cases.push_back({{org, 0, dir, kInf}, "c: through a point from 1e18 away"});
      cases.push_back({{org, 0, Scaled(dir, 1e-30f), kInf}, "c: from 1e18 away, |d| = 1e-30"});
      float th, u, v;
      Ray r{org, 0, dir, kInf};
      if (TestTriangle(s, tri, r, precision, &th, &u, &v)) {
        cases.push_back({{org, th, dir, th}, "c: from 1e18 away, tmin = tmax = t"});
        cases.push_back({{org, 0, dir, std::nextafter(th, 0.0f)}, "c: from 1e18 away, tmax one step short"});
      }
    }
  }
  // t = 0: origins on a face, leaving it inwards and outwards, tmin = tmax = 0 and tmin = 0.
  for (uint32_t tri = 0; tri < s.TriangleCount(); tri += 3) {
    Vec3 a = s.Vertex(tri, 0), b = s.Vertex(tri, 1), c = s.Vertex(tri, 2);
    Vec3 on = a + 0.3f * (b - a) + 0.3f * (c - a);
    Vec3 in = inside - on;
    for (Vec3 d : {in, Scaled(in, -1.0f)}) {
      cases.push_back({{on, 0, d, 0}, "a: from a face, tmin = tmax = 0"});
      cases.push_back({{on, 0, d, kInf}, "b: from a face, tmin = 0"});
    }
  }
  // A sweep of random rays from random inside points to random face points, both ends a few
  // steps either side of the hit, the direction's length random over 38 decades.
  std::uniform_int_distribution<int> steps(-3, 3);
  for (int k = 0; k < 3000; ++k) {
    uint32_t tri = static_cast<uint32_t>(rng() % s.TriangleCount());
    Vec3 a = s.Vertex(tri, 0), b = s.Vertex(tri, 1), c = s.Vertex(tri, 2);
    float x = uni(rng), y = uni(rng);
    if (x + y > 1) x = 1 - x, y = 1 - y;
    Vec3 p = a + x * (b - a) + y * (c - a);
    Vec3 o = inside + Scaled(p - inside, 0.5f * uni(rng));
    float len = std::pow(10.0f, -20.0f + 38.0f * uni(rng));
    Ray r{o, 0, Scaled(Normalize(p - o), len), kInf};
    float best = kInf;
    bool interior = false;
    for (uint32_t t2 = 0; t2 < s.TriangleCount(); ++t2) {
      float t, u, v;
      if (TestTriangle(s, t2, r, precision, &t, &u, &v) && t < best) best = t, interior = Inside(u, v);
    }
    if (best == kInf) continue;
    auto step = [](float t, int n) {
      for (; n > 0; --n) t = std::nextafter(t, kInf);
      for (; n < 0; ++n) t = std::nextafter(t, 0.0f);
      return t;
    };
    int which = static_cast<int>(rng() % 3);
    Ray q = r;
    if (which == 0) q.tmax = step(best, steps(rng));
    if (which == 1) q.tmin = step(best, steps(rng));
    if (which == 2) q.tmin = step(best, steps(rng)), q.tmax = step(best, steps(rng));
    if (q.tmin <= q.tmax) cases.push_back({q, "sweep: ends a few steps from t", interior});
  }
  return cases;
}

/// A tree kind's answers.
struct Answers {
  std::string tree;
  std::vector<uint8_t> occ;
  bool edges_too = true;  ///< must agree on every case, not only the interior ones
};

std::vector<Answers> EveryTree(const Scene& s, const std::vector<Ray>& rays, Precision precision, bool opaque) {
  const AlphaMode alpha = opaque ? AlphaMode::kOpaque : AlphaMode::kExact;
  std::vector<Answers> out;
  auto add = [&](std::string name, auto&& run) {
    Answers a{std::move(name), std::vector<uint8_t>(rays.size())};
    run(a.occ.data());
    out.push_back(std::move(a));
  };
  Bvh sah = *BuildSahBvh(s);
  RaySet set;
  set.rays = rays;
  set.hits = *AllHits(sah, s, rays);
  Bvh srdh = *BuildSrdhBvh(s, set, {.threads = 1});
  for (auto [name, bvh, kernel] : {std::tuple{"sah", &sah, Kernel::kFrontToBack}, std::tuple{"srdh", &srdh, Kernel::kStored}}) {
    for (Kernel k : {kernel, Kernel::kLeftFirst, Kernel::kRightFirst})
      add(std::string(name) + " binary " + std::string(KernelName(k)),
          [&](uint8_t* occ) { TraceOccluded(*bvh, s, rays, {.kernel = k, .precision = precision, .alpha = alpha}, occ); });
    Wide4Bvh w4 = *CollapseBvh<4>(*bvh, kernel);
    Wide8Bvh w8 = *CollapseBvh<8>(*bvh, kernel);
    for (SimdPath path : SupportedSimdPaths()) {
      add(std::string(name) + " wide4 " + std::string(SimdPathName(path)),
          [&](uint8_t* occ) { TraceOccluded(w4, s, rays, {.simd = path, .precision = precision, .alpha = alpha}, occ); });
      add(std::string(name) + " wide8 " + std::string(SimdPathName(path)),
          [&](uint8_t* occ) { TraceOccluded(w8, s, rays, {.simd = path, .precision = precision, .alpha = alpha}, occ); });
    }
  }
  // Embree in the mode that matches the precision (as the service and tools create it), and
  // in the other mode with the precision named.
  for (bool exact : {true, false})
  for (bool robust : {precision == Precision::kRobust, precision != Precision::kRobust}) {
    auto embree = *EmbreeScene::Create(s, {.robust = robust, .context_filter = true, .precision = precision, .exact_edges = exact});
    std::string mode = std::string(robust ? "embree robust " : "embree fast ") + (exact ? "exact_edges " : "");
    const size_t first = out.size();
    for (auto [vname, variant] : {std::pair{"rtcOccluded1", EmbreeVariant::kOccluded1}, std::pair{"rtcOccluded16", EmbreeVariant::kOccluded16},
                                  std::pair{"rtcOccluded1M", EmbreeVariant::kOccluded1M}}) {
      add(mode + vname, [&](uint8_t* occ) { embree->Occluded(rays, variant, occ, opaque, precision); });
    }
    if (embree->precision() == precision) {
      add(mode + "TraceOccludedEmbree 1M threads", [&](uint8_t* occ) {
        TraceOccludedEmbree(*embree, rays, EmbreeVariant::kOccluded1M, 0, occ, alpha);
      });
      add(mode + "TraceOccludedEmbree 16 threads", [&](uint8_t* occ) {
        TraceOccludedEmbree(*embree, rays, EmbreeVariant::kOccluded16, 0, occ, alpha);
      });
      if (!opaque) {
        add(mode + "Occluded1", [&](uint8_t* occ) {
          for (size_t i = 0; i < rays.size(); ++i) occ[i] = embree->Occluded1(rays[i]);
        });
        add(mode + "AllHits1 non-empty", [&](uint8_t* occ) {
          for (size_t i = 0; i < rays.size(); ++i) {
            std::vector<uint32_t> hits;
            embree->AllHits1(rays[i], &hits);
            occ[i] = !hits.empty();
          }
        });
        add(mode + "Intersect1 valid", [&](uint8_t* occ) {
          for (size_t i = 0; i < rays.size(); ++i) occ[i] = embree->Intersect1(rays[i]).Valid();
        });
      }
    }
    for (size_t i = first; i < out.size(); ++i) out[i].edges_too = exact;
  }
  return out;
}

std::string Show(const Ray& r) {
  char b[256];
  std::snprintf(b, sizeof b, "o (%.9g %.9g %.9g) d (%.9g %.9g %.9g) t [%.9g, %.9g]", r.org.x, r.org.y, r.org.z, r.dir.x, r.dir.y,
                r.dir.z, r.tmin, r.tmax);
  return b;
}

/// Embree's own answer, with no filter and the ray as given: what the Embree path answered
/// before it followed our convention (to show that the cases tell the two apart).
std::vector<uint8_t> RawEmbree(const Scene& s, const std::vector<Ray>& rays, bool robust) {
  RTCDevice device = *SharedEmbreeDevice();
  RTCScene scene = rtcNewScene(device);
  if (robust) rtcSetSceneFlags(scene, RTC_SCENE_FLAG_ROBUST);
  RTCGeometry g = rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE);
  auto* v = static_cast<Vec3*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, sizeof(Vec3), s.positions.size()));
  auto* ix = static_cast<uint32_t*>(rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 12, s.TriangleCount()));
  std::copy(s.positions.begin(), s.positions.end(), v);
  std::copy(s.indices.begin(), s.indices.end(), ix);
  rtcCommitGeometry(g);
  rtcAttachGeometry(scene, g);
  rtcReleaseGeometry(g);
  rtcCommitScene(scene);
  FlushToZeroScope ftz;
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  std::vector<uint8_t> occ(rays.size());
  for (size_t i = 0; i < rays.size(); ++i) {
    const Ray& r = rays[i];
    RTCRay x{r.org.x, r.org.y, r.org.z, r.tmin, r.dir.x, r.dir.y, r.dir.z, 0, r.tmax, 0xffffffffu, 0, 0};
    rtcOccluded1(scene, &ctx, &x);
    occ[i] = x.tfar < 0;
  }
  rtcReleaseScene(scene);
  return occ;
}


/// Checks every tree against the definition on `cases`; returns how many cases Embree
/// without our convention answered otherwise, by family letter.
std::map<char, size_t> CheckEveryTree(const Scene& s, const std::vector<Case>& cases, Precision precision, bool opaque,
                                      const std::string& where, bool ours_too) {
  std::vector<Ray> rays;
  for (const Case& c : cases) rays.push_back(c.ray);
  absl::Status valid = ValidateRays(rays);
  EXPECT_TRUE(valid.ok()) << where << ": " << valid;
  std::vector<uint8_t> truth(rays.size());
  size_t hits = 0;
  for (size_t i = 0; i < rays.size(); ++i) hits += truth[i] = BruteForce(s, rays[i], precision, opaque);
  EXPECT_GT(hits, rays.size() / 10) << where;
  EXPECT_LT(hits, rays.size() - rays.size() / 10) << where;
  for (const Answers& a : EveryTree(s, rays, precision, opaque)) {
    size_t wrong = 0, other = 0;  // on the cases checked, on the others
    const bool checked = ours_too || a.tree.rfind("embree", 0) == 0;
    for (size_t i = 0; i < rays.size(); ++i) {
      if (a.occ[i] == truth[i]) continue;
      if (!checked || (!a.edges_too && !cases[i].interior)) {
        ++other;
        continue;
      }
      if (++wrong <= (std::getenv("BOUNDARY_VERBOSE") ? 100000 : 3))  // BOUNDARY_VERBOSE=1: every one
        ADD_FAILURE() << where << ", " << a.tree << ": " << cases[i].what << ": " << int(a.occ[i]) << ", the test on every triangle says "
                      << int(truth[i]) << "; " << Show(rays[i]);
    }
    EXPECT_EQ(wrong, 0u) << where << ", " << a.tree << ": of " << rays.size() << " rays";
    if (other)
      std::printf("%s, %s: %zu of %zu rays answered otherwise where not checked (%s)\n", where.c_str(), a.tree.c_str(), other, rays.size(),
                  checked ? "at edges and vertices" : "our trees");
  }
  std::map<char, size_t> raw_differs;
  if (!opaque && !s.HasAlpha()) {
    std::vector<uint8_t> raw = RawEmbree(s, rays, precision == Precision::kRobust);
    for (size_t i = 0; i < rays.size(); ++i) raw_differs[cases[i].what[0]] += raw[i] != truth[i];
  }
  return raw_differs;
}

/// The closed meshes' cases on every tree; our own trees' answers are checked only with
/// `ours_too` (see OurTreesFollowItToo).
void ClosedMeshes(bool ours_too) {
  std::map<char, size_t> raw_total;
  struct Placed {
    Scene scene;
    Vec3 inside;
    std::string name;
  };
  std::vector<Placed> scenes;
  scenes.push_back({Place(TiledCube(3), 1, 0), {0.1f, -0.2f, 0.3f}, "tiled cube"});
  scenes.push_back({Place(Icosphere(2), 3, 5), {5.2f, 4.9f, 5.1f}, "icosphere at 5, radius 3"});
  scenes.push_back({Place(TiledCube(2), 1e-3, 1e3), {1e3f + 1e-4f, 1e3f - 2e-4f, 1e3f}, "small cube at 1000"});
  uint64_t seed = 1;
  for (const Placed& p : scenes)
    for (Precision precision : {Precision::kFast, Precision::kRobust}) {
      std::string where = p.name + (precision == Precision::kRobust ? ", ROBUST" : ", FAST");
      std::vector<Case> cases = Cases(p.scene, p.inside, precision, seed++);
      for (auto [family, n] : CheckEveryTree(p.scene, cases, precision, false, where, ours_too)) raw_total[family] += n;
    }
  std::printf("rays plain Embree (no filter, the ray as given) answers otherwise than the convention, by family:");
  for (auto [family, n] : raw_total) std::printf(" %c %zu", family, n);
  std::printf("\n");
  EXPECT_GT(raw_total['a'], 0u) << "the cases tell Embree's own convention from ours";
  EXPECT_GT(raw_total['b'], 0u) << "the cases tell Embree's own convention from ours";
  EXPECT_GT(raw_total['c'], 0u) << "the cases tell Embree's own convention from ours";
}

/// AlphaQuads' cases on every tree, in both alpha modes.
void AlphaQuadsEverywhere(bool ours_too);

TEST(BoundaryTest, EmbreeFollowsOurIntervalConventionOnClosedMeshes) { ClosedMeshes(false); }

TEST(BoundaryTest, EmbreeFollowsItOnAlphaTestedTrianglesInBothAlphaModes) { AlphaQuadsEverywhere(false); }

// Our own trees follow it too: their box tests (IntersectBox, Planes4/Planes8 and BoxHit of
// the wide and stream kernels) widen min(box exit, tmax) by kBoxExitScale, so a hit that the
// triangle test accepts at t = tmax (or tmin) is never lost to a leaf box whose computed entry
// lies a float step beyond it, as for a leaf box flat in an axis-aligned face.
TEST(BoundaryTest, OurTreesFollowItTooOnClosedMeshes) { ClosedMeshes(true); }

TEST(BoundaryTest, OurTreesFollowItTooOnAlphaTestedTriangles) { AlphaQuadsEverywhere(true); }

/// A unit quad at z = 0 of two triangles, alpha-tested: texels with x < 0.5 opaque, the rest
/// transparent; plus an opaque quad at z = -1 under it.
Scene AlphaQuads() {
  Scene s;
  s.source = "alpha quads";
  s.positions = {{0, 0, 0}, {1, 0, 0}, {1, 1, 0}, {0, 1, 0}, {0, 0, -1}, {1, 0, -1}, {1, 1, -1}, {0, 1, -1}};
  s.indices = {0, 1, 2, 0, 2, 3, 4, 5, 6, 4, 6, 7};
  AlphaTexture tex;
  tex.name = "mask";
  tex.width = 2, tex.height = 1;
  tex.alpha = {255, 0};
  s.alpha_textures.push_back(tex);
  s.alpha_triangles.push_back({{{0, 0}, {1, 0}, {1, 1}}, 0, 0.5f, 1.0f});
  s.alpha_triangles.push_back({{{0, 0}, {1, 1}, {0, 1}}, 0, 0.5f, 1.0f});
  s.alpha_slot = {0, 1, Scene::kOpaque, Scene::kOpaque};
  return s;
}

void AlphaQuadsEverywhere(bool ours_too) {
  Scene s = AlphaQuads();
  ASSERT_TRUE(s.Validate().ok()) << s.Validate();
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<float> uni(0.02f, 0.98f);
  for (Precision precision : {Precision::kFast, Precision::kRobust}) {
    std::vector<Case> cases;
    for (int k = 0; k < 400; ++k) {
      Vec3 target{uni(rng), uni(rng), 0};
      Vec3 org{uni(rng), uni(rng), 1 + uni(rng)};
      Ray r{org, 0, target - org, kInf};
      uint32_t tri = target.x >= target.y ? 0 : 1;
      AddIntervalCases(s, tri, r, precision, &cases);
      // The same ends against the opaque quad below, through the mask's holes and not.
      Ray below{org, 0, Scaled(target - org, k % 2 ? 1e-25f : 1.0f), kInf};
      float t, u, v;
      if (TestTriangle(s, 2, below, precision, &t, &u, &v)) AddIntervalCases(s, 2, below, precision, &cases);
      else AddIntervalCases(s, 3, below, precision, &cases);
    }
    for (bool opaque : {false, true})
      CheckEveryTree(s, cases, precision, opaque,
                     std::string("alpha quads, ") + (precision == Precision::kRobust ? "ROBUST" : "FAST") + (opaque ? ", opaque" : ", exact"), ours_too);
  }
}

TEST(BoundaryTest, FarRaysAreAnsweredByTheReferenceTreeAndOrdinaryOnesByEmbree) {
  Scene s = Place(TiledCube(3), 1, 0);
  Bvh sah = *BuildSahBvh(s);
  auto given = *EmbreeScene::Create(s, {.reference = std::make_shared<const Bvh>(sah)});
  auto own = *EmbreeScene::Create(s);
  Ray ordinary{{0.1f, 0.2f, 0.3f}, 0, {1, 0.5f, 0.25f}, kInf};
  Ray far{{-1e18f, 0.2f, 0.3f}, 0, {1, 0, 0}, kInf};
  Ray tiny{{0.1f, 0.2f, 0.3f}, 0, {1e-39f, 0, 0}, kInf};
  EXPECT_FALSE(own->AnsweredByReference(ordinary));
  EXPECT_FALSE(own->AnsweredByReference({{-5, 0, 0}, 0, {1, 0, 0}, kInf})) << "an origin twice the extent outside";
  EXPECT_TRUE(own->AnsweredByReference({{-5.1f, 0, 0}, 0, {1, 0, 0}, kInf}));
  EXPECT_TRUE(own->AnsweredByReference(far));
  EXPECT_TRUE(own->AnsweredByReference(tiny));
  EXPECT_FALSE(own->AnsweredByReference({{0, 0, 0}, 0, {1e-30f, 0, 0}, kInf})) << "a tiny direction is scaled, not refused";
  EXPECT_TRUE(own->Occluded1(ordinary));
  EXPECT_EQ(own->OwnReferenceBytes(), 0u) << "no tree is built before a ray needs one";
  EXPECT_TRUE(own->Occluded1(far));
  EXPECT_GT(own->OwnReferenceBytes(), 0u);
  EXPECT_TRUE(given->Occluded1(far));
  EXPECT_EQ(given->OwnReferenceBytes(), 0u) << "the given tree is used";
  EXPECT_FALSE(given->Occluded1(tiny)) << "a direction below FLT_MIN is zero where denormals are flushed";
  Hit h = given->Intersect1(far);
  ASSERT_TRUE(h.Valid());
  EXPECT_FLOAT_EQ(h.t, 1e18f - 1);
  std::vector<uint32_t> hits;
  given->AllHits1(far, &hits);
  EXPECT_GE(hits.size(), 2u) << "both faces the ray crosses";
}

}  // namespace
}  // namespace srdh
