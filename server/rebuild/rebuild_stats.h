// What the store and the rebuild jobs hand the statistics report (engine/stats_report.h):
// each resident scene's input with its newest rebuild job, and the store's counters; and a
// job's status as WatchRebuild and the report show it.
#pragma once

#include <string>
#include <vector>

#include "engine/stats_report.h"
#include "rebuild/rebuild.h"
#include "store/scene_store.h"

namespace srdh::service {

/// A rebuild job's status, this replica named, and once DONE the step reduction observed on
/// its version's live rays.
RebuildReport ReportJob(const SceneStore& store, const JobStatus& s);

/// The input of every resident scene (only `scene_id`'s when it is not empty): its serving
/// snapshot, counters, ray set, finished rebuilds and newest job.
std::vector<SceneStatsInput> SceneStatsInputs(const SceneStore& store, const RebuildManager& rebuilds, const std::string& scene_id);

/// Sets `stats`' scene source to SceneStatsInputs, and adds the store's counters (scenes
/// stored, resident, loaded and evicted, memory in use) to its process part. `store` and
/// `rebuilds` outlive the reads.
void AddStoreStats(StatsReporter& stats, const SceneStore& store, const RebuildManager& rebuilds);

}  // namespace srdh::service
