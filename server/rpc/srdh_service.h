// The srdh.v1.Srdh handlers: each admits its caller (the method-to-role table, rpc/auth.h),
// converts its request (rpc/convert.h) and delegates to the store, the rebuild manager or the
// engine (engine/query_engine.h, engine/intersect.h, engine/traffic.h, engine/drift.h).
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <mutex>
#include <map>
#include <set>

#include "engine/query_engine.h"
#include "engine/stats_report.h"
#include "rpc/attached_clients.h"
#include "rpc/auth.h"
#include "rpc/region_calls.h"
#include "rpc/regions.h"
#include "rpc/stream_table.h"
#include "rebuild/rebuild.h"
#include "store/scene_store.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::service {
struct ServiceOptions {
  /// Batches of at least this many rays are traced on all --threads cores; smaller ones on
  /// the handler's own thread (gRPC runs handlers concurrently).
  uint64_t parallel_batch_rays = 16384;
  int threads = 0;
  /// Fraction of query rays sampled into the scene's ray set when a request leaves
  /// sample_fraction unset (0: none). On by default so that a renderer that only queries gets
  /// a learned tree without another call: with auto_rebuild, 1% of 25.6k query rays start the
  /// first rebuild. Also the most a caller below the write role may sample:
  /// sampling a query's rays in writes the ray set, which is SubmitRays' role; such a caller's
  /// larger sample_fraction is lowered to this, and the answer's trailing metadata
  /// (kSampleClampedKey) says so.
  double sample_traffic = 0.01;
  /// Rebuild on its own once the ray set has grown by max(auto_rebuild_min_rays, 25%)
  /// since the last build.
  bool auto_rebuild = true;
  uint64_t auto_rebuild_min_rays = 256;
  /// Rebuild also when the step reduction observed on sampled live traffic (ObservedSteps) has
  /// fallen this far (a fraction of the SAH tree's steps) from its first window of
  /// drift_window_rays rays to its latest, and drift_window_rays fresh rays have come in.
  /// 0: never.
  double rebuild_drift = 0.10;
  /// The triangle test of a query that does not say (PRECISION_DEFAULT).
  Precision precision = Precision::kFast;
  /// How alpha-tested triangles count in a query that does not say (ALPHA_DEFAULT).
  AlphaMode alpha = AlphaMode::kExact;
  /// What a query that does not say adds to the statistics (STATS_DEFAULT).
  StatsMode stats = StatsMode::kSampled;
  uint64_t drift_window_rays = 4096;
  /// A stream blocked on its client this long (waiting for its next message, or for it to
  /// take an answer) is ended DEADLINE_EXCEEDED, freeing its handler thread. 0: never.
  double stream_idle_seconds = 0;
  /// Streams (OccludedStream, IntersectStream, SubmitRays, UploadScene, WatchRebuild) one
  /// caller (Caller::identity) may hold open at once; the next is RESOURCE_EXHAUSTED. 0: no bound.
  int max_streams_per_client = 0;
  /// The server's handler threads (--max-threads), reported beside the calls in flight.
  int max_threads = 0;
  /// RegisterRegion and OccludedRequest.shm (--shared-memory), and their limits.
  bool shared_memory = true;
  RegionLimits regions;
};

/// The trailing metadata key of an Occluded answer (or OccludedStream) whose sample_fraction
/// was lowered to --sample-traffic because the caller is below the write role.
inline constexpr const char* kSampleClampedKey = "srdh-sample-fraction-clamped";

/// What the streams and handlers hold now, for /metrics.
struct CallCounts {
  uint64_t calls_in_flight = 0;     ///< srdh.v1 handlers running (each holds a handler thread)
  uint64_t streams_open = 0;
  uint64_t streams_refused = 0;     ///< by max_streams_per_client, since start
  uint64_t streams_idle_ended = 0;  ///< by stream_idle_seconds, since start
  uint64_t sample_clamped = 0;      ///< requests whose sample_fraction was lowered, since start
  uint64_t shm_batches = 0;         ///< OccludedRequest.shm batches answered, since start
  uint64_t doorbell_batches = 0;    ///< batches rung on a doorbell, since start
  uint64_t doorbells = 0;           ///< doorbells bound now
};

class SrdhService final : public v1::Srdh::Service {
 public:
  SrdhService(SceneStore& store, RebuildManager& rebuilds, ServiceOptions options, Authorizer auth = {})
      : store_(store), rebuilds_(rebuilds), options_(options), auth_(std::move(auth)),
        streams_(options.stream_idle_seconds, options.max_streams_per_client), region_calls_(options.regions, options.shared_memory) {}

  grpc::Status UploadScene(grpc::ServerContext*, grpc::ServerReader<v1::UploadSceneChunk>*, v1::SceneInfo*) override;
  grpc::Status ListScenes(grpc::ServerContext*, const v1::ListScenesRequest*, v1::ListScenesResponse*) override;
  grpc::Status GetScene(grpc::ServerContext*, const v1::GetSceneRequest*, v1::SceneInfo*) override;
  grpc::Status DeleteScene(grpc::ServerContext*, const v1::DeleteSceneRequest*, v1::DeleteSceneResponse*) override;
  grpc::Status Occluded(grpc::ServerContext*, const v1::OccludedRequest*, v1::OccludedResponse*) override;
  grpc::Status OccludedStream(grpc::ServerContext*, grpc::ServerReaderWriter<v1::OccludedResponse, v1::OccludedRequest>*) override;
  grpc::Status Intersect(grpc::ServerContext*, const v1::IntersectRequest*, v1::IntersectResponse*) override;
  grpc::Status IntersectStream(grpc::ServerContext*, grpc::ServerReaderWriter<v1::IntersectResponse, v1::IntersectRequest>*) override;
  grpc::Status SubmitRays(grpc::ServerContext*, grpc::ServerReader<v1::SubmitRaysRequest>*, v1::SubmitRaysResponse*) override;
  grpc::Status Rebuild(grpc::ServerContext*, const v1::RebuildRequest*, v1::RebuildResponse*) override;
  grpc::Status WatchRebuild(grpc::ServerContext*, const v1::WatchRebuildRequest*, grpc::ServerWriter<v1::RebuildStatus>*) override;
  grpc::Status GetStats(grpc::ServerContext*, const v1::GetStatsRequest*, v1::GetStatsResponse*) override;
  grpc::Status RegisterRegion(grpc::ServerContext*,
                              grpc::ServerReaderWriter<v1::RegisterRegionResponse, v1::RegisterRegionRequest>*) override;
  grpc::Status WatchTree(grpc::ServerContext*, const v1::WatchTreeRequest*, grpc::ServerWriter<v1::TreeUpdate>*) override;
  grpc::Status ReportTraffic(grpc::ServerContext*, const v1::ReportTrafficRequest*, v1::ReportTrafficResponse*) override;
  /// Ends every RegisterRegion stream and unmaps every region (at shutdown, before the drain:
  /// a region's stream would otherwise hold the drain for its whole time).
  void EndRegions();

  /// The statistics of one scene (empty: every scene) and of the process: what GetStats,
  /// /api/stats and /metrics each format.
  StatsReport Report(const std::string& scene_id = "") const;
  /// Report, as GetStats answers it.
  void CollectStats(const std::string& scene_id, v1::GetStatsResponse* out) const;
  const Authorizer& auth() const { return auth_; }
  /// Calls and streams now, and the refusals since start.
  CallCounts Counts() const;
  const ServiceOptions& options() const { return options_; }

 private:
  /// The caller of `method`, checked against the role MethodRoles() gives it.
  absl::StatusOr<Caller> Admit(grpc::ServerContext* ctx, const char* method) const;
  /// Admit, then the caller's stream registered (the per-caller bound).
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> OpenStream(grpc::ServerContext* ctx, const char* method, Caller* caller = nullptr);
  /// `caller` decides how much of the batch may be sampled into the ray set; `clamp_noted`:
  /// whether this call's trailing metadata already says its sample_fraction was lowered.
  absl::Status ServeOccluded(grpc::ServerContext* ctx, const v1::OccludedRequest& req, v1::OccludedResponse* out, const Caller& caller,
                             bool* clamp_noted);
  absl::Status ServeIntersect(grpc::ServerContext* ctx, const v1::IntersectRequest& req, v1::IntersectResponse* out);
  /// The fraction of a batch sampled into the ray set: the request's, else --sample-traffic;
  /// below the write role at most --sample-traffic (noted in the trailing metadata and the log).
  double SampleFraction(grpc::ServerContext* ctx, const v1::OccludedRequest& req, const Caller& caller, bool* clamp_noted);
  void MaybeAutoRebuild(const std::shared_ptr<SceneEntry>& e);
  /// The region of a request's `shm`, checked: shared memory on, a local peer, the caller's own
  /// region, the answers' range within it.
  absl::StatusOr<std::shared_ptr<Region>> SharedRegion(grpc::ServerContext* ctx, const v1::OccludedRequest& req, const Caller& caller) const;
  /// A rebuild job's status as WatchRebuild and GetStats send it.
  RebuildReport ReportJob(const JobStatus& s) const;

  SceneStore& store_;
  RebuildManager& rebuilds_;
  const ServiceOptions options_;
  const Authorizer auth_;
  StreamTable streams_;
  std::atomic<uint64_t> calls_in_flight_{0}, sample_clamped_{0}, shm_batches_{0}, doorbell_batches_{0};
  std::atomic<int64_t> last_clamp_log_ns_{0};
  RegionCalls region_calls_;  ///< RegisterRegion: memfds mapped, doorbells bound
  AttachedClients attached_;  ///< WatchTree watchers and ReportTraffic reporters, by scene
};

}  // namespace srdh::service
