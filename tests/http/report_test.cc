// The statistics report and what the HTTP side makes of it, in process and without gRPC (this
// test links srdh_http and the engine only): the latency histogram's buckets and percentiles,
// a report built from an engine snapshot that answered on every kind of the registry (every
// tree appears, the counters add up), the reporter that assembles it from its sources, the
// drift and learning policies, and the Prometheus families.
#include <gtest/gtest.h>

#include <algorithm>
#include <map>
#include <memory>
#include <set>
#include <string>

#include "core/scene/loaders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/workload/shadow_rays.h"
#include "engine/next_snapshot.h"
#include "engine/drift.h"
#include "engine/learning.h"
#include "engine/query_engine.h"
#include "engine/snapshot.h"
#include "engine/stats_report.h"
#include "engine/traffic.h"
#include "http/metrics.h"
#include "test_env.h"

namespace srdh::service {
namespace {

TEST(LatencyHistogramTest, BucketsAndPercentiles) {
  LatencyHistogram h;
  EXPECT_EQ(h.Count(), 0u);
  EXPECT_EQ(h.QuantileMs(0.5), 0);
  for (int us = 1; us <= 1000; ++us) h.Record(us);
  EXPECT_EQ(h.Count(), 1000u);
  // 8 buckets per power of two: every percentile within 1/16 of the value, plus a bucket.
  for (double q : {0.1, 0.5, 0.9, 0.99}) EXPECT_NEAR(h.QuantileMs(q), q, q * 0.07) << q;
  EXPECT_LE(h.QuantileMs(0.5), h.QuantileMs(0.9));
  EXPECT_LE(h.QuantileMs(0.9), h.QuantileMs(0.99));
  EXPECT_NEAR(h.QuantileMs(1.0), 1.0, 0.07);

  LatencyHistogram one;
  one.Record(5000);  // 5 ms
  for (double q : {0.01, 0.5, 1.0}) EXPECT_NEAR(one.QuantileMs(q), 5.0, 5.0 / 16);
  LatencyHistogram tiny;
  tiny.Record(0.2), tiny.Record(-3), tiny.Record(std::nan(""));  // below 1 us: the first bucket
  EXPECT_EQ(tiny.Count(), 3u);
  EXPECT_LT(tiny.QuantileMs(1.0), 0.002);
  LatencyHistogram huge;
  huge.Record(1e300);  // past the last octave: the last bucket, not out of bounds
  EXPECT_EQ(huge.Count(), 1u);
  EXPECT_GT(huge.QuantileMs(0.5), 1e8);
}

TEST(LatencyHistogramTest, BatchClasses) {
  TreeCounters c;
  for (uint64_t rays : {1ull, 256ull, 257ull, 4096ull, 70000ull}) c.Record(rays, 0, 0, 1000 * rays, true);
  EXPECT_EQ(c.latency_by_batch[0].Count(), 2u);  // up to 256 rays
  EXPECT_EQ(c.latency_by_batch[1].Count(), 2u);  // up to 4096
  EXPECT_EQ(c.latency_by_batch[2].Count(), 0u);  // up to 65536
  EXPECT_EQ(c.latency_by_batch[3].Count(), 1u);  // larger
  EXPECT_EQ(c.latency.Count(), 5u);
  EXPECT_EQ(c.queries.load(), 5u);
  EXPECT_EQ(c.rays.load(), 1 + 256 + 257 + 4096 + 70000u);
}

struct Fixture {
  std::shared_ptr<SceneSnapshot> snap;
  std::vector<Ray> rays, training;
};

/// The bundled room with an SRDH tree, as a rebuild publishes it (in memory), timed for auto.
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
  f.rays = GenerateShadowRays(*(*first)->scene, *(*first)->sah, view, {.resolution = 24})->rays;
  RaySet set;
  set.rays = GenerateShadowRays(*(*first)->scene, *(*first)->sah, view, {.resolution = 16, .seed = 7})->rays;
  f.training = set.rays;
  set.hits = *AllHitsEmbree(*(*first)->embree, set.rays);
  SrdhBuildOptions o;
  o.fallback_kernel = BestSahKernel(*(*first)->sah, *(*first)->scene, set.rays);
  Bvh srdh = *BuildSrdhBvh(*(*first)->scene, set, o);
  WideTree srdh_wide = *WideTree::Build(srdh, Kernel::kStored);
  auto next = WithSrdhTree(**first, {std::move(srdh), std::move(srdh_wide), o.fallback_kernel, *WideTree::Build(*(*first)->sah, o.fallback_kernel)}, 2);
  ChooseAutoTree(*next, f.training);
  f.snap = next;
  return f;
}

struct Answered {
  uint64_t queries = 0, rays = 0, occluded = 0, steps = 0, counted_rays = 0;
};

TEST(StatsReportTest, EveryRegistryTreeAppearsAndTheCountersAddUp) {
  Fixture f = Load();
  ASSERT_TRUE(f.snap);
  const SceneSnapshot& snap = *f.snap;
  std::map<std::string, Answered> want;
  // Each kind answers twice: a small batch and the whole set; each batch is one query.
  for (const TreeKind& k : TreeKinds()) {
    ASSERT_TRUE(k.available(snap)) << k.name;
    for (size_t n : {size_t{100}, f.rays.size()}) {
      QueryOptions o{.tree = k.tree, .want_steps = k.counted};
      if (k.layout != KindLayout::kEmbree) o.layout = k.layout;
      absl::StatusOr<QueryResult> r = AnswerOccluded(snap, std::span(f.rays).first(n), o, std::chrono::steady_clock::now());
      ASSERT_TRUE(r.ok()) << k.name << ": " << r.status();
      ASSERT_EQ(r->kind, &k);
      Answered& a = want[TreeIdName(k.tree)];
      a.queries += 1, a.rays += n, a.occluded += r->stats.occluded, a.steps += r->stats.counters.traversal_steps;
      if (k.counted) a.counted_rays += n;
    }
  }
  // A query that asks for no statistics adds nothing.
  ASSERT_TRUE(AnswerOccluded(snap, f.rays, {.tree = TreeId::kSah, .stats = StatsMode::kOff}, std::chrono::steady_clock::now()).ok());

  SceneStatsInput in{.id = "room-id", .name = "room", .snapshot = f.snap, .history = {f.snap->stats}, .ray_set_size = f.training.size(),
                     .rays_since_rebuild = 3};
  in.rebuilds = {{.job_id = "rb-a", .version = 2, .phase = kPhaseDone, .predicted_step_reduction = 0.25}};
  std::vector<Ray> sample = SampleRays(f.rays, 1.0);
  ASSERT_EQ(sample.size(), f.rays.size());  // fraction 1 keeps every ray
  ObserveSteps(snap, sample, 64);
  SceneReport s = ReportScene(in);

  std::vector<std::string> trees;
  for (const TreeReport& t : s.trees) trees.push_back(t.tree);
  EXPECT_EQ(trees, TreeNames());  // one row per tree, in the registry's order
  for (const TreeReport& t : s.trees) {
    const Answered& a = want.at(t.tree);
    EXPECT_EQ(t.version, 2u);
    EXPECT_EQ(t.queries, a.queries) << t.tree;
    EXPECT_EQ(t.rays, a.rays) << t.tree;
    EXPECT_EQ(t.occluded, a.occluded) << t.tree;
    EXPECT_EQ(t.traversal_steps, a.steps) << t.tree;
    EXPECT_EQ(t.counted_rays, a.counted_rays) << t.tree;
    EXPECT_EQ(t.counted, a.counted_rays > 0) << t.tree;  // the registry's: Embree counts no steps
    EXPECT_DOUBLE_EQ(t.occluded_fraction, double(a.occluded) / a.rays);
    EXPECT_DOUBLE_EQ(t.steps_per_ray, a.counted_rays ? double(a.steps) / a.counted_rays : 0);
    uint64_t batches = 0;
    for (const BatchLatencyReport& b : t.by_batch) batches += b.batches;
    EXPECT_EQ(batches, t.queries);
    EXPECT_GT(t.busy_seconds, 0);
    EXPECT_GT(t.latency.p99_ms, 0);
  }
  EXPECT_TRUE(want.count("embree") && !TreeCounted(TreeId::kEmbree));
  EXPECT_TRUE(TreeCounted(TreeId::kSrdh) && TreeCounted(TreeId::kSah));

  // auto's choice and its timings: one per fast kind, named as the registry names them.
  std::set<std::pair<std::string, std::string>> timed, fast;
  for (const TreeTiming& t : s.timings) timed.insert({t.tree, t.layout});
  for (const TreeKind& k : TreeKinds())
    if (!k.counted) fast.insert({TreeIdName(k.tree), k.layout_name(snap)});
  EXPECT_EQ(timed, fast);
  EXPECT_EQ(s.auto_tree, TreeIdName(snap.auto_tree));
  EXPECT_EQ(s.auto_layout, AutoKind(snap)->layout_name(snap));
  EXPECT_EQ(s.version, 2u);
  EXPECT_EQ(s.rays_since_rebuild, 3u);
  ASSERT_EQ(s.rebuilds.size(), 1u);
  EXPECT_EQ(s.rebuilds[0].observed_rays, sample.size());  // filled in from the version's ObservedSteps
  EXPECT_DOUBLE_EQ(s.rebuilds[0].observed_step_reduction, snap.stats->observed.Reduction());
  EXPECT_FALSE(s.rebuild);

  // The bytes by layout add up to the registry's total.
  uint64_t bytes = 0;
  for (KindLayout l : {KindLayout::kBinary, KindLayout::kWide, KindLayout::kStream, KindLayout::kEmbree}) bytes += TreeBytesOfLayout(snap, l);
  EXPECT_EQ(bytes, TreeBytes(snap));
  EXPECT_EQ(TreeBytesOfLayout(snap, KindLayout::kBinary), snap.sah->MemoryBytes() + snap.srdh->MemoryBytes());

  // Prometheus: the same figures, summed per tree; no step series for a tree that counts none.
  StatsReport report{.scenes = {s}, .server = {.scenes_stored = 4, .handler_threads = 64}};
  std::map<std::string, const prometheus::MetricFamily*> fam;
  std::vector<prometheus::MetricFamily> families = MetricFamilies(report);
  for (const auto& f2 : families) fam[f2.name] = &f2;
  auto series = [&](const std::string& name) {
    std::map<std::string, double> out;
    for (const auto& m : fam.at(name)->metric) {
      std::string tree;
      for (const auto& l : m.label)
        if (l.name == "tree") tree = l.value;
      out[tree] = fam.at(name)->type == prometheus::MetricType::Counter ? m.counter.value : m.gauge.value;
    }
    return out;
  };
  for (const auto& [tree, a] : want) EXPECT_EQ(series("srdh_queries_total").at(tree), a.queries) << tree;
  std::set<std::string> stepped;
  for (const auto& [tree, v] : series("srdh_traversal_steps_total")) stepped.insert(tree);
  EXPECT_EQ(stepped, (std::set<std::string>{"sah", "srdh"}));
  std::map<std::string, double> answering = series("srdh_auto_tree");
  EXPECT_EQ(answering.size(), TreeNames().size());
  EXPECT_EQ(answering.at(s.auto_tree), 1);
  EXPECT_EQ(series("srdh_scenes").at(""), 4);
  EXPECT_EQ(series("srdh_handler_threads").at(""), 64);
}

TEST(DriftPolicyTest, GrowthAndDrift) {
  SceneSnapshot snap;  // no SRDH tree: growth only
  RebuildPolicy p{.auto_rebuild = true, .auto_rebuild_min_rays = 256, .rebuild_drift = 0.1, .drift_window_rays = 100};
  EXPECT_FALSE(DecideRebuild(p, 1000, 255, snap).rebuild());
  EXPECT_EQ(DecideRebuild(p, 1000, 256, snap).why, RebuildDecision::kGrowth);
  EXPECT_FALSE(DecideRebuild(p, 4000, 999, snap).rebuild());  // 25% of the set is more
  EXPECT_EQ(DecideRebuild(p, 4000, 1000, snap).why, RebuildDecision::kGrowth);
  EXPECT_FALSE(DecideRebuild({.auto_rebuild = false}, 1000, 1000, snap).rebuild());

  snap.srdh = std::make_shared<const Bvh>();
  SetVersion(snap, 2);
  snap.stats->observed.Add(100, 50, 100, 100);  // first window: 50% fewer steps
  EXPECT_FALSE(DecideRebuild(p, 100000, 150, snap).rebuild());  // one window is no drift
  snap.stats->observed.Add(100, 65, 100, 100);  // 35%: 15 points down
  RebuildDecision d = DecideRebuild(p, 100000, 150, snap);
  EXPECT_EQ(d.why, RebuildDecision::kDrift);
  EXPECT_DOUBLE_EQ(d.baseline, 0.5);
  EXPECT_DOUBLE_EQ(d.last_window, 0.35);
  EXPECT_FALSE(DecideRebuild(p, 100000, 99, snap).rebuild());  // not a window of fresh rays yet
  EXPECT_FALSE(DecideRebuild({.rebuild_drift = 0.2, .drift_window_rays = 100}, 100000, 150, snap).rebuild());
  EXPECT_FALSE(DecideRebuild({.rebuild_drift = 0, .drift_window_rays = 100}, 100000, 150, snap).rebuild());
}

TEST(LearningPolicyTest, ShareAndClampByRole) {
  LearningPolicy p({.sample_traffic = 0.01});
  SampleShare unset = p.Share(0, Role::kQuery);
  EXPECT_EQ(unset.applied, 0.01);
  EXPECT_FALSE(unset.clamped);
  SampleShare low = p.Share(0.005, Role::kQuery);  // below the server's share: as asked
  EXPECT_EQ(low.applied, 0.005);
  EXPECT_FALSE(low.clamped);
  SampleShare high = p.Share(0.5, Role::kQuery);
  EXPECT_TRUE(high.clamped);
  EXPECT_EQ(high.asked, 0.5);
  EXPECT_EQ(high.applied, 0.01);
  SampleShare writer = p.Share(0.5, Role::kWrite);
  EXPECT_FALSE(writer.clamped);
  EXPECT_EQ(writer.applied, 0.5);
  // A reported sample: at most ceil(1% of the rays answered) below the write role.
  EXPECT_EQ(p.ReportedKept(500, 10000, Role::kQuery), 100u);
  EXPECT_EQ(p.ReportedKept(500, 10001, Role::kQuery), 101u);
  EXPECT_EQ(p.ReportedKept(50, 10000, Role::kQuery), 50u);
  EXPECT_EQ(p.ReportedKept(500, 10000, Role::kAdmin), 500u);
}

TEST(LearningPolicyTest, DecidesAsTheRebuildPolicy) {
  RebuildPolicy r{.auto_rebuild = true, .auto_rebuild_min_rays = 256, .rebuild_drift = 0.1, .drift_window_rays = 100};
  LearningPolicy p({.rebuild = r});
  SceneSnapshot snap;
  snap.srdh = std::make_shared<const Bvh>();
  SetVersion(snap, 2);
  snap.stats->observed.Add(100, 50, 100, 100);
  snap.stats->observed.Add(100, 65, 100, 100);
  EXPECT_EQ(p.Decide(1000, 256, snap).why, RebuildDecision::kGrowth);
  EXPECT_EQ(p.Decide(100000, 150, snap).why, RebuildDecision::kDrift);
  EXPECT_EQ(p.Drifted(100000, snap).why, RebuildDecision::kDrift);  // drift alone, whatever the growth
  EXPECT_FALSE(p.Drifted(99, snap).rebuild());
  LearningPolicy off({.rebuild = {.auto_rebuild = false, .rebuild_drift = 0.1, .drift_window_rays = 100}});
  EXPECT_FALSE(off.Decide(100000, 150, snap).rebuild());
  EXPECT_EQ(off.Drifted(150, snap).why, RebuildDecision::kDrift);
}

TEST(StatsReporterTest, EachSourceFillsItsPart) {
  StatsReporter empty;
  StatsReport none = empty.Report();
  EXPECT_TRUE(none.scenes.empty());
  EXPECT_EQ(none.server.scenes_stored, 0u);

  SceneSnapshot snap;
  SetVersion(snap, 3);
  auto shared = std::make_shared<const SceneSnapshot>(snap);
  StatsReporter stats;
  std::vector<std::string> asked;
  stats.SetScenes([&](const std::string& id) {
    asked.push_back(id);
    std::vector<SceneStatsInput> in;
    for (const char* s : {"a", "b"})
      if (id.empty() || id == s) in.push_back({.id = s, .name = s, .snapshot = shared, .history = {snap.stats}, .ray_set_size = 7});
    return in;
  });
  stats.SetAttached([](const std::string& id) { return AttachedReport{.watchers = id == "b" ? 2u : 0u}; });
  stats.AddServer([](ServerReport& r) { r.scenes_stored = 5; });
  stats.AddServer([](ServerReport& r) { r.calls_in_flight = 1; });
  StatsReport all = stats.Report();
  ASSERT_EQ(all.scenes.size(), 2u);
  EXPECT_EQ(all.scenes[0].scene_id, "a");
  EXPECT_EQ(all.scenes[0].version, 3u);
  EXPECT_EQ(all.scenes[0].ray_set_size, 7u);
  EXPECT_EQ(all.scenes[1].attached.watchers, 2u);
  EXPECT_EQ(all.server.scenes_stored, 5u);
  EXPECT_EQ(all.server.calls_in_flight, 1u);
  StatsReport one = stats.Report("b");
  ASSERT_EQ(one.scenes.size(), 1u);
  EXPECT_EQ(one.scenes[0].scene_id, "b");
  EXPECT_EQ(asked, (std::vector<std::string>{"", "b"}));
}

TEST(TrafficTest, SamplesAreIndependentDrawsOfTheFraction) {
  std::vector<Ray> rays(20000);
  for (size_t i = 0; i < rays.size(); ++i) rays[i].org = {float(i), 0, 0};
  EXPECT_TRUE(SampleRays(rays, 0).empty());
  EXPECT_EQ(SampleRays(rays, 1).size(), rays.size());
  std::vector<Ray> a = SampleRays(rays, 0.1), b = SampleRays(rays, 0.1);
  EXPECT_NEAR(double(a.size()), 2000, 200);
  EXPECT_NEAR(double(b.size()), 2000, 200);
  // Independent draws: every ray as likely, whatever its place (the first and last quarters
  // alike), and the gaps between drawn rays geometric (about 10% of them are 1).
  size_t first = 0, last = 0, adjacent = 0;
  for (int k = 0; k < 50; ++k) {
    std::vector<Ray> s = SampleRays(rays, 0.1);
    for (size_t j = 0; j < s.size(); ++j) {
      first += s[j].org.x < 5000, last += s[j].org.x >= 15000;
      adjacent += j > 0 && s[j].org.x == s[j - 1].org.x + 1;
      if (j > 0) ASSERT_GT(s[j].org.x, s[j - 1].org.x) << "each ray at most once, in order";
    }
  }
  EXPECT_NEAR(double(first), 50 * 500, 50 * 500 * 0.05);
  EXPECT_NEAR(double(last), 50 * 500, 50 * 500 * 0.05);
  EXPECT_NEAR(double(adjacent) / (50 * 2000), 0.1, 0.01);
  EXPECT_NEAR(double(SampleRays(rays, 0.001).size()), 20, 15);
  bool same = a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin(), [](const Ray& x, const Ray& y) { return x.org.x == y.org.x; });
  EXPECT_FALSE(same);  // another call, another salt
}

}  // namespace
}  // namespace srdh::service
