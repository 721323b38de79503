// The srdh.v1.Srdh handlers: each admits its caller (the method-to-role table, rpc/auth.h),
// converts its request (rpc/convert.h) and delegates to the store, the rebuild manager or the
// engine (engine/query_engine.h, engine/intersect.h, engine/learning.h, engine/stats_report.h).
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <mutex>
#include <map>
#include <set>

#include "engine/learning.h"
#include "engine/query_engine.h"
#include "engine/stats_report.h"
#include "rpc/attached_clients.h"
#include "rpc/auth.h"
#include "rpc/region_calls.h"
#include "rpc/regions.h"
#include "rpc/request_origin.h"
#include "rpc/stream_table.h"
#include "rebuild/rebuild.h"
#include "store/scene_store.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::service {
struct ServiceOptions {
  /// Batches of at least this many rays are checked and traced on all --threads cores; smaller ones on
  /// the handler's own thread (gRPC runs handlers concurrently).
  uint64_t parallel_batch_rays = 16384;
  int threads = 0;
  /// Which query rays are sampled into the scene's ray set (--sample-traffic, the most a caller
  /// below the write role may sample: such a caller's larger sample_fraction is lowered, and
  /// the answer's trailing metadata, kSampleClampedKey, says so) and when a scene rebuilds on
  /// its own (--auto-rebuild, --rebuild-drift): engine/learning.h.
  LearningOptions learning;
  /// The triangle test of a query that does not say (PRECISION_DEFAULT).
  Precision precision = Precision::kFast;
  /// How alpha-tested triangles count in a query that does not say (ALPHA_DEFAULT).
  AlphaMode alpha = AlphaMode::kExact;
  /// What a query that does not say adds to the statistics (STATS_DEFAULT).
  StatsMode stats = StatsMode::kSampled;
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

class SrdhService final : public v1::Srdh::Service {
 public:
  /// Adds its calls, streams, regions and attached clients to `stats`, the report GetStats
  /// answers from (the store's part is AddStoreStats', rebuild/rebuild_stats.h). Those sources
  /// read the service: `stats` is not read once the service is destroyed.
  SrdhService(SceneStore& store, RebuildManager& rebuilds, StatsReporter& stats, ServiceOptions options, Authorizer auth = {});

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

  const Authorizer& auth() const { return auth_; }
  const ServiceOptions& options() const { return options_; }

 private:
  /// Threads a batch of `rays` (Occluded's or Intersect's) is answered on: all --threads from
  /// parallel_batch_rays on, else the handler's own.
  int ThreadsFor(uint64_t rays) const { return rays >= options_.parallel_batch_rays ? options_.threads : 1; }
  /// The caller of `method`, checked against the role MethodRoles() gives it.
  absl::StatusOr<Caller> Admit(grpc::ServerContext* ctx, const char* method) const;
  /// Admit, then the caller's stream registered (the per-caller bound).
  absl::StatusOr<std::unique_ptr<StreamTable::Handle>> OpenStream(grpc::ServerContext* ctx, const char* method, Caller* caller = nullptr);
  /// One Occluded batch from `from` (a call, or a doorbell of `caller`'s region); `caller`
  /// decides how much of it may be sampled into the ray set; `clamp_noted`: whether the call's
  /// trailing metadata already says its sample_fraction was lowered.
  absl::Status ServeOccluded(const RequestOrigin& from, const v1::OccludedRequest& req, v1::OccludedResponse* out, const Caller& caller,
                             bool* clamp_noted);
  absl::Status ServeIntersect(const RequestOrigin& from, const v1::IntersectRequest& req, v1::IntersectResponse* out);
  /// The share of a batch sampled into the ray set (LearningPolicy::Share); a lowered share is
  /// counted, logged, and said once in the call's trailing metadata (a doorbell has none).
  double SampleShareOf(const RequestOrigin& from, const v1::OccludedRequest& req, const Caller& caller, bool* clamp_noted);
  /// A batch of `bytes` (32-byte rays, not yet copied or checked) answered on `snap`: copied,
  /// checked, moved into the scene's frame and traced, whole on the handler's thread or, from
  /// parallel_batch_rays on, in blocks on --threads cores; `sample` given `fraction` of the
  /// traced rays (misses from beyond float's range left out).
  absl::StatusOr<QueryResult> AnswerBatch(const SceneSnapshot& snap, std::span<const uint8_t> bytes, const QueryOptions& o, double fraction,
                                          std::chrono::steady_clock::time_point t0, std::vector<Ray>* sample) const;
  /// A query's sample into the scene's ray set, its steps observed (at most 512 of them)
  /// unless `stats` is off; then MaybeAutoRebuild.
  void LearnFrom(const std::shared_ptr<SceneEntry>& e, const SceneSnapshot& snap, std::span<const Ray> sample, StatsMode stats);
  /// Starts a rebuild when the learning policy says (LearningPolicy::Decide) and none runs.
  void MaybeAutoRebuild(const std::shared_ptr<SceneEntry>& e);
  /// The region of a request's `shm`, checked: shared memory on, a local origin, the caller's
  /// own region, the answers' range within it.
  absl::StatusOr<std::shared_ptr<Region>> SharedRegion(const RequestOrigin& from, const v1::OccludedRequest& req, const Caller& caller) const;
  /// The calls, streams, refusals, sample clamps and shared memory: this layer's part of the
  /// report's process counters.
  void FillServerReport(ServerReport& r) const;

  SceneStore& store_;
  RebuildManager& rebuilds_;
  StatsReporter& stats_;
  const ServiceOptions options_;
  const LearningPolicy learning_;
  const Authorizer auth_;
  StreamTable streams_;
  std::atomic<uint64_t> calls_in_flight_{0}, sample_clamped_{0}, shm_batches_{0}, doorbell_batches_{0};
  std::atomic<int64_t> last_clamp_log_ns_{0};
  RegionCalls region_calls_;  ///< RegisterRegion: memfds mapped, doorbells bound
  AttachedClients attached_;  ///< WatchTree watchers and ReportTraffic reporters, by scene
};

}  // namespace srdh::service
