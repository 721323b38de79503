#include "service/metrics.h"

#include <prometheus/metric_family.h>

namespace srdh::service {

std::vector<prometheus::MetricFamily> StatsCollectable::Collect() const {
  using prometheus::ClientMetric;
  using prometheus::MetricFamily;
  using prometheus::MetricType;
  v1::GetStatsResponse stats;
  service_.CollectStats("", &stats);
  auto family = [](const char* name, const char* help, MetricType type) {
    MetricFamily f;
    f.name = name;
    f.help = help;
    f.type = type;
    return f;
  };
  MetricFamily queries = family("srdh_queries_total", "Occlusion batches answered", MetricType::Counter);
  MetricFamily rays = family("srdh_rays_total", "Shadow rays answered", MetricType::Counter);
  MetricFamily occluded = family("srdh_occluded_rays_total", "Shadow rays answered occluded", MetricType::Counter);
  MetricFamily steps = family("srdh_traversal_steps_total", "Node boxes tested (0 for embree)", MetricType::Counter);
  MetricFamily spr = family("srdh_steps_per_ray", "Traversal steps per ray", MetricType::Gauge);
  MetricFamily rps = family("srdh_rays_per_second", "Rays per second of time spent answering", MetricType::Gauge);
  MetricFamily lat = family("srdh_batch_latency_ms", "Batch latency quantiles", MetricType::Gauge);
  MetricFamily timed = family("srdh_tree_measured_rays_per_second", "Each tree's rate on a sample of the ray set after the last rebuild (one thread); auto=1 marks what TREE_AUTO answers with", MetricType::Gauge);
  MetricFamily scenes = family("srdh_scenes", "Scenes stored", MetricType::Gauge);
  MetricFamily memory = family("srdh_memory_bytes", "Bytes held by scenes and trees", MetricType::Gauge);
  MetricFamily rebuilds = family("srdh_rebuilds_total", "Rebuild jobs finished, by phase", MetricType::Counter);
  for (const auto& s : stats.scenes()) {
    std::map<std::string, double> by_phase;
    for (const auto& r : s.rebuilds()) by_phase[v1::Phase_Name(r.phase())] += 1;
    for (const auto& [phase, n] : by_phase) {
      ClientMetric m;
      m.label = {{"scene", s.scene_id()}, {"phase", phase}};
      m.counter.value = n;
      rebuilds.metric.push_back(m);
    }
    for (const auto& t : s.timings()) {
      ClientMetric m;
      m.label = {{"scene", s.scene_id()}, {"tree", t.tree()}, {"layout", t.layout()}, {"auto", t.tree() == s.auto_tree() ? "1" : "0"}};
      m.gauge.value = t.rays_per_second();
      timed.metric.push_back(m);
    }
    for (const auto& t : s.trees()) {
      std::vector<ClientMetric::Label> labels = {{"scene", s.scene_id()}, {"tree", t.tree()}, {"version", std::to_string(t.version())}};
      auto add = [&](MetricFamily& f, double v, bool counter) {
        ClientMetric m;
        m.label = labels;
        (counter ? m.counter.value : m.gauge.value) = v;
        f.metric.push_back(m);
      };
      add(queries, t.queries(), true);
      add(rays, t.rays(), true);
      add(occluded, t.occluded(), true);
      add(steps, t.traversal_steps(), true);
      add(spr, t.steps_per_ray(), false);
      add(rps, t.rays_per_second(), false);
      for (auto [q, v] : {std::pair{"0.5", t.latency().p50_ms()}, std::pair{"0.9", t.latency().p90_ms()}, std::pair{"0.99", t.latency().p99_ms()}}) {
        ClientMetric m;
        m.label = labels;
        m.label.push_back({"quantile", q});
        m.gauge.value = v;
        lat.metric.push_back(m);
      }
    }
  }
  ClientMetric n;
  n.gauge.value = stats.scenes_size();
  scenes.metric.push_back(n);
  ClientMetric mem;
  mem.gauge.value = static_cast<double>(store_.MemoryInUse());
  memory.metric.push_back(mem);
  return {queries, rays, occluded, steps, spr, rps, lat, timed, scenes, memory, rebuilds};
}

}  // namespace srdh::service
