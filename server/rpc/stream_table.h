// The streams the gRPC side holds open: the per-caller bound (--max-streams-per-client) and
// the watchdog that ends a stream idle on its client (--stream-idle-seconds).
#pragma once

#include <grpcpp/grpcpp.h>

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "absl/status/statusor.h"

namespace srdh::service {

/// Whether a log line of a kind last written at `last` (steady ns) may be written now: at
/// most one a minute, so that a client repeating a refused thing cannot flood the log.
bool LogAllowed(std::atomic<int64_t>& last);

/// The streams open now: the per-caller bound, and a watchdog that ends a stream blocked on
/// its client past the idle time. The synchronous server's Read blocks until a message comes
/// or the call ends, so the watchdog ends the call (grpc_call_cancel_with_status, which
/// TryCancel calls with CANCELLED), and the blocked Read returns false.
class StreamTable {
 public:
  StreamTable(double idle_seconds, int max_per_client);
  ~StreamTable();
  StreamTable(const StreamTable&) = delete;
  StreamTable& operator=(const StreamTable&) = delete;

  struct Entry {
    grpc::ServerContext* ctx = nullptr;  ///< the stream's call (Open's)
    std::string identity;
    const char* rpc = "";
    std::atomic<int64_t> waiting_since_ns{0};  ///< steady clock; 0: not waiting on the client
    std::atomic<bool> reading{false};          ///< waiting for a message (else: for the client to take one)
    std::atomic<bool> ended_idle{false};
  };

  /// An open stream, registered until it is destroyed (before its handler returns).
  class Handle {
   public:
    Handle(StreamTable& table, std::shared_ptr<Entry> e) : table_(table), e_(std::move(e)) {}
    ~Handle();
    Handle(const Handle&) = delete;
    Handle& operator=(const Handle&) = delete;
    /// `io` (the stream's Read, or Write) counted as waiting on the client.
    template <class F>
    bool Wait(bool reading, F io) {
      e_->reading.store(reading, std::memory_order_relaxed);
      e_->waiting_since_ns.store(Now(), std::memory_order_relaxed);
      bool ok = io();
      e_->waiting_since_ns.store(0, std::memory_order_relaxed);
      return ok;
    }
    /// `s`, or the idle status when the watchdog ended the stream.
    grpc::Status Finish(grpc::Status s) const;

   private:
    StreamTable& table_;
    std::shared_ptr<Entry> e_;
  };

  /// Registers the stream of call `ctx` (which outlives its handle) of `identity`;
  /// RESOURCE_EXHAUSTED naming the bound when it holds max_per_client already.
  absl::StatusOr<std::unique_ptr<Handle>> Open(grpc::ServerContext& ctx, const std::string& identity, const char* rpc);
  uint64_t open() const;
  uint64_t refused() const { return refused_.load(); }
  uint64_t idle_ended() const { return idle_ended_.load(); }
  double idle_seconds() const { return idle_seconds_; }

 private:
  static int64_t Now();
  std::string IdleMessage(const Entry& e) const;
  void Watch();
  void Close(const std::shared_ptr<Entry>& e);

  const double idle_seconds_;
  const int max_per_client_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool stopping_ = false;
  std::map<Entry*, std::shared_ptr<Entry>> entries_;
  std::map<std::string, int> per_client_;
  std::atomic<uint64_t> refused_{0}, idle_ended_{0};
  std::thread watchdog_;
};
}  // namespace srdh::service
