// Every kernel of our traversal against Embree and the independent reference answers.
#include <gtest/gtest.h>

#include <cstdio>
#include <memory>

#include "core/bvh/oracle.h"
#include "core/bvh/sah_builder.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/trace/trace.h"
#include "ref_fixture.h"
#include "reference_tracer.h"
#include "test_env.h"

namespace srdh {
namespace {

const Kernel kAllKernels[] = {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kRandom,
                              Kernel::kFrontToBack, Kernel::kBackToFront, Kernel::kStored};

struct Loaded {
  Scene scene;
  Bvh bvh;
  std::unique_ptr<EmbreeScene> embree;
};

std::unique_ptr<Loaded> Load(const std::string& path) {
  auto l = std::make_unique<Loaded>();
  absl::StatusOr<Scene> scene = LoadScene(path);
  EXPECT_TRUE(scene.ok()) << scene.status();
  if (!scene.ok()) return nullptr;
  l->scene = std::move(*scene);
  l->bvh = *BuildSahBvh(l->scene);
  l->embree = *EmbreeScene::Create(l->scene, {.robust = true});
  return l;
}

std::vector<uint8_t> Trace(const Loaded& l, const std::vector<Ray>& rays, Kernel k, TraceStats* stats) {
  std::vector<uint8_t> occ(rays.size());
  TraceOptions o;
  o.kernel = k;
  *stats = TraceOccluded(l.bvh, l.scene, rays, o, occ.data());
  return occ;
}

class EverySceneTest : public ::testing::TestWithParam<std::string> {};

TEST_P(EverySceneTest, EveryKernelAgreesWithEmbreeAndTheReference) {
  SRDH_NEED_SCENE(GetParam());
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture(GetParam());
  std::unique_ptr<Loaded> l = Load(f.dir);
  ASSERT_TRUE(l);
  const std::vector<Ray>& rays = f.rays;
  const std::vector<uint8_t>& ref = f.ref;
  const std::vector<uint8_t>& dont_care = f.dc;
  ASSERT_EQ(rays.size(), ref.size());
  ASSERT_EQ(rays.size(), dont_care.size());
  std::vector<uint8_t> embree(rays.size());
  l->embree->Occluded(rays, EmbreeVariant::kOccluded1, embree.data());
  for (Kernel k : kAllKernels) {
    TraceStats stats;
    std::vector<uint8_t> ours = Trace(*l, rays, k, &stats);
    size_t vs_ref = 0, vs_ref_ambiguous = 0, vs_embree = 0;
    for (size_t i = 0; i < rays.size(); ++i) {
      if (ours[i] != ref[i]) {
        (dont_care[i] ? vs_ref_ambiguous : vs_ref)++;
        std::printf("  %s %s ray %zu: ours %d, reference %d%s\n", GetParam().c_str(),
                    std::string(KernelName(k)).c_str(), i, ours[i], ref[i],
                    dont_care[i] ? " (marked ambiguous)" : "");
      }
      vs_embree += ours[i] != embree[i];
    }
    EXPECT_EQ(vs_ref, 0u) << KernelName(k) << ": disagreements with ref64.occ on unambiguous rays";
    EXPECT_LE(vs_ref_ambiguous, rays.size() / 1000) << KernelName(k);
    EXPECT_LE(vs_embree, vs_ref_ambiguous + rays.size() / 1000) << KernelName(k);
    EXPECT_GE(stats.counters.traversal_steps, rays.size()) << "at least the root per ray";
    EXPECT_GE(stats.counters.triangles_tested, stats.occluded) << "each hit tested a triangle";
  }
}

INSTANTIATE_TEST_SUITE_P(AllScenes, EverySceneTest,
                         ::testing::ValuesIn(srdh::testing::AllSceneNames()),
                         [](const auto& info) {
                           std::string n = info.param;
                           for (char& c : n) if (c == '-') c = '_';
                           return n;
                         });

/// Whether the robust Embree answer flips when the ray's direction is nudged by 1e-5 of its
/// length along any axis: the ray grazes an edge or lies in a face's plane.
bool Ambiguous(const EmbreeScene& embree, const Ray& ray) {
  bool base = embree.Occluded1(ray);
  float eps = 1e-5f * Length(ray.dir);
  for (int axis = 0; axis < 3; ++axis)
    for (float sign : {-1.0f, 1.0f}) {
      Ray r = ray;
      r.dir[axis] += sign * eps;
      if (embree.Occluded1(r) != base) return true;
    }
  return false;
}

TEST(BundledSceneTest, EveryKernelAgreesWithEmbreeOnViewRays) {
  std::string dir = srdh::testing::BundledScenes();
  for (const std::string& name : srdh::testing::BundledSceneNames()) {
    std::unique_ptr<Loaded> l = Load(dir + "/" + name);
    ASSERT_TRUE(l);
    View view = *LoadView(dir + "/" + name + "/view.json");
    ShadowRaySet set = *GenerateShadowRays(l->scene, l->bvh, view, {.resolution = 64});
    ASSERT_GT(set.rays.size(), 1000u) << name;
    std::vector<uint8_t> embree(set.rays.size());
    l->embree->Occluded(set.rays, EmbreeVariant::kOccluded1, embree.data());
    for (Kernel k : kAllKernels) {
      TraceStats stats;
      std::vector<uint8_t> ours = Trace(*l, set.rays, k, &stats);
      size_t differ = 0, ambiguous = 0;
      for (size_t i = 0; i < ours.size(); ++i) {
        if (ours[i] == embree[i]) continue;
        (Ambiguous(*l->embree, set.rays[i]) ? ambiguous : differ)++;
      }
      if (ambiguous)
        std::printf("  %s %s: %zu of %zu rays differ from Embree, all grazing an edge or a face plane\n",
                    name.c_str(), std::string(KernelName(k)).c_str(), ambiguous, ours.size());
      EXPECT_EQ(differ, 0u) << name << " " << KernelName(k) << ": unambiguous disagreements";
      // Only the room at 1e7, where every coordinate snaps to the integer grid (float32's
      // spacing there is 1), has rays lying in face planes at all.
      EXPECT_LE(ambiguous, name == "room-far" ? ours.size() / 10 : 0) << name;
    }
  }
}

TEST(CountersTest, KernelsChangeTheWorkNotTheAnswer) {
  SRDH_NEED_SHARED_SCENES();
  std::string dir = srdh::testing::SharedScenes() + "/bedroom";
  std::unique_ptr<Loaded> l = Load(dir);
  ASSERT_TRUE(l);
  std::vector<Ray> rays = *ReadRaysFile(dir + "/ref64.rays");
  TraceStats left, right, ftb, btf, stored;
  std::vector<uint8_t> a = Trace(*l, rays, Kernel::kLeftFirst, &left);
  std::vector<uint8_t> b = Trace(*l, rays, Kernel::kRightFirst, &right);
  Trace(*l, rays, Kernel::kFrontToBack, &ftb);
  Trace(*l, rays, Kernel::kBackToFront, &btf);
  Trace(*l, rays, Kernel::kStored, &stored);
  EXPECT_EQ(a, b);
  EXPECT_NE(left.counters.traversal_steps, right.counters.traversal_steps);
  EXPECT_NE(ftb.counters.traversal_steps, btf.counters.traversal_steps);
  // The SAH tree stores front-to-back in every node.
  EXPECT_EQ(stored.counters.traversal_steps, ftb.counters.traversal_steps);
  // Per-ray steps add up to the total; one thread gives the same counts as many.
  std::vector<uint8_t> occ(rays.size());
  std::vector<uint32_t> steps(rays.size());
  TraceStats one = TraceOccluded(l->bvh, l->scene, rays, {.kernel = Kernel::kFrontToBack, .threads = 1}, occ.data(), steps.data());
  uint64_t sum = 0;
  for (uint32_t s : steps) sum += s;
  EXPECT_EQ(sum, one.counters.traversal_steps);
  EXPECT_EQ(one.counters.traversal_steps, ftb.counters.traversal_steps);
}

TEST(CountersTest, RandomKernelIsSeededAndReproducible) {
  SRDH_NEED_SHARED_SCENES();
  std::string dir = srdh::testing::SharedScenes() + "/sponza-dabrovic";
  std::unique_ptr<Loaded> l = Load(dir);
  ASSERT_TRUE(l);
  std::vector<Ray> rays = *ReadRaysFile(dir + "/ref64.rays");
  std::vector<uint8_t> occ(rays.size());
  auto steps = [&](uint64_t seed, int threads) {
    return TraceOccluded(l->bvh, l->scene, rays, {.kernel = Kernel::kRandom, .seed = seed, .threads = threads},
                         occ.data()).counters.traversal_steps;
  };
  EXPECT_EQ(steps(7, 1), steps(7, 0));
  EXPECT_EQ(steps(7, 0), steps(7, 0));
  EXPECT_NE(steps(7, 0), steps(8, 0));
}

TEST(ClosestHitTest, MatchesEmbreeOnPrimaryRays) {
  SRDH_NEED_SHARED_SCENES();
  for (std::string name : {"bedroom", "living-room", "pine-tree-gltf"}) {
    std::string dir = srdh::testing::SharedScenes() + "/" + name;
    std::unique_ptr<Loaded> l = Load(dir);
    ASSERT_TRUE(l);
    View view = *LoadView(dir + "/view.json");
    size_t hits = 0, same_triangle = 0, compared = 0, far_off = 0;
    for (int y = 0; y < 64; ++y)
      for (int x = 0; x < 64; ++x) {
        Ray r = PrimaryRay(view.camera, 64, x, y);
        TraversalCounters c;
        Hit ours = Intersect(l->bvh, l->scene, r, c);
        Hit ref = l->embree->Intersect1(r);
        ASSERT_EQ(ours.Valid(), ref.Valid()) << name << " pixel " << x << "," << y;
        if (!ours.Valid()) continue;
        ++hits;
        ++compared;
        if (std::fabs(ours.t - ref.t) > 1e-4f * ref.t) {
          // Another t than Embree's: the double-precision reference (brute force, alpha
          // masks at exact barycentrics) must allow ours. On the pine tree at pixel 38,22 the
          // hit's texel coordinate is 318.0008 in double and 318.00007 in our float, both
          // texel 318 (alpha 218: a hit at t 159.024); Embree's barycentrics land in texel 317
          // (alpha 7) and it goes on to t 159.744. Float's error bound 159 units from the
          // camera spans more than that 0.0008 texel, so the reference calls the pixel
          // ambiguous: either answer is right, ours is the exact one. Our answer is the same
          // in the -O1, ASan and Release builds (one contraction setting, -ffp-contract=off).
          srdh::testing::ReferenceHit exact = srdh::testing::ReferenceClosestHit(l->scene, r);
          bool ours_right = exact.valid && std::fabs(ours.t - exact.t) <= 1e-4 * exact.t;
          std::printf("  %s pixel %d,%d: t %g, Embree %g; double reference: %s (alpha %d)\n", name.c_str(), x, y, ours.t, ref.t,
                      exact.ambiguous ? "ambiguous" : ours_right ? "ours" : "not ours", l->scene.IsAlphaTested(ref.triangle));
          EXPECT_TRUE(ours_right || exact.ambiguous) << name << " pixel " << x << "," << y << ": the reference disagrees with us";
          ++far_off;
        }
        same_triangle += ours.triangle == ref.triangle;
      }
    EXPECT_LE(far_off, std::max<size_t>(1, compared / 1000)) << name << ": hits at another t than Embree's";
    EXPECT_GT(hits, 300u) << name;
    // Ties between coplanar triangles may pick either; t agrees regardless.
    EXPECT_GE(same_triangle, compared * 99 / 100) << name;
  }
}

}  // namespace
}  // namespace srdh

namespace srdh {
namespace {

TEST(OracleTest, NoKernelBeatsTheOracleOnAnyRay) {
  SRDH_NEED_SHARED_SCENES();
  std::string dir = srdh::testing::SharedScenes() + "/bedroom";
  std::unique_ptr<Loaded> l = Load(dir);
  ASSERT_TRUE(l);
  std::vector<Ray> rays = *ReadRaysFile(dir + "/ref64.rays");
  Bvh larger = LargerAreaFirst(l->bvh);
  std::vector<uint8_t> occ(rays.size());
  std::vector<uint32_t> steps(rays.size());
  uint64_t oracle_total = 0;
  std::vector<uint64_t> oracle(rays.size());
  for (size_t i = 0; i < rays.size(); ++i) oracle_total += oracle[i] = OracleSteps(l->bvh, l->scene, rays[i]);
  EXPECT_EQ(oracle_total, OracleSteps(l->bvh, l->scene, rays));
  for (Kernel k : kAllKernels) {
    TraceOccluded(l->bvh, l->scene, rays, {.kernel = k}, occ.data(), steps.data());
    uint64_t total = 0;
    for (size_t i = 0; i < rays.size(); ++i) {
      ASSERT_GE(steps[i], oracle[i]) << KernelName(k) << " ray " << i;
      if (!occ[i]) {
        ASSERT_EQ(steps[i], oracle[i]) << "unoccluded rays look everywhere, whatever the order";
      }
      total += steps[i];
    }
    EXPECT_LT(oracle_total, total) << KernelName(k);
  }
  TraceStats la = TraceOccluded(larger, l->scene, rays, {.kernel = Kernel::kStored}, occ.data());
  EXPECT_GE(la.counters.traversal_steps, oracle_total);
}

}  // namespace
}  // namespace srdh
