// The statistics as plain data: one report, built at read time (StatsReporter) from the
// counters the query path bumps (engine/stats.h), the scenes' snapshots, and what the layers
// above hand in. GetStats (rpc/convert.cc), /api/stats (http/stats_json.cc), /metrics
// (http/metrics.cc) and the dashboard each format this report; none of them reads a counter
// itself. No proto here: the fields mirror srdh.v1's GetStatsResponse, which comments each one.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "engine/query_engine.h"
#include "engine/snapshot.h"
#include "engine/stats.h"

namespace srdh::service {

/// A rebuild job's phases, with srdh.v1.Phase's values.
enum RebuildPhase : int {
  kPhaseQueued = 0, kPhaseAllHits = 1, kPhaseBuilding = 2, kPhaseEvaluating = 3,
  kPhaseDone = 4, kPhaseFailed = 5, kPhaseCancelled = 6,
};
/// "PHASE_QUEUED" ... "PHASE_CANCELLED", as srdh.v1 names them; "" for another value.
const char* PhaseName(int phase);

struct LatencyReport {
  double p50_ms = 0, p90_ms = 0, p99_ms = 0;
};

struct BatchLatencyReport {
  uint64_t max_rays = 0;  ///< 0: any larger
  uint64_t batches = 0;
  LatencyReport latency;
};

/// One tree of one version (the kinds of a tree share its counters).
struct TreeReport {
  uint64_t version = 0;
  std::string tree;    ///< TreeIdName
  bool counted = false;  ///< some kind of this tree counts its steps (the registry's); Embree: no
  uint64_t queries = 0, rays = 0, occluded = 0, traversal_steps = 0;
  double occluded_fraction = 0, steps_per_ray = 0, rays_per_second = 0, busy_seconds = 0;
  LatencyReport latency;
  uint64_t counted_rays = 0, wide_nodes = 0, wide_counted_rays = 0;
  std::vector<BatchLatencyReport> by_batch;  ///< classes with batches only
};

/// A rebuild job as WatchRebuild sees it.
struct RebuildReport {
  std::string job_id, scene_id;
  int phase = kPhaseQueued;
  double progress = 0, eta_seconds = -1;
  uint64_t ray_set_size = 0;
  double predicted_step_reduction = 0, observed_step_reduction = 0;
  uint64_t version = 0;
  std::string error;
  double all_hits_ms = 0, build_ms = 0;
  uint64_t restricted_subtrees = 0;
  std::string note, replica;
};

/// A finished rebuild in a scene's history.
struct RebuildRecordReport {
  std::string job_id;
  uint64_t version = 0;
  int phase = kPhaseQueued;
  uint64_t ray_set_size = 0;
  double build_ms = 0, predicted_step_reduction = 0;
  std::string error;
  double observed_step_reduction = 0;
  uint64_t observed_rays = 0;  ///< 0: nothing observed yet
};

/// Attached clients of one scene (WatchTree, ReportTraffic), since the server started.
struct AttachedReport {
  uint64_t watchers = 0;       ///< WatchTree streams open now
  uint64_t rays_answered = 0;  ///< rays attached clients reported answering on their own
  uint64_t batches = 0, rays_sampled = 0, reports = 0, bundles_sent = 0, bundle_bytes_sent = 0;
};
struct SceneReport {
  std::string scene_id, name;
  AttachedReport attached;
  std::vector<TreeReport> trees;  ///< per version, oldest first, each version's trees in the registry's order
  std::vector<RebuildRecordReport> rebuilds;
  std::string auto_tree, auto_reason, auto_layout;
  std::vector<TreeTiming> timings;
  std::string simd;
  uint64_t ray_set_size = 0, rays_since_rebuild = 0, version = 0;
  std::optional<RebuildReport> rebuild;  ///< the newest job; none yet: nullopt
};

/// The process as a whole: the store's scenes and the gRPC side's calls and streams.
struct ServerReport {
  uint64_t scenes_stored = 0, scenes_resident = 0, scene_loads = 0, scene_evictions = 0, memory_bytes = 0;
  uint64_t calls_in_flight = 0, handler_threads = 0, streams_open = 0, streams_refused = 0, streams_idle_ended = 0,
           sample_clamped = 0;
  /// Shared memory: regions and bytes mapped now, doorbells bound now, and the batches answered
  /// through a region since start, by call (OccludedRequest.shm) and by doorbell.
  uint64_t shm_regions = 0, shm_bytes = 0, shm_doorbells = 0, shm_batches = 0, shm_doorbell_batches = 0;
};

struct StatsReport {
  std::vector<SceneReport> scenes;
  ServerReport server;
};

/// What one scene's report is made of; the layer that holds scenes (the store) and rebuild
/// jobs gathers it.
struct SceneStatsInput {
  std::string id, name;
  std::shared_ptr<const SceneSnapshot> snapshot;             ///< the serving version
  std::vector<std::shared_ptr<VersionStats>> history;        ///< every version's counters, oldest first
  uint64_t ray_set_size = 0, rays_since_rebuild = 0;
  std::vector<RebuildRecordReport> rebuilds;                 ///< observed_* are filled in from `history`
  std::optional<RebuildReport> latest;
};

/// One version's trees that answered anything, in the registry's order.
std::vector<TreeReport> ReportTrees(const VersionStats& v);
/// A scene's report.
SceneReport ReportScene(const SceneStatsInput& in);
/// The observed step reduction of `version` in `history` (rays 0 when it observed nothing).
void FillObserved(const std::vector<std::shared_ptr<VersionStats>>& history, uint64_t version, double* reduction, uint64_t* rays);

/// The one report that GetStats, /api/stats, /metrics and the dashboard read, built at each
/// Report from its sources: the layers that hold scenes, rebuild jobs, calls and regions each
/// hand in what they keep. Every source is set while the server is wired, before the first
/// Report; Report may then run on any number of threads at once, and each source's holder
/// outlives the reads.
class StatsReporter {
 public:
  /// The inputs of every resident scene, or of `scene_id` alone when it is not empty.
  using SceneSource = std::function<std::vector<SceneStatsInput>(const std::string& scene_id)>;
  /// The attached clients of one scene.
  using AttachedSource = std::function<AttachedReport(const std::string& scene_id)>;
  /// Fills the fields of the process's part that one layer keeps.
  using ServerSource = std::function<void(ServerReport&)>;

  void SetScenes(SceneSource source) { scenes_ = std::move(source); }
  void SetAttached(AttachedSource source) { attached_ = std::move(source); }
  void AddServer(ServerSource source) { server_.push_back(std::move(source)); }

  /// The statistics of one scene (empty: of every resident scene) and of the process; a
  /// source not set leaves its part empty.
  StatsReport Report(const std::string& scene_id = "") const;

 private:
  SceneSource scenes_;
  AttachedSource attached_;
  std::vector<ServerSource> server_;
};

/// Whether some kind of `tree` counts its traversal steps (the registry's `counted`).
bool TreeCounted(TreeId tree);
/// Bytes the snapshot's trees of `layout` hold, by the registry (the binary ones: GetScene's
/// tree_bytes).
uint64_t TreeBytesOfLayout(const SceneSnapshot& snap, KindLayout layout);

}  // namespace srdh::service
