// The srdh.v1.Srdh handlers: thin, over the store, the rebuild manager and the core.
#pragma once

#include <atomic>
#include <memory>

#include "service/auth.h"
#include "service/query_engine.h"
#include "service/rebuild.h"
#include "service/scene_store.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::service {

struct ServiceOptions {
  /// Batches of at least this many rays are traced on all --threads cores; smaller ones on
  /// the handler's own thread (gRPC runs handlers concurrently).
  uint64_t parallel_batch_rays = 16384;
  int threads = 0;
  /// Fraction of query rays sampled into the scene's ray set when a request leaves
  /// sample_fraction unset (0: none).
  double sample_traffic = 0;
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
};

class SrdhService final : public v1::Srdh::Service {
 public:
  SrdhService(SceneStore& store, RebuildManager& rebuilds, ServiceOptions options, Authorizer auth = {})
      : store_(store), rebuilds_(rebuilds), options_(options), auth_(std::move(auth)) {}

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

  /// Fills GetStats' answer; also what the Prometheus endpoint exports.
  void CollectStats(const std::string& scene_id, v1::GetStatsResponse* out) const;
  const Authorizer& auth() const { return auth_; }
  /// A rebuild job's status as WatchRebuild and GetStats send it.
  void FillRebuildStatus(const JobStatus& s, v1::RebuildStatus* out) const;

 private:
  absl::Status AnswerOccluded(grpc::ServerContext* ctx, const v1::OccludedRequest& req, v1::OccludedResponse* out);
  absl::Status AnswerIntersect(grpc::ServerContext* ctx, const v1::IntersectRequest& req, v1::IntersectResponse* out);
  void MaybeAutoRebuild(const std::shared_ptr<SceneEntry>& e);
  /// Traces a query's sampled rays counted on the SRDH and the SAH tree (ObservedSteps).
  void ObserveSteps(const SceneSnapshot& snap, std::span<const Ray> sample);

  SceneStore& store_;
  RebuildManager& rebuilds_;
  const ServiceOptions options_;
  const Authorizer auth_;
};

}  // namespace srdh::service
