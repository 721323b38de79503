// The one place that converts between srdh.v1 messages and the engine's types (queries,
// answers, the stats report), and between absl::Status and grpc::Status. The handlers
// (rpc/srdh_service.cc) convert here and delegate.
#pragma once

#include <grpcpp/grpcpp.h>

#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/node.h"
#include "core/ray.h"
#include "engine/intersect.h"
#include "engine/query_engine.h"
#include "engine/stats_report.h"
#include "store/scene_store.h"
#include "srdh/v1/srdh.pb.h"

namespace srdh::service {

/// Longest status message sent; longer ones (echoed input) are cut.
inline constexpr size_t kMaxStatusMessageBytes = 1024;

/// absl and gRPC share the canonical codes. The message is kept, with the server's data
/// directory replaced by "<data-dir>" (no server path reaches a client) and cut to
/// kMaxStatusMessageBytes.
grpc::Status ToGrpc(const absl::Status& s);

/// Registers the data directory that ToGrpc hides. Call once at start-up.
void HidePathsInMessages(const std::string& data_dir);

/// Unpacks and validates a `bytes` field of 32-byte rays; errors name `field` and the first
/// bad ray's index.
absl::StatusOr<std::vector<Ray>> UnpackRays(const std::string& bytes, const char* field);

/// One bit per ray, bit i of byte i/8, least significant first.
std::string PackBits(const std::vector<uint8_t>& occluded);

std::optional<Kernel> ToKernel(v1::Kernel k);

/// A precision field: nullopt for PRECISION_DEFAULT; INVALID_ARGUMENT naming `field` for a
/// value that is not one.
absl::StatusOr<std::optional<Precision>> ToPrecision(v1::Precision p, const char* field);

/// What a request's *_DEFAULT values stand for.
struct QueryDefaults {
  Precision precision = Precision::kFast;  ///< the scene's default, else --precision
  AlphaMode alpha = AlphaMode::kExact;
  StatsMode stats = StatsMode::kSampled;
};

/// The request's tree, kernel, layout, steps, precision, alpha and stats, and its batch's seed,
/// into `o`; INVALID_ARGUMENT naming the first field with an unknown value.
absl::Status ToQueryOptions(const v1::OccludedRequest& req, const QueryDefaults& defaults, QueryOptions* o);

/// An answer of the engine as the request's response (`alpha`, `stats`: the options it ran with).
void ToProto(const QueryResult& r, const QueryOptions& o, uint64_t version, uint32_t batch, v1::OccludedResponse* out);
/// Closest hits as the response: packed columns, and one record per ray unless `packed_only`.
void ToProto(const IntersectResult& r, bool packed_only, uint32_t batch, v1::IntersectResponse* out);

/// The statistics report's scenes as GetStats answers them (and /api/stats prints them).
void ToProto(const StatsReport& report, v1::GetStatsResponse* out);
/// The report's shared-memory counters, which GetStats adds (not in /api/stats).
void ToProto(const ServerReport& server, v1::SharedMemoryStats* out);
void ToProto(const SceneReport& scene, v1::SceneStats* out);
void ToProto(const RebuildReport& r, v1::RebuildStatus* out);

void FillSceneInfo(const SceneEntry& e, v1::SceneInfo* out);

}  // namespace srdh::service
