// The RegisterRegion calls: a client's memfd handed over (fd_handoff.h), checked and mapped
// into the region table (regions.h) for as long as its call stays open, and the doorbells
// bound on it (doorbell.h). SrdhService admits the caller; this class does the rest.
#pragma once

#include <atomic>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "rpc/auth.h"
#include "rpc/fd_handoff.h"
#include "rpc/regions.h"
#include "rpc/stream_table.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::service {

class RegionCalls {
 public:
  /// Answers one batch rung on a doorbell, as Occluded answers it for the registering caller.
  using BatchServer = std::function<absl::Status(const v1::OccludedRequest&, v1::OccludedResponse*)>;
  using Stream = grpc::ServerReaderWriter<v1::RegisterRegionResponse, v1::RegisterRegionRequest>;

  /// `shared_memory` false: every call is refused FAILED_PRECONDITION and no handoff socket is
  /// opened.
  RegionCalls(const RegionLimits& limits, bool shared_memory);

  /// One RegisterRegion call of an admitted `caller`, its stream `h` registered: the peer
  /// checked local, the memfd handed over with the nonce this call sends, mapped while the
  /// call stays open; each later DoorbellBind binds (or rebinds) the region's doorbell, whose
  /// batches `serve` answers. Returns when the client ends the call, the call is cancelled,
  /// the client's process is gone (the reaper), or EndAll runs.
  grpc::Status Serve(grpc::ServerContext* ctx, Stream* stream, StreamTable::Handle& h, const Caller& caller, BatchServer serve);
  /// Region `id` for a batch of `identity` (its registering caller only).
  absl::StatusOr<std::shared_ptr<Region>> Find(const std::string& id, const std::string& identity) const {
    return table_.Find(id, identity);
  }
  /// Ends every call and unmaps every region (at shutdown, before the drain: a region's call
  /// would otherwise hold the drain for its whole time). Later calls are refused UNAVAILABLE.
  void EndAll();
  uint64_t regions() const { return table_.count(); }
  uint64_t bytes() const { return table_.bytes(); }
  uint64_t doorbells() const { return doorbells_.load(std::memory_order_relaxed); }

 private:
  /// The first message's step: the memfd handed over the handoff socket, checked and mapped.
  absl::StatusOr<std::shared_ptr<Region>> Handed(grpc::ServerContext* ctx, Stream* stream, const v1::RegisterRegionRequest& first,
                                                 const Caller& caller);
  /// The later messages: each DoorbellBind answered on `stream` until it ends; then the
  /// doorbell stops.
  void ServeDoorbells(Stream* stream, const std::string& region_id, const Caller& caller, const BatchServer& serve);
  /// Cancels the call holding region `id` (its process ended: the reaper dropped it).
  void EndCall(const std::string& id);

  const bool shared_memory_;
  std::atomic<uint64_t> doorbells_{0};
  std::mutex calls_mu_;
  std::map<grpc::ServerContext*, std::string> calls_;  ///< calls holding a region, and its id
  bool ended_ = false;
  // After calls_: destroyed first, so that its reaper (which ends those calls) has stopped.
  RegionTable table_;
  std::unique_ptr<FdHandoff> handoff_;  ///< null: shared memory off, or handoff_error_
  absl::Status handoff_error_;
};

}  // namespace srdh::service
