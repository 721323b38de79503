// The one place that converts between srdh.v1 messages and core types, and between
// absl::Status and grpc::Status.
#pragma once

#include <grpcpp/grpcpp.h>

#include <optional>

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/node.h"
#include "core/ray.h"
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
const char* TreeName(v1::Tree t);

void FillSceneInfo(const SceneEntry& e, v1::SceneInfo* out);

}  // namespace srdh::service
