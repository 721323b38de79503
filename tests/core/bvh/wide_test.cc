// The wide layouts (4 and 8 wide, every SIMD path this CPU has) against the binary tree
// they were collapsed from, Embree and the reference answers: same answers, same leaves in
// the same order, layout invariants, closest hits.
#include <gtest/gtest.h>

#include <cstdio>
#include <memory>

#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "ref_fixture.h"
#include "test_env.h"

namespace srdh {
namespace {

struct Loaded {
  Scene scene;
  Bvh sah, srdh;
  std::unique_ptr<EmbreeScene> embree;
  std::vector<Ray> view_rays;  ///< 64x64 shadow rays of the scene's view
  Vec3 eye, target;
};

std::unique_ptr<Loaded> Load(const std::string& dir) {
  auto l = std::make_unique<Loaded>();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  EXPECT_TRUE(scene.ok()) << scene.status();
  if (!scene.ok()) return nullptr;
  l->scene = std::move(*scene);
  l->sah = *BuildSahBvh(l->scene);
  l->embree = *EmbreeScene::Create(l->scene, {.robust = true, .context_filter = true});
  View view = *LoadView(dir + "/view.json");
  l->eye = view.camera.eye;
  l->target = view.camera.target;
  l->view_rays = GenerateShadowRays(l->scene, l->sah, view, {.resolution = 64})->rays;
  RaySet set;
  set.rays = GenerateShadowRays(l->scene, l->sah, view, {.resolution = 16, .seed = 7})->rays;
  set.hits = *AllHitsEmbree(*l->embree, set.rays);
  SrdhBuildOptions o;
  o.fallback_kernel = BestSahKernel(l->sah, l->scene, set.rays);
  l->srdh = *BuildSrdhBvh(l->scene, set, o);
  return l;
}

/// A binary tree and the kernel its wide collapse keeps.
struct Case {
  const char* name;
  const Bvh* bvh;
  Kernel kernel;
};

std::vector<Case> Cases(const Loaded& l) {
  return {{"sah left", &l.sah, Kernel::kLeftFirst},       {"sah right", &l.sah, Kernel::kRightFirst},
          {"sah front-to-back", &l.sah, Kernel::kFrontToBack}, {"sah back-to-front", &l.sah, Kernel::kBackToFront},
          {"srdh stored", &l.srdh, Kernel::kStored}};
}

std::vector<uint8_t> Binary(const Loaded& l, const Case& c, const std::vector<Ray>& rays) {
  std::vector<uint8_t> occ(rays.size());
  TraceOccluded(*c.bvh, l.scene, rays, {.kernel = c.kernel}, occ.data());
  return occ;
}

template <int W>
void CheckWide(const Loaded& l, const Case& c, const std::vector<Ray>& rays, const std::string& where) {
  SCOPED_TRACE(where + " " + c.name + " wide" + std::to_string(W));
  absl::StatusOr<WideBvh<W>> wide = CollapseBvh<W>(*c.bvh, c.kernel);
  ASSERT_TRUE(wide.ok()) << wide.status();
  absl::Status valid = ValidateWide(*wide, *c.bvh, l.scene);
  ASSERT_TRUE(valid.ok()) << valid;
  EXPECT_LE(wide->depth, c.bvh->depth);
  std::vector<uint8_t> binary = Binary(l, c, rays);
  for (SimdPath path : SupportedSimdPaths()) {
    SCOPED_TRACE(std::string(SimdPathName(path)));
    std::vector<uint8_t> fast(rays.size()), counted(rays.size());
    TraceOccluded(*wide, l.scene, rays, {.threads = 1, .simd = path}, fast.data());
    WideCounters wc;
    TraceOccluded(*wide, l.scene, rays, {.threads = 0, .simd = path}, counted.data(), &wc);
    size_t differ = 0;
    for (size_t i = 0; i < rays.size(); ++i) differ += fast[i] != binary[i];
    EXPECT_EQ(differ, 0u) << "rays whose wide answer differs from the binary one";
    EXPECT_EQ(fast, counted) << "the counted variant answers as the fast one";
    // The stream kernel: the same answers, bit for bit, at every group width, cache size
    // and single-ray threshold, FAST and ROBUST, counted or not.
    std::vector<uint8_t> robust(rays.size());
    TraceOccluded(*wide, l.scene, rays, {.threads = 1, .simd = path, .precision = Precision::kRobust}, robust.data());
    // The learned test-first set, from every other ray (a poor set costs time, not answers).
    std::vector<Ray> training;
    for (size_t i = 0; i < rays.size(); i += 2) training.push_back(rays[i]);
    LearnOccluders(*wide, l.scene, training, 4);
    EXPECT_EQ(wide->hot_rays, training.size());
    EXPECT_LE(wide->hot_stopped, training.size());
    for (int o = 0; o < 8; ++o) {
      EXPECT_LE(wide->hot_count[o], 4);
      for (int k = 0; k < wide->hot_count[o]; ++k) {
        const OccluderLeaf& leaf = wide->hot[kMaxHotLeaves * o + k];
        EXPECT_TRUE(IsWideLeaf(leaf.ref)) << "a learned entry is a leaf";
        EXPECT_LE(leaf.box[0], leaf.box[3]);
        EXPECT_LE(leaf.box[1], leaf.box[4]);
        EXPECT_LE(leaf.box[2], leaf.box[5]);
      }
    }
    for (StreamParams sp : {StreamParams{}, StreamParams{.width = 1, .cache = 0, .single_below = 0}, StreamParams{.width = 8, .cache = 16, .single_below = 0},
                            StreamParams{.width = 64, .cache = 0, .single_below = 64}, StreamParams{.width = 33, .cache = 3, .single_below = 5},
                            StreamParams{.width = 64, .cache = 4, .single_below = 2, .hot = 4},
                            StreamParams{.width = 17, .cache = 0, .single_below = 0, .hot = 8}}) {
      SCOPED_TRACE(::testing::Message() << "stream width " << sp.width << " cache " << sp.cache << " single below " << sp.single_below
                                        << " learned " << sp.hot);
      for (Precision precision : {Precision::kFast, Precision::kRobust}) {
        std::vector<uint8_t> stream(rays.size()), stream_counted(rays.size());
        TraceOptions so{.threads = 1, .simd = path, .precision = precision, .stream = sp};
        TraceOccludedStream(*wide, l.scene, rays, so, stream.data());
        StreamCounters sc;
        TraceOccludedStream(*wide, l.scene, rays, so, stream_counted.data(), &sc);
        const std::vector<uint8_t>& single = precision == Precision::kFast ? fast : robust;
        EXPECT_EQ(stream, single) << "stream answers differ from the single-ray kernel's (" << (precision == Precision::kFast ? "fast" : "robust") << ")";
        EXPECT_EQ(stream_counted, single) << "counted stream answers (" << (precision == Precision::kFast ? "fast" : "robust") << ")";
        size_t occluded = 0;
        for (uint8_t o : single) occluded += o;
        EXPECT_EQ(sc.occluded, occluded);
        EXPECT_LE(sc.cache_hits, sc.cache_probes);
        EXPECT_LE(sc.cache_hits + sc.hot_hits, occluded);
        if (sp.hot == 0) EXPECT_EQ(sc.hot_hits, 0u);
        // Without a cache in front, every training ray the learned set stops first is stopped by it here.
        if (sp.hot >= 4 && sp.cache == 0 && wide->hot_stopped > 0) EXPECT_GT(sc.hot_hits, 0u) << "the learned set answers rays";
        if (sp.cache == 0) EXPECT_EQ(sc.cache_probes, 0u);
        EXPECT_LE(sc.group_nodes, sc.wide.nodes_visited) << "a group loads a node once for all its rays";
        if (!rays.empty()) EXPECT_GE(sc.groups, (rays.size() + sp.width - 1) / sp.width);
      }
    }
    // Across threads (chunks of the batch) too.
    {
      std::vector<uint8_t> stream(rays.size());
      TraceOccluded(*wide, l.scene, rays, {.threads = 0, .simd = path, .stream = StreamParams{}}, stream.data());
      EXPECT_EQ(stream, fast) << "stream over all cores";
    }
    EXPECT_GE(wc.nodes_visited, rays.size()) << "at least the root per ray";
    EXPECT_GE(wc.boxes_tested, wc.nodes_visited);
    EXPECT_LE(wc.leaves_visited, wc.boxes_tested);
    // The learned order survives: the same leaves in the same sequence, ray by ray.
    size_t mismatched = 0, checked = 0;
    for (size_t i = 0; i < rays.size(); i += 7) {
      ++checked;
      if (LeafSequence(*c.bvh, l.scene, rays[i], c.kernel) != LeafSequence(*wide, l.scene, rays[i], path)) {
        if (++mismatched <= 3) std::printf("  %s: leaf sequence differs on ray %zu\n", where.c_str(), i);
      }
    }
    EXPECT_EQ(mismatched, 0u) << "of " << checked << " sampled rays";
  }
}

template <int W>
void CheckClosest(const Loaded& l, const std::string& where) {
  SCOPED_TRACE(where + " closest-hit wide" + std::to_string(W));
  WideBvh<W> wide = *CollapseBvh<W>(l.sah, Kernel::kFrontToBack);
  std::vector<Ray> rays;  // the shadow rays, unbounded: closest hits along them
  for (size_t i = 0; i < l.view_rays.size(); i += 3) {
    Ray r = l.view_rays[i];
    r.tmax = std::numeric_limits<float>::infinity();
    rays.push_back(r);
  }
  // And rays from the camera, over and beyond its frame.
  for (int i = 0; i < 20; ++i)
    for (int j = 0; j < 20; ++j)
      rays.push_back({l.eye, 0, Normalize(l.target - l.eye + Vec3{(i - 10) * 0.2f + 0.0137f, (j - 10) * 0.2f + 0.0071f, 0}), std::numeric_limits<float>::infinity()});
  for (SimdPath path : SupportedSimdPaths()) {
    std::vector<Hit> hits(rays.size());
    TraceIntersect(wide, l.scene, rays, {.simd = path}, hits.data());
    size_t valid = 0, exact = 0;
    for (size_t i = 0; i < rays.size(); ++i) {
      TraversalCounters c;
      Hit ref = Intersect(l.sah, l.scene, rays[i], c);
      ASSERT_EQ(hits[i].Valid(), ref.Valid()) << SimdPathName(path) << " ray " << i;
      if (!ref.Valid()) continue;
      ++valid;
      // The nearest of two hits a rounding apart can depend on the visiting order (a
      // triangle's t may round below its box's entry, and that box is then pruned).
      EXPECT_NEAR(hits[i].t, ref.t, 1e-5f * ref.t) << SimdPathName(path) << " ray " << i;
      exact += hits[i].t == ref.t;
    }
    EXPECT_GT(valid, 0u);
    EXPECT_GE(exact, valid * 99 / 100) << "hits at exactly the binary traversal's t";
  }
}

TEST(WideTest, TheTestsRunEveryPathThisCpuHas) {
  std::printf("  %s\n", SimdSummary().c_str());
  std::vector<SimdPath> paths = SupportedSimdPaths();
  ASSERT_FALSE(paths.empty());
  EXPECT_EQ(paths.front(), SimdPath::kSse);
  EXPECT_EQ(ActiveSimdPath(), paths.back()) << "the default is the best path (SRDH_SIMD unset)";
  EXPECT_FALSE(ForceSimdPath("avx9").ok());
  for (SimdPath p : paths) {
    EXPECT_TRUE(ForceSimdPath(p).ok());
    EXPECT_EQ(ActiveSimdPath(), p);
  }
  EXPECT_TRUE(ForceSimdPath("auto").ok());
  EXPECT_EQ(CollapseBvh<8>(Bvh{}, Kernel::kFrontToBack).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(WideTest, BundledScenesAtEveryScale) {
  std::string dir = srdh::testing::BundledScenes();
  for (const std::string& name : srdh::testing::BundledSceneNames()) {
    std::unique_ptr<Loaded> l = Load(dir + "/" + name);
    ASSERT_TRUE(l);
    for (const Case& c : Cases(*l)) {
      CheckWide<4>(*l, c, l->view_rays, name);
      CheckWide<8>(*l, c, l->view_rays, name);
    }
    CheckClosest<4>(*l, name);
    CheckClosest<8>(*l, name);
  }
}

TEST(WideTest, RandomKernelHasNoWideLayout) {
  std::unique_ptr<Loaded> l = Load(srdh::testing::BundledScenes() + "/room");
  ASSERT_TRUE(l);
  EXPECT_EQ(CollapseBvh<4>(l->sah, Kernel::kRandom).status().code(), absl::StatusCode::kInvalidArgument);
  // Direction-dependent orders need per-octant tables; fixed ones do not.
  EXPECT_EQ(CollapseBvh<8>(l->sah, Kernel::kLeftFirst)->per_octant_nodes, 0u);
  EXPECT_GT(CollapseBvh<8>(l->sah, Kernel::kFrontToBack)->per_octant_nodes, 0u);
}

class EverySceneWideTest : public ::testing::TestWithParam<std::string> {};

TEST_P(EverySceneWideTest, EveryKernelAndLayoutAgreesWithTheReferenceAndEmbree) {
  SRDH_NEED_SCENE(GetParam());
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture(GetParam());
  std::unique_ptr<Loaded> l = Load(f.dir);
  ASSERT_TRUE(l);
  const std::vector<Ray>& rays = f.rays;
  const std::vector<uint8_t>& ref = f.ref;
  const std::vector<uint8_t>& dont_care = f.dc;
  ASSERT_EQ(rays.size(), ref.size());
  std::vector<uint8_t> embree(rays.size());
  l->embree->Occluded(rays, EmbreeVariant::kOccluded1, embree.data());
  for (const Case& c : Cases(*l)) {
    Wide4Bvh w4 = *CollapseBvh<4>(*c.bvh, c.kernel);
    Wide8Bvh w8 = *CollapseBvh<8>(*c.bvh, c.kernel);
    for (SimdPath path : SupportedSimdPaths()) {
      for (int width : {4, 8}) {
        std::vector<uint8_t> ours(rays.size());
        if (width == 4) TraceOccluded(w4, l->scene, rays, {.simd = path}, ours.data());
        else TraceOccluded(w8, l->scene, rays, {.simd = path}, ours.data());
        size_t vs_ref = 0, vs_ref_ambiguous = 0, vs_embree = 0;
        for (size_t i = 0; i < rays.size(); ++i) {
          if (ours[i] != ref[i]) (dont_care[i] ? vs_ref_ambiguous : vs_ref)++;
          vs_embree += ours[i] != embree[i];
        }
        std::string what = std::string(c.name) + " wide" + std::to_string(width) + " " + std::string(SimdPathName(path));
        EXPECT_EQ(vs_ref, 0u) << what << ": disagreements with ref64.occ on unambiguous rays";
        EXPECT_LE(vs_ref_ambiguous, rays.size() / 1000) << what;
        EXPECT_LE(vs_embree, vs_ref_ambiguous + rays.size() / 1000) << what;
      }
    }
  }
  // Leaf order and answers against the binary tree on the view rays too.
  for (const Case& c : Cases(*l)) CheckWide<8>(*l, c, l->view_rays, GetParam());
  CheckClosest<8>(*l, GetParam());
}

INSTANTIATE_TEST_SUITE_P(AllScenes, EverySceneWideTest, ::testing::ValuesIn(srdh::testing::AllSceneNames()),
                         [](const auto& info) {
                           std::string n = info.param;
                           for (char& c : n) if (c == '-') c = '_';
                           return n;
                         });

}  // namespace
}  // namespace srdh
