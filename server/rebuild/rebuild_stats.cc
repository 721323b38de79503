#include "rebuild/rebuild_stats.h"

namespace srdh::service {

RebuildReport ReportJob(const SceneStore& store, const JobStatus& s) {
  RebuildReport r{.job_id = s.job_id, .scene_id = s.scene_id, .phase = s.phase, .progress = s.progress, .eta_seconds = s.eta_seconds,
                  .ray_set_size = s.ray_set_size, .predicted_step_reduction = s.predicted_step_reduction, .version = s.version,
                  .error = s.error, .all_hits_ms = s.all_hits_ms, .build_ms = s.build_ms, .restricted_subtrees = s.restricted_subtrees, .note = s.note,
                  .replica = store.replica()};
  if (s.phase == kPhaseDone)
    if (std::shared_ptr<SceneEntry> e = store.Find(s.scene_id)) FillObserved(e->History(), s.version, &r.observed_step_reduction, nullptr);
  return r;
}

std::vector<SceneStatsInput> SceneStatsInputs(const SceneStore& store, const RebuildManager& rebuilds, const std::string& scene_id) {
  std::vector<SceneStatsInput> inputs;
  for (const auto& e : store.List()) {
    if (!scene_id.empty() && e->id() != scene_id) continue;
    SceneStatsInput in{.id = e->id(), .name = e->name(), .snapshot = e->Snapshot(), .history = e->History(),
                       .ray_set_size = e->RaySetSize(), .rays_since_rebuild = e->RaysSinceBuild()};
    for (const RebuildRecord& r : e->Rebuilds())
      in.rebuilds.push_back({.job_id = r.job_id, .version = r.version, .phase = r.phase, .ray_set_size = r.ray_set_size,
                             .build_ms = r.build_ms, .predicted_step_reduction = r.predicted_step_reduction, .error = r.error});
    if (std::optional<JobStatus> j = rebuilds.Latest(e->id())) in.latest = ReportJob(store, *j);
    inputs.push_back(std::move(in));
  }
  return inputs;
}

void AddStoreStats(StatsReporter& stats, const SceneStore& store, const RebuildManager& rebuilds) {
  stats.SetScenes([&store, &rebuilds](const std::string& scene_id) { return SceneStatsInputs(store, rebuilds, scene_id); });
  stats.AddServer([&store](ServerReport& r) {
    r.scenes_stored = store.Stored();
    r.scenes_resident = store.List().size();
    r.scene_loads = store.Loads();
    r.scene_evictions = store.Evictions();
    r.memory_bytes = store.MemoryInUse();
  });
}

}  // namespace srdh::service
