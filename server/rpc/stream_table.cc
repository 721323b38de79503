#include "rpc/stream_table.h"

#include <grpc/grpc.h>

#include <algorithm>
#include <chrono>
#include <cstdio>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace {

using Clock = std::chrono::steady_clock;

}  // namespace

bool LogAllowed(std::atomic<int64_t>& last) {
  int64_t now = Clock::now().time_since_epoch().count(), prev = last.load(std::memory_order_relaxed);
  constexpr int64_t kMinute = std::chrono::duration_cast<Clock::duration>(std::chrono::minutes(1)).count();
  return (prev == 0 || now - prev >= kMinute) && last.compare_exchange_strong(prev, now);
}

StreamTable::StreamTable(double idle_seconds, int max_per_client) : idle_seconds_(idle_seconds), max_per_client_(max_per_client) {
  if (idle_seconds_ > 0) watchdog_ = std::thread([this] { Watch(); });
}

StreamTable::~StreamTable() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
  }
  cv_.notify_all();
  if (watchdog_.joinable()) watchdog_.join();
}

int64_t StreamTable::Now() { return Clock::now().time_since_epoch().count(); }

absl::StatusOr<std::unique_ptr<StreamTable::Handle>> StreamTable::Open(grpc::ServerContext& ctx, const std::string& identity, const char* rpc) {
  auto e = std::make_shared<Entry>();
  e->ctx = &ctx;
  e->identity = identity;
  e->rpc = rpc;
  {
    std::lock_guard<std::mutex> lock(mu_);
    int& held = per_client_[identity];
    if (max_per_client_ > 0 && held >= max_per_client_) {
      if (held == 0) per_client_.erase(identity);
      refused_.fetch_add(1, std::memory_order_relaxed);
      return absl::ResourceExhaustedError(absl::StrCat("streams per client limit: ", rpc, ": this client (", identity, ") holds ", held,
                                                       " streams open, --max-streams-per-client ", max_per_client_,
                                                       "; finish or close one first"));
    }
    ++held;
    entries_.emplace(e.get(), e);
  }
  return std::make_unique<Handle>(*this, std::move(e));
}

void StreamTable::Close(const std::shared_ptr<Entry>& e) {
  std::lock_guard<std::mutex> lock(mu_);  // the watchdog ends calls under it: the context lives until here
  entries_.erase(e.get());
  auto it = per_client_.find(e->identity);
  if (it != per_client_.end() && --it->second <= 0) per_client_.erase(it);
}

uint64_t StreamTable::open() const {
  std::lock_guard<std::mutex> lock(mu_);
  return entries_.size();
}

std::string StreamTable::IdleMessage(const Entry& e) const {
  return absl::StrCat(e.rpc, ": idle for ", idle_seconds_, " s (", e.reading ? "no message from the client" : "the client took no answer",
                      "; --stream-idle-seconds ", idle_seconds_, "): the stream was ended to free its handler thread; open a new one when there is work");
}

void StreamTable::Watch() {
  const int64_t idle_ns = static_cast<int64_t>(idle_seconds_ * 1e9);
  const auto period = std::chrono::duration<double>(std::clamp(idle_seconds_ / 4, 0.05, 1.0));
  std::atomic<int64_t> last_log{0};
  std::unique_lock<std::mutex> lock(mu_);
  while (!cv_.wait_for(lock, period, [&] { return stopping_; })) {
    const int64_t now = Now();
    uint64_t ended = 0;
    std::string example;
    for (auto& [p, e] : entries_) {
      int64_t since = e->waiting_since_ns.load(std::memory_order_relaxed);
      if (since == 0 || now - since < idle_ns || e->ended_idle) continue;
      e->ended_idle = true;
      std::string message = IdleMessage(*e);
      // What TryCancel does, with a status that says why (TryCancel's is a bare CANCELLED).
      if (grpc_call* call = e->ctx->c_call()) grpc_call_cancel_with_status(call, GRPC_STATUS_DEADLINE_EXCEEDED, message.c_str(), nullptr);
      idle_ended_.fetch_add(1, std::memory_order_relaxed);
      if (ended++ == 0) example = absl::StrCat(e->rpc, " of ", e->identity);
    }
    if (ended > 0 && LogAllowed(last_log))
      std::fprintf(stderr, "srdh-server: %llu stream(s) idle past --stream-idle-seconds %g ended (e.g. %s); %llu since start\n",
                   (unsigned long long)ended, idle_seconds_, example.c_str(), (unsigned long long)idle_ended_.load());
  }
}

StreamTable::Handle::~Handle() { table_.Close(e_); }

grpc::Status StreamTable::Handle::Finish(grpc::Status s) const {
  if (e_->ended_idle) return grpc::Status(grpc::StatusCode::DEADLINE_EXCEEDED, table_.IdleMessage(*e_));
  return s;
}
}  // namespace srdh::service
