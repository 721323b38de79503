#include "engine/stats_report.h"

#include <algorithm>

#include "core/simd/simd.h"

namespace srdh::service {
namespace {

LatencyReport Percentiles(const LatencyHistogram& h) { return {h.QuantileMs(0.5), h.QuantileMs(0.9), h.QuantileMs(0.99)}; }

}  // namespace

const char* PhaseName(int phase) {
  switch (phase) {
    case kPhaseQueued: return "PHASE_QUEUED";
    case kPhaseAllHits: return "PHASE_ALL_HITS";
    case kPhaseBuilding: return "PHASE_BUILDING";
    case kPhaseEvaluating: return "PHASE_EVALUATING";
    case kPhaseDone: return "PHASE_DONE";
    case kPhaseFailed: return "PHASE_FAILED";
    case kPhaseCancelled: return "PHASE_CANCELLED";
  }
  return "";
}

bool TreeCounted(TreeId tree) {
  const std::vector<TreeKind>& kinds = TreeKinds();
  return std::any_of(kinds.begin(), kinds.end(), [&](const TreeKind& k) { return k.tree == tree && k.counted; });
}

uint64_t TreeBytesOfLayout(const SceneSnapshot& snap, KindLayout layout) {
  uint64_t b = 0;
  for (const TreeKind& k : TreeKinds())
    if (k.layout == layout) b += k.memory(snap);
  return b;
}

std::vector<TreeReport> ReportTrees(const VersionStats& v) {
  // One row per tree: the kinds of a tree (its layouts) share its counters.
  std::vector<std::pair<TreeId, const TreeCounters*>> trees;
  for (const TreeKind& k : TreeKinds()) {
    const TreeCounters* c = &v.of(k.tree);
    if (std::none_of(trees.begin(), trees.end(), [&](const auto& t) { return t.second == c; })) trees.push_back({k.tree, c});
  }
  std::vector<TreeReport> out;
  for (auto [tree, c] : trees) {
    uint64_t q = c->queries.load();
    if (q == 0) continue;
    TreeReport t;
    uint64_t rays = c->rays.load(), occ = c->occluded.load(), steps = c->traversal_steps.load(), ns = c->busy_ns.load();
    t.version = v.version;
    t.tree = TreeIdName(tree);
    t.counted = TreeCounted(tree);
    t.queries = q;
    t.rays = rays;
    t.occluded = occ;
    t.occluded_fraction = rays ? double(occ) / rays : 0;
    t.traversal_steps = steps;
    t.rays_per_second = ns ? rays / (ns / 1e9) : 0;
    t.busy_seconds = ns / 1e9;
    t.latency = Percentiles(c->latency);
    t.counted_rays = c->counted_rays.load();
    t.wide_nodes = c->wide_nodes.load();
    t.wide_counted_rays = c->wide_counted_rays.load();
    for (size_t b = 0; b < c->latency_by_batch.size(); ++b) {
      uint64_t n = c->latency_by_batch[b].Count();
      if (n == 0) continue;
      t.by_batch.push_back({TreeCounters::kBatchClasses[b] == ~0ull ? 0 : TreeCounters::kBatchClasses[b], n, Percentiles(c->latency_by_batch[b])});
    }
    t.steps_per_ray = t.counted_rays ? double(steps) / t.counted_rays : 0;  // over the counted rays only
    out.push_back(std::move(t));
  }
  return out;
}

void FillObserved(const std::vector<std::shared_ptr<VersionStats>>& history, uint64_t version, double* reduction, uint64_t* rays) {
  for (const auto& v : history)
    if (v->version == version) {
      if (reduction) *reduction = v->observed.Reduction();
      if (rays) *rays = v->observed.Rays();
    }
}

SceneReport ReportScene(const SceneStatsInput& in) {
  SceneReport s;
  s.scene_id = in.id;
  s.name = in.name;
  for (const auto& v : in.history) {
    std::vector<TreeReport> rows = ReportTrees(*v);
    s.trees.insert(s.trees.end(), std::make_move_iterator(rows.begin()), std::make_move_iterator(rows.end()));
  }
  const SceneSnapshot& snap = *in.snapshot;
  s.auto_tree = TreeIdName(snap.auto_tree);
  s.auto_reason = snap.auto_reason;
  const TreeKind* auto_kind = AutoKind(snap);
  s.auto_layout = auto_kind && auto_kind->available(snap) ? auto_kind->layout_name(snap) : "";
  s.timings = snap.timings;
  s.simd = std::string(SimdPathName(ActiveSimdPath()));
  s.version = snap.version;
  s.ray_set_size = in.ray_set_size;
  s.rays_since_rebuild = in.rays_since_rebuild;
  s.rebuild = in.latest;
  if (s.rebuild && s.rebuild->phase == kPhaseDone) FillObserved(in.history, s.rebuild->version, &s.rebuild->observed_step_reduction, nullptr);
  s.rebuilds = in.rebuilds;
  for (RebuildRecordReport& r : s.rebuilds)
    if (r.phase == kPhaseDone) FillObserved(in.history, r.version, &r.observed_step_reduction, &r.observed_rays);
  return s;
}

StatsReport StatsReporter::Report(const std::string& scene_id) const {
  StatsReport report;
  if (scenes_)
    for (const SceneStatsInput& in : scenes_(scene_id)) {
      report.scenes.push_back(ReportScene(in));
      if (attached_) report.scenes.back().attached = attached_(in.id);
    }
  for (const ServerSource& fill : server_) fill(report.server);
  return report;
}

}  // namespace srdh::service
