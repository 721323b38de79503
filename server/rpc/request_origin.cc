#include "rpc/request_origin.h"

#include <chrono>

#include "absl/strings/str_cat.h"
#include "rpc/auth.h"
#include "rpc/regions.h"

namespace srdh::service {
namespace {

bool DeadlinePassed(const grpc::ServerContext& ctx) { return ctx.deadline() <= std::chrono::system_clock::now(); }

}  // namespace

bool RequestOrigin::DeadlinePassed() const { return kind_ == Kind::kCall && service::DeadlinePassed(*ctx_); }

bool RequestOrigin::Gone() const { return kind_ == Kind::kCall && (ctx_->IsCancelled() || service::DeadlinePassed(*ctx_)); }

LoadCancel RequestOrigin::LoadCancelled() const {
  if (kind_ == Kind::kDoorbell) return nullptr;
  grpc::ServerContext* ctx = ctx_;
  return [ctx] { return ctx->IsCancelled() || service::DeadlinePassed(*ctx); };
}

absl::Status RequestOrigin::LoadStatus(absl::Status s) const {
  if (s.code() == absl::StatusCode::kCancelled && DeadlinePassed())
    return absl::DeadlineExceededError(absl::StrCat("the call's deadline passed: ", s.message()));
  return s;
}

absl::Status RequestOrigin::Cancelled() const {
  if (kind_ == Kind::kCall && ctx_->IsCancelled()) return absl::CancelledError("the call was cancelled or its deadline passed");
  return absl::OkStatus();
}

bool RequestOrigin::Local() const { return kind_ == Kind::kDoorbell || IsLocalPeer(ctx_->peer()); }

std::string RequestOrigin::Peer() const {
  return kind_ == Kind::kDoorbell ? absl::StrCat("the doorbell of region ", region_id_) : PeerHost(ctx_->peer());
}

bool RequestOrigin::AddTrailingMetadata(const std::string& key, const std::string& value) const {
  if (kind_ == Kind::kDoorbell) return false;
  ctx_->AddTrailingMetadata(key, value);
  return true;
}

}  // namespace srdh::service
