#include "http/metrics.h"

#include <prometheus/metric_family.h>

#include <map>

namespace srdh::service {
namespace {

using prometheus::ClientMetric;
using prometheus::MetricFamily;
using prometheus::MetricType;

MetricFamily Family(const char* name, const char* help, MetricType type) {
  MetricFamily f;
  f.name = name;
  f.help = help;
  f.type = type;
  return f;
}

void Add(MetricFamily& f, std::vector<ClientMetric::Label> labels, double v) {
  ClientMetric m;
  m.label = std::move(labels);
  (f.type == MetricType::Counter ? m.counter.value : m.gauge.value) = v;
  f.metric.push_back(std::move(m));
}

/// One tree of one scene, summed over its versions (counters), with the latency of its newest
/// version that answered anything.
struct TreeSum {
  double queries = 0, rays = 0, occluded = 0, steps = 0, counted = 0, busy_seconds = 0;
  bool counted_tree = false;  ///< the registry counts this tree's steps (not Embree's)
  const TreeReport* newest = nullptr;
};

/// One scene's trees, each summed over its versions, by tree name.
std::map<std::string, TreeSum> SumTrees(const SceneReport& s) {
  std::map<std::string, TreeSum> trees;
  for (const TreeReport& t : s.trees) {
    TreeSum& ts = trees[t.tree];
    ts.queries += t.queries, ts.rays += t.rays, ts.occluded += t.occluded, ts.steps += t.traversal_steps;
    ts.counted += t.counted_rays;
    ts.busy_seconds += t.busy_seconds;
    ts.counted_tree = t.counted;
    if (!ts.newest || t.version > ts.newest->version) ts.newest = &t;
  }
  return trees;
}

/// The per-tree families: batches, rays, occluded rays, steps and counted rays (counted trees only), busy
/// time, and the newest answering version's latency quantiles (all batches, then by batch size class).
void AppendTreeFamilies(const StatsReport& report, std::vector<MetricFamily>& out) {
  MetricFamily queries = Family("srdh_queries_total", "Occlusion batches answered", MetricType::Counter);
  MetricFamily rays = Family("srdh_rays_total", "Shadow rays answered", MetricType::Counter);
  MetricFamily occluded = Family("srdh_occluded_rays_total", "Shadow rays answered occluded", MetricType::Counter);
  MetricFamily steps = Family("srdh_traversal_steps_total", "Traversal steps of the rays answered on the counted (binary) path",
                              MetricType::Counter);
  MetricFamily counted = Family("srdh_counted_rays_total", "Rays answered on the counted (binary) path: steps per ray is "
                                "rate(srdh_traversal_steps_total) / rate(srdh_counted_rays_total)", MetricType::Counter);
  MetricFamily busy = Family("srdh_busy_seconds_total", "Time spent answering batches", MetricType::Counter);
  MetricFamily latency = Family("srdh_batch_latency_seconds", "Batch latency quantiles of the newest version that answered, "
                                "by batch size class (batch_rays: up to that many rays; +Inf: any)", MetricType::Gauge);
  for (const SceneReport& s : report.scenes) {
    const std::string& id = s.scene_id;
    std::map<std::string, TreeSum> trees = SumTrees(s);
    for (const auto& [tree, ts] : trees) {
      std::vector<ClientMetric::Label> l = {{"scene", id}, {"tree", tree}};
      Add(queries, l, ts.queries);
      Add(rays, l, ts.rays);
      Add(occluded, l, ts.occluded);
      Add(busy, l, ts.busy_seconds);
      if (ts.counted_tree) {  // a tree whose traversal is not counted (Embree's) has no series, not 0
        Add(steps, l, ts.steps);
        Add(counted, l, ts.counted);
      }
      auto quantiles = [&](const LatencyReport& p, const std::string& batch) {
        for (auto [q, v] : {std::pair{"0.5", p.p50_ms}, std::pair{"0.9", p.p90_ms}, std::pair{"0.99", p.p99_ms}}) {
          std::vector<ClientMetric::Label> ql = l;
          ql.push_back({"batch_rays", batch});
          ql.push_back({"quantile", q});
          Add(latency, ql, v / 1000);
        }
      };
      quantiles(ts.newest->latency, "+Inf");
      for (const BatchLatencyReport& b : ts.newest->by_batch)
        if (b.max_rays != 0) quantiles(b.latency, std::to_string(b.max_rays));
    }
  }
  out.push_back(std::move(queries));
  out.push_back(std::move(rays));
  out.push_back(std::move(occluded));
  out.push_back(std::move(steps));
  out.push_back(std::move(counted));
  out.push_back(std::move(busy));
  out.push_back(std::move(latency));
}

/// The serving version, what TREE_AUTO answers with and the timings it chose by, and the ray set's size.
void AppendServingFamilies(const StatsReport& report, std::vector<MetricFamily>& out) {
  MetricFamily version = Family("srdh_tree_version", "The tree version that answers the scene's queries now", MetricType::Gauge);
  MetricFamily answering = Family("srdh_auto_tree", "1 for the tree that TREE_AUTO answers with", MetricType::Gauge);
  MetricFamily answering_layout = Family("srdh_auto_layout", "1 for the measured tree and layout that TREE_AUTO answers on, 0 for "
                                         "the other measured ones (the series of srdh_tree_measured_rays_per_second)", MetricType::Gauge);
  MetricFamily timed = Family("srdh_tree_measured_rays_per_second", "Each tree's rate in each layout on a sample of the ray set after "
                              "the last rebuild (one thread): what TREE_AUTO chose by", MetricType::Gauge);
  MetricFamily ray_set = Family("srdh_ray_set_rays", "Representative rays held", MetricType::Gauge);
  for (const SceneReport& s : report.scenes) {
    const std::string& id = s.scene_id;
    const uint64_t newest_version = s.version;  // the serving one, also after a restart loaded a stored tree
    Add(version, {{"scene", id}}, static_cast<double>(newest_version));
    for (const std::string& tree : TreeNames()) Add(answering, {{"scene", id}, {"tree", tree}}, s.auto_tree == tree ? 1 : 0);
    for (const TreeTiming& t : s.timings) {
      std::vector<ClientMetric::Label> l = {{"scene", id}, {"tree", t.tree}, {"layout", t.layout}};
      Add(timed, l, t.rays_per_second);
      Add(answering_layout, l, t.tree == s.auto_tree && t.layout == s.auto_layout ? 1 : 0);
    }
    Add(ray_set, {{"scene", id}}, static_cast<double>(s.ray_set_size));
  }
  out.push_back(std::move(version));
  out.push_back(std::move(answering));
  out.push_back(std::move(answering_layout));
  out.push_back(std::move(timed));
  out.push_back(std::move(ray_set));
}

/// What attached clients answered and sampled on their own copies, and the WatchTree streams open.
void AppendAttachedFamilies(const StatsReport& report, std::vector<MetricFamily>& out) {
  MetricFamily attached_rays = Family("srdh_attached_rays_total", "Shadow rays attached clients answered on their own copy of the "
                                      "scene's trees (WatchTree), as they reported them (ReportTraffic)", MetricType::Counter);
  MetricFamily attached_sampled = Family("srdh_attached_sampled_rays_total", "Attached clients' sampled rays taken into the ray set",
                                         MetricType::Counter);
  MetricFamily watchers = Family("srdh_attached_watchers", "WatchTree streams open now", MetricType::Gauge);
  for (const SceneReport& s : report.scenes) {
    const std::string& id = s.scene_id;
    Add(attached_rays, {{"scene", id}}, static_cast<double>(s.attached.rays_answered));
    Add(attached_sampled, {{"scene", id}}, static_cast<double>(s.attached.rays_sampled));
    Add(watchers, {{"scene", id}}, static_cast<double>(s.attached.watchers));
  }
  out.push_back(std::move(attached_rays));
  out.push_back(std::move(attached_sampled));
  out.push_back(std::move(watchers));
}

/// The ray set's growth since the serving version, rebuilds by phase, the newest one's state, and the
/// serving version's predicted and observed step reductions.
void AppendRebuildFamilies(const StatsReport& report, std::vector<MetricFamily>& out) {
  MetricFamily growth = Family("srdh_ray_set_added_since_rebuild_rays", "Rays added to the ray set since the serving version was built",
                               MetricType::Gauge);
  MetricFamily rebuilds = Family("srdh_rebuilds_total", "Rebuild jobs finished, by phase", MetricType::Counter);
  MetricFamily running = Family("srdh_rebuild_running", "1 while a rebuild of the scene is queued or running", MetricType::Gauge);
  MetricFamily progress = Family("srdh_rebuild_progress_ratio", "The newest rebuild's progress (0..1)", MetricType::Gauge);
  MetricFamily predicted = Family("srdh_predicted_step_reduction_ratio", "The serving version's step reduction over the SAH tree "
                                  "on its training rays", MetricType::Gauge);
  MetricFamily observed = Family("srdh_observed_step_reduction_ratio", "The serving version's step reduction over the SAH tree on "
                                 "sampled live traffic (--sample-traffic; absent until observed)", MetricType::Gauge);
  for (const SceneReport& s : report.scenes) {
    const std::string& id = s.scene_id;
    const uint64_t newest_version = s.version;  // the serving one, also after a restart loaded a stored tree
    Add(growth, {{"scene", id}}, static_cast<double>(s.rays_since_rebuild));
    std::map<std::string, double> by_phase = {{PhaseName(kPhaseDone), 0}, {PhaseName(kPhaseFailed), 0}, {PhaseName(kPhaseCancelled), 0}};
    for (const RebuildRecordReport& r : s.rebuilds) by_phase[PhaseName(r.phase)] += 1;
    for (const auto& [phase, n] : by_phase) Add(rebuilds, {{"scene", id}, {"phase", phase}}, n);
    bool busy_now = s.rebuild && s.rebuild->phase < kPhaseDone;
    Add(running, {{"scene", id}}, busy_now ? 1 : 0);
    if (s.rebuild) Add(progress, {{"scene", id}}, s.rebuild->progress);
    for (const RebuildRecordReport& r : s.rebuilds)
      if (r.phase == kPhaseDone && r.version == newest_version) {
        Add(predicted, {{"scene", id}}, r.predicted_step_reduction);
        if (r.observed_rays > 0) Add(observed, {{"scene", id}}, r.observed_step_reduction);
      }
  }
  out.push_back(std::move(growth));
  out.push_back(std::move(rebuilds));
  out.push_back(std::move(running));
  out.push_back(std::move(progress));
  out.push_back(std::move(predicted));
  out.push_back(std::move(observed));
}

/// The scenes stored and in memory, their loads and evictions, and the memory they hold.
void AppendStoreFamilies(const ServerReport& server, std::vector<MetricFamily>& out) {
  MetricFamily scenes = Family("srdh_scenes", "Scenes stored (in the data directory, as of the last poll)", MetricType::Gauge);
  MetricFamily resident = Family("srdh_scenes_resident", "Scenes in this replica's memory", MetricType::Gauge);
  MetricFamily loads = Family("srdh_scene_loads_total", "Scenes loaded into memory (at start, on a first query, at a poll, by an upload)", MetricType::Counter);
  MetricFamily evictions = Family("srdh_scene_evictions_total", "Scenes evicted under --memory-budget-mib (least recently used first)", MetricType::Counter);
  MetricFamily memory = Family("srdh_memory_bytes", "Bytes held by scenes, trees and ray sets", MetricType::Gauge);
  Add(scenes, {}, static_cast<double>(server.scenes_stored));
  Add(resident, {}, static_cast<double>(server.scenes_resident));
  Add(loads, {}, static_cast<double>(server.scene_loads));
  Add(evictions, {}, static_cast<double>(server.scene_evictions));
  Add(memory, {}, static_cast<double>(server.memory_bytes));
  out.push_back(std::move(scenes));
  out.push_back(std::move(resident));
  out.push_back(std::move(loads));
  out.push_back(std::move(evictions));
  out.push_back(std::move(memory));
}

/// The calls and streams being handled, and those refused, ended or clamped.
void AppendCallFamilies(const ServerReport& server, std::vector<MetricFamily>& out) {
  // Handler threads: the synchronous server holds one per call in flight, and answers calls
  // beyond --max-threads RESOURCE_EXHAUSTED before any handler (so those are not counted here).
  MetricFamily in_flight = Family("srdh_calls_in_flight", "srdh.v1 calls being handled now; each holds a handler thread "
                                  "(near srdh_handler_threads: new calls are being refused)", MetricType::Gauge);
  MetricFamily threads = Family("srdh_handler_threads", "gRPC handler threads (--max-threads)", MetricType::Gauge);
  MetricFamily streams_open = Family("srdh_streams_open", "Streams open now (OccludedStream, IntersectStream, SubmitRays, UploadScene, "
                                     "WatchRebuild)", MetricType::Gauge);
  MetricFamily streams_refused = Family("srdh_streams_refused_total", "Streams refused RESOURCE_EXHAUSTED: their client held "
                                        "--max-streams-per-client already", MetricType::Counter);
  MetricFamily streams_idle = Family("srdh_streams_idle_ended_total", "Streams ended after --stream-idle-seconds blocked on their "
                                     "client", MetricType::Counter);
  MetricFamily clamped = Family("srdh_sample_fraction_clamped_total", "Occluded requests below the write role whose sample_fraction "
                                "was lowered to --sample-traffic", MetricType::Counter);
  Add(in_flight, {}, static_cast<double>(server.calls_in_flight));
  Add(threads, {}, static_cast<double>(server.handler_threads));
  Add(streams_open, {}, static_cast<double>(server.streams_open));
  Add(streams_refused, {}, static_cast<double>(server.streams_refused));
  Add(streams_idle, {}, static_cast<double>(server.streams_idle_ended));
  Add(clamped, {}, static_cast<double>(server.sample_clamped));
  out.push_back(std::move(in_flight));
  out.push_back(std::move(threads));
  out.push_back(std::move(streams_open));
  out.push_back(std::move(streams_refused));
  out.push_back(std::move(streams_idle));
  out.push_back(std::move(clamped));
}

/// The shared-memory regions, their bytes and doorbells, and the batches answered through them.
void AppendShmFamilies(const ServerReport& server, std::vector<MetricFamily>& out) {
  MetricFamily shm_regions = Family("srdh_shm_regions", "Shared-memory regions mapped now (RegisterRegion), all clients together", MetricType::Gauge);
  MetricFamily shm_bytes = Family("srdh_shm_bytes", "Bytes of shared-memory regions mapped now", MetricType::Gauge);
  MetricFamily shm_doorbells = Family("srdh_shm_doorbells", "Doorbells bound now (each serves one region's control block on a thread)",
                                      MetricType::Gauge);
  MetricFamily shm_batches = Family("srdh_shm_batches_total", "Batches answered through shared memory: by a call naming the region "
                                    "(path=\"call\") or rung on a doorbell (path=\"doorbell\")", MetricType::Counter);
  Add(shm_regions, {}, static_cast<double>(server.shm_regions));
  Add(shm_bytes, {}, static_cast<double>(server.shm_bytes));
  Add(shm_doorbells, {}, static_cast<double>(server.shm_doorbells));
  Add(shm_batches, {{"path", "call"}}, static_cast<double>(server.shm_batches));
  Add(shm_batches, {{"path", "doorbell"}}, static_cast<double>(server.shm_doorbell_batches));
  out.push_back(std::move(shm_regions));
  out.push_back(std::move(shm_bytes));
  out.push_back(std::move(shm_doorbells));
  out.push_back(std::move(shm_batches));
}

}  // namespace

// Names follow Prometheus' conventions: base units in the names (seconds, bytes, rays,
// ratios), `_total` on counters. Labels stay bounded: scene, tree (srdh, sah, embree), and
// per family a fixed set more (phase, quantile, batch size class, layout); no label per tree
// version, which would grow with every rebuild: counters are summed over a scene's versions
// and `srdh_tree_version` says which version serves.
// The families come in a fixed order: per tree, serving, attached, rebuild, store, calls, shared memory.
std::vector<MetricFamily> MetricFamilies(const StatsReport& report) {
  std::vector<MetricFamily> out;
  AppendTreeFamilies(report, out);
  AppendServingFamilies(report, out);
  AppendAttachedFamilies(report, out);
  AppendRebuildFamilies(report, out);
  AppendStoreFamilies(report.server, out);
  AppendCallFamilies(report.server, out);
  AppendShmFamilies(report.server, out);
  return out;
}

}  // namespace srdh::service
