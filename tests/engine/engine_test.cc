// The engine in process, linked without gRPC, HTTP or the store (the link would fail if it
// needed them): every kind of the registry is built, answered, counted, timed and sized.
#include <gtest/gtest.h>

#include <algorithm>
#include <memory>
#include <set>
#include <string>

#include "core/bvh/sah_builder.h"
#include "core/bvh/tree_file.h"
#include "core/bvh/wide.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "engine/snapshot.h"
#include "test_env.h"

namespace srdh::service {
namespace {

struct Fixture {
  std::shared_ptr<SceneSnapshot> snap;
  std::vector<Ray> rays;      ///< 48x48 view shadow rays
  std::vector<Ray> training;  ///< a 16x16 pre-render, another seed
};

/// The first snapshot of the bundled room, and a second with an SRDH tree, as a rebuild makes
/// it (in memory).
Fixture Load() {
  Fixture f;
  const std::string dir = srdh::testing::BundledScenes() + "/room";
  absl::StatusOr<Scene> scene = LoadScene(dir);
  EXPECT_TRUE(scene.ok()) << scene.status();
  if (!scene.ok()) return f;
  auto first = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(*scene)));
  EXPECT_TRUE(first.ok()) << first.status();
  if (!first.ok()) return f;
  View view = *LoadView(dir + "/view.json");
  f.rays = GenerateShadowRays(*(*first)->scene, *(*first)->sah, view, {.resolution = 48})->rays;
  RaySet set;
  set.rays = GenerateShadowRays(*(*first)->scene, *(*first)->sah, view, {.resolution = 16, .seed = 7})->rays;
  f.training = set.rays;
  set.hits = *AllHitsEmbree(*(*first)->embree, set.rays);
  SrdhBuildOptions o;
  o.fallback_kernel = BestSahKernel(*(*first)->sah, *(*first)->scene, set.rays);
  Bvh srdh = *BuildSrdhBvh(*(*first)->scene, set, o);
  WideTree srdh_wide = *WideTree::Build(srdh, Kernel::kStored);
  auto next = WithSrdhTree(**first, {std::move(srdh), std::move(srdh_wide), o.fallback_kernel, *WideTree::Build(*(*first)->sah, o.fallback_kernel)}, 2);
  f.snap = next;
  return f;
}

TEST(EngineTest, EveryKindIsBuiltAnsweredCountedAndSized) {
  Fixture f = Load();
  ASSERT_TRUE(f.snap);
  const SceneSnapshot& s = *f.snap;
  std::vector<uint8_t> reference(f.rays.size());
  TraceOccluded(*s.sah, *s.scene, f.rays, {.kernel = s.sah_kernel, .threads = 1}, reference.data());
  std::set<std::string> names;
  uint64_t bytes = 0;
  for (const TreeKind& k : TreeKinds()) {
    SCOPED_TRACE(k.name);
    EXPECT_TRUE(names.insert(k.name).second) << "kind names are unique";
    ASSERT_TRUE(k.available(s)) << "a snapshot after a rebuild has every kind";
    bytes += k.memory(s);
    if (k.layout == KindLayout::kStream) EXPECT_EQ(k.memory(s), 0u) << "the stream kinds walk the wide kinds' trees";
    else EXPECT_GT(k.memory(s), 0u);
    EXPECT_EQ(FindKind(k.tree, k.layout), &k);
    // Answered through the engine, as a query names it; recorded in that tree's counters.
    QueryOptions o{.scene_id = "room", .tree = k.tree};
    if (k.layout != KindLayout::kEmbree) o.layout = k.layout;
    const TreeCounters& counters = s.stats->of(k.tree);
    const uint64_t before = counters.rays.load();
    absl::StatusOr<QueryResult> r = AnswerOccluded(s, f.rays, o, std::chrono::steady_clock::now());
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(r->kind, &k) << "the kind that answered is the one asked for";
    ASSERT_EQ(r->occluded.size(), f.rays.size());
    size_t differ = 0;
    for (size_t i = 0; i < f.rays.size(); ++i) differ += r->occluded[i] != reference[i];
    // Ours answer as the binary SAH tree; Embree (robust) may differ on a ray through an edge.
    if (k.tree == TreeId::kEmbree) EXPECT_LE(differ, f.rays.size() / 500);
    else EXPECT_EQ(differ, 0u);
    EXPECT_EQ(counters.rays.load(), before + f.rays.size());
    EXPECT_EQ(r->stats.rays, f.rays.size());
  }
  EXPECT_EQ(TreeBytes(s), bytes) << "the snapshot's tree memory is the registry's sum";
  // Every tree a kind serves is named once (what /metrics labels srdh_auto_tree by).
  std::vector<std::string> trees = TreeNames();
  std::set<std::string> unique(trees.begin(), trees.end());
  EXPECT_EQ(unique.size(), trees.size());
  for (const TreeKind& k : TreeKinds()) EXPECT_TRUE(unique.count(TreeIdName(k.tree))) << k.name;
  EXPECT_EQ(SnapshotBytes(s), s.scene->MemoryBytes() + bytes);
}

TEST(EngineTest, AutoAnswersOnTheKindItTimedFastest) {
  Fixture f = Load();
  ASSERT_TRUE(f.snap);
  SceneSnapshot& s = *f.snap;
  ChooseAutoTree(s, f.training);
  size_t fast_kinds = 0;
  for (const TreeKind& k : TreeKinds()) fast_kinds += !k.counted;
  ASSERT_EQ(s.timings.size(), fast_kinds) << "one timing per fast kind";
  auto best = std::max_element(s.timings.begin(), s.timings.end(),
                               [](const TreeTiming& a, const TreeTiming& b) { return a.rays_per_second < b.rays_per_second; });
  EXPECT_EQ(best->tree, TreeIdName(s.auto_tree));
  EXPECT_NE(s.auto_reason.find(best->tree), std::string::npos) << s.auto_reason;
  absl::StatusOr<QueryResult> r = AnswerOccluded(s, f.rays, {.scene_id = "room"}, std::chrono::steady_clock::now());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(std::string(TreeIdName(r->kind->tree)), best->tree) << "AUTO answers on the timed kind's tree";
  EXPECT_EQ(r->kind->layout_name(s), best->layout) << "AUTO answers on the timed kind's layout";
}

TEST(EngineTest, OptionsThatDoNotFitAreRefusedNamingThem) {
  Fixture f = Load();
  ASSERT_TRUE(f.snap);
  auto refused = [&](QueryOptions o, const std::string& words) {
    absl::StatusOr<QueryResult> r = AnswerOccluded(*f.snap, f.rays, o, std::chrono::steady_clock::now());
    ASSERT_FALSE(r.ok());
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(r.status().message().find(words), std::string::npos) << r.status();
  };
  refused({.tree = TreeId::kEmbree, .want_steps = true}, "want_steps");
  refused({.tree = TreeId::kSrdh, .layout = KindLayout::kStream, .want_steps = true}, "want_steps");
  refused({.tree = TreeId::kSrdh, .layout = KindLayout::kEmbree}, "layout");
  // No SRDH tree in a first snapshot.
  auto first = std::make_shared<SceneSnapshot>(*f.snap);
  first->srdh.reset();
  first->srdh_wide.reset();
  absl::StatusOr<QueryResult> r = AnswerOccluded(*first, f.rays, {.scene_id = "room", .tree = TreeId::kSrdh}, std::chrono::steady_clock::now());
  EXPECT_EQ(r.status().code(), absl::StatusCode::kFailedPrecondition);
}

TEST(EngineTest, AStoredTreeIsCollapsedForTheRaySetAndNeverCostlierThanGreedily) {
  Fixture f = Load();
  ASSERT_TRUE(f.snap);
  const SceneSnapshot& s = *f.snap;
  srdh::testing::TempDir dir;
  const std::string path = dir / "srdh.tree";
  const std::string id(64, 'a');  // a content id's shape
  ASSERT_TRUE(WriteTreeFile(path, *s.srdh, 3, s.sah_kernel, id).ok());
  auto greedy = WithStoredTree(s, path, id);
  auto for_rays = WithStoredTree(s, path, id, f.training);
  ASSERT_TRUE(greedy.ok() && for_rays.ok()) << greedy.status().message() << " | " << for_rays.status().message();
  const WideTree& g = *(*greedy)->srdh_wide;
  const WideTree& r = *(*for_rays)->srdh_wide;
  // Wide8, or wide4 where the machine's SIMD path is SSE2 (DefaultWideLayout).
  auto check = [&](const auto& gw, const auto& rw, auto pick) {
    // The same leaves and answers; on the training rays, never more wide work than greedy (the
    // floor), and on this room strictly less.
    ASSERT_TRUE(ValidateWide(rw, *s.srdh, *s.scene).ok());
    auto work = [&](const auto& w, const std::vector<Ray>& rays) {
      WideCounters c = WideCost(w, *s.scene, rays);
      return c.nodes_visited + c.leaves_visited;
    };
    EXPECT_LE(work(rw, f.training), work(gw, f.training));
    EXPECT_LT(work(rw, f.training), work(gw, f.training)) << "the room's 16x16 rays gain nothing from the collapse";
    std::vector<uint8_t> a(f.rays.size()), b(f.rays.size());
    g.Occluded(*s.scene, f.rays, {}, a.data());
    r.Occluded(*s.scene, f.rays, {}, b.data());
    EXPECT_EQ(a, b);
    // What the rebuild builds for the same rays is what a reload builds: the same tree.
    auto rebuilt = WideTree::BuildForRays(*s.srdh, Kernel::kStored, *s.scene, f.training, r.layout);
    ASSERT_TRUE(rebuilt.ok());
    EXPECT_EQ(work(pick(*rebuilt), f.rays), work(rw, f.rays));
    // A ray set past kCollapseRays is strided, not refused.
    std::vector<Ray> many;
    while (many.size() <= WideTree::kCollapseRays) many.insert(many.end(), f.rays.begin(), f.rays.end());
    auto strided = WideTree::BuildForRays(*s.srdh, Kernel::kStored, *s.scene, many, r.layout);
    ASSERT_TRUE(strided.ok()) << strided.status();
    EXPECT_TRUE(ValidateWide(pick(*strided), *s.srdh, *s.scene).ok());
  };
  if (r.w8) check(*g.w8, *r.w8, [](const WideTree& t) -> const Wide8Bvh& { return *t.w8; });
  else check(*g.w4, *r.w4, [](const WideTree& t) -> const Wide4Bvh& { return *t.w4; });
}

}  // namespace
}  // namespace srdh::service
