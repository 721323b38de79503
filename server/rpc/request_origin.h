// Where a request came in, named explicitly: a gRPC call with its context, or a batch rung on
// the doorbell (rpc/doorbell.h) of a region that a RegisterRegion call registered. A doorbell's
// batch has no call of its own: no deadline, no cancellation, no metadata to answer in; the
// call that registered its region was admitted and checked local. Handlers that serve both ask
// the origin what applies.
#pragma once

#include <grpcpp/grpcpp.h>

#include <string>

#include "absl/status/status.h"
#include "engine/snapshot.h"

namespace srdh::service {

class RequestOrigin {
 public:
  enum class Kind { kCall, kDoorbell };

  /// A gRPC call; `ctx` outlives the origin.
  static RequestOrigin Call(grpc::ServerContext& ctx) { return RequestOrigin(Kind::kCall, &ctx, ""); }
  /// A batch rung on the doorbell of region `region_id`.
  static RequestOrigin Doorbell(std::string region_id) { return RequestOrigin(Kind::kDoorbell, nullptr, std::move(region_id)); }

  Kind kind() const { return kind_; }
  /// The doorbell's region; empty for a call.
  const std::string& region_id() const { return region_id_; }

  /// Whether the call's deadline has passed; a doorbell has none.
  bool DeadlinePassed() const;
  /// Whether the call was cancelled or its deadline passed; a doorbell's batch is never.
  bool Gone() const;
  /// What a scene load asks while it runs: Gone, or nothing for a doorbell.
  LoadCancel LoadCancelled() const;
  /// `s`, except that a load cancelled because the call's deadline passed answers
  /// DEADLINE_EXCEEDED.
  absl::Status LoadStatus(absl::Status s) const;
  /// CANCELLED once the call was cancelled, else OK (a doorbell's batch: OK).
  absl::Status Cancelled() const;
  /// Whether the request came from this host: a call over a unix socket or loopback, or a
  /// doorbell (its region was registered from this host).
  bool Local() const;
  /// Who sent it, for messages: the call's peer host, or the doorbell's region.
  std::string Peer() const;
  /// Adds trailing metadata to the call's answer; false for a doorbell, which has none.
  bool AddTrailingMetadata(const std::string& key, const std::string& value) const;

 private:
  RequestOrigin(Kind kind, grpc::ServerContext* ctx, std::string region_id) : kind_(kind), ctx_(ctx), region_id_(std::move(region_id)) {}

  Kind kind_;
  grpc::ServerContext* ctx_;  ///< kCall's context (unused for kDoorbell)
  std::string region_id_;     ///< kDoorbell's region
};

}  // namespace srdh::service
