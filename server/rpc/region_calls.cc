#include "rpc/region_calls.h"

#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <system_error>

#include "absl/strings/str_cat.h"
#include "rpc/convert.h"
#include "rpc/doorbell.h"

namespace srdh::service {

RegionCalls::RegionCalls(const RegionLimits& limits, bool shared_memory) : shared_memory_(shared_memory), table_(limits) {
  table_.SetOnReaped([this](const std::string& id) { EndCall(id); });
  if (shared_memory_) {
    absl::StatusOr<std::unique_ptr<FdHandoff>> h = FdHandoff::Start();
    if (h.ok()) handoff_ = std::move(*h);
    else handoff_error_ = h.status();
  }
}

grpc::Status RegionCalls::Serve(grpc::ServerContext* ctx, Stream* stream, StreamTable::Handle& h, const Caller& caller, BatchServer serve) {
  if (!shared_memory_)
    return ToGrpc(absl::FailedPreconditionError("RegisterRegion: shared memory is off on this server (--shared-memory false)"));
  // A memfd can only be handed over on the same host; a loopback or unix peer says the caller
  // is here too.
  if (!IsLocalPeer(ctx->peer()))
    return ToGrpc(absl::PermissionDeniedError(
        absl::StrCat("RegisterRegion: only over a unix socket or loopback, not from ", PeerHost(ctx->peer()))));
  v1::RegisterRegionRequest req;
  if (!h.Wait(true, [&] { return stream->Read(&req); })) return h.Finish(grpc::Status::OK);
  absl::StatusOr<std::shared_ptr<Region>> region = Handed(ctx, stream, req, caller);
  if (!region.ok()) return ToGrpc(region.status());
  const std::string id = (*region)->id();
  v1::RegisterRegionResponse resp;
  resp.set_region_id(id);
  resp.set_size((*region)->size());
  resp.set_server_pid(static_cast<uint32_t>(::getpid()));
  region->reset();  // the table holds it now
  {
    std::lock_guard<std::mutex> lock(calls_mu_);
    if (ended_) {
      table_.Unregister(id);
      return ToGrpc(absl::UnavailableError("RegisterRegion: the server is shutting down"));
    }
    calls_[ctx] = id;
  }
  // Unregistered and forgotten however this call ends (an exception included).
  struct EndRegion {
    RegionCalls* s;
    grpc::ServerContext* ctx;
    std::string id;
    ~EndRegion() {
      s->table_.Unregister(id);
      std::lock_guard<std::mutex> lock(s->calls_mu_);
      s->calls_.erase(ctx);
    }
  } end_region{this, ctx, id};
  // Mapped while the stream is open: the client ends it to unregister; a cancelled call or a
  // lost connection ends the Read too. Not counted as idle: holding a region is this call's work.
  if (stream->Write(resp)) ServeDoorbells(stream, id, caller, serve);
  return h.Finish(grpc::Status::OK);
}

absl::StatusOr<std::shared_ptr<Region>> RegionCalls::Handed(grpc::ServerContext* ctx, Stream* stream, const v1::RegisterRegionRequest& first,
                                                            const Caller& caller) {
  // A pid and descriptor number named by the caller would have the server open another
  // process's files with its own rights: the memfd itself is handed over instead.
  if (first.pid() != 0 || first.fd() != 0)
    return absl::InvalidArgumentError(
        "RegisterRegion: pid and fd are not accepted; send size only and hand the memfd itself (SCM_RIGHTS) to the socket the "
        "first answer names (RegisterRegionResponse.handoff_socket, docs/clients.md)");
  if (first.has_doorbell()) return absl::InvalidArgumentError("RegisterRegion: the first message registers the region; a doorbell comes later");
  if (first.size() == 0) return absl::InvalidArgumentError("RegisterRegion: size 0 (the memfd's size in bytes)");
  if (!handoff_) return absl::UnavailableError(absl::StrCat("RegisterRegion: no descriptor handoff socket: ", handoff_error_.message()));
  v1::RegisterRegionResponse offer;
  const std::string nonce = handoff_->Expect();
  offer.set_handoff_socket(handoff_->address());
  offer.set_handoff_nonce(nonce);
  offer.set_server_pid(static_cast<uint32_t>(::getpid()));
  auto deadline = std::min(ctx->deadline(), std::chrono::system_clock::now() + std::chrono::seconds(10));
  auto steady_deadline = std::chrono::steady_clock::now() + (deadline - std::chrono::system_clock::now());
  if (!stream->Write(offer)) {
    (void)handoff_->Await(nonce, std::chrono::steady_clock::now(), [] { return true; });  // spends the nonce
    return absl::CancelledError("RegisterRegion: the client went away");
  }
  absl::StatusOr<HandedFd> handed = handoff_->Await(nonce, steady_deadline, [ctx] { return ctx->IsCancelled(); });
  if (!handed.ok()) return handed.status();
  return table_.Register(std::move(*handed), first.size(), caller.identity);
}

void RegionCalls::ServeDoorbells(Stream* stream, const std::string& region_id, const Caller& caller, const BatchServer& serve) {
  std::unique_ptr<Doorbell> bell;
  v1::RegisterRegionRequest req;
  while (stream->Read(&req)) {
    v1::RegisterRegionResponse resp;
    resp.set_region_id(region_id);
    absl::StatusOr<std::shared_ptr<Region>> region = table_.Find(region_id, caller.identity);
    absl::Status s = region.ok() ? absl::OkStatus() : region.status();
    if (s.ok() && !req.has_doorbell())
      s = absl::InvalidArgumentError("RegisterRegion: a later message carries a doorbell and nothing else");
    if (s.ok()) s = Doorbell::Check(**region, req.doorbell());
    if (s.ok() && bell && bell->offset() == req.doorbell().control_offset()) {
      bell->Rebind(req.doorbell().request());
    } else if (s.ok()) {
      try {
        auto next = std::make_unique<Doorbell>(*region, req.doorbell(), serve);
        if (!bell) doorbells_.fetch_add(1, std::memory_order_relaxed);
        bell = std::move(next);  // the old block (another offset) closed
      } catch (const std::system_error& e) {  // no thread to serve it (a process or cgroup thread limit)
        s = absl::ResourceExhaustedError(absl::StrCat("doorbell: no thread to serve it: ", e.what()));
      }
    }
    resp.set_doorbell_bound(s.ok());
    resp.set_error_code(static_cast<int32_t>(s.code()));
    resp.set_error_message(std::string(s.message()));
    if (!stream->Write(resp)) break;
  }
  if (bell) doorbells_.fetch_sub(1, std::memory_order_relaxed);
}

void RegionCalls::EndCall(const std::string& id) {
  std::lock_guard<std::mutex> lock(calls_mu_);
  for (const auto& [ctx, held] : calls_)
    if (held == id) ctx->TryCancel();
}

void RegionCalls::EndAll() {
  {
    std::lock_guard<std::mutex> lock(calls_mu_);
    ended_ = true;
    for (const auto& [ctx, id] : calls_) ctx->TryCancel();
  }
  table_.Clear();
}

}  // namespace srdh::service
