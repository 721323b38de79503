// Shared-memory batches for a client on the server's host (srdh.v1 RegisterRegion and
// OccludedRequest.shm; docs/clients.md, "Shared memory"): a sealed memfd mapped here and held
// registered by an open RegisterRegion stream for the region's life.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstdint>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "client/client.h"
#include "srdh/v1/srdh.grpc.pb.h"

namespace srdh::client {

/// Whether `target` is this host: unix:PATH, localhost, 127.x.y.z or [::1] (with a port).
bool IsLocalTarget(const std::string& target);

/// Sends the memfd `fd` with `nonce` to the server's abstract socket `socket_name` ("@name"),
/// as RegisterRegion's first answer names them, and reads its one-line answer: OK for "ok",
/// FAILED_PRECONDITION with the server's reason, UNAVAILABLE when the socket cannot be reached.
absl::Status HandOverMemfd(const std::string& socket_name, const std::string& nonce, int fd);

/// One region: a memfd of `size` bytes sealed against shrinking and growing, mapped here,
/// registered with the server until destroyed (its stream ended: the server unmaps it).
class SharedRegion {
 public:
  /// Registers a new region over `stub`: asks for it, hands the memfd itself to the socket the
  /// server names (SCM_RIGHTS, with the nonce it gave), and takes the region's id. The server's
  /// refusal as its status. `call`'s metadata goes with the stream (not its deadline: the
  /// stream lasts as long as the region).
  static absl::StatusOr<std::unique_ptr<SharedRegion>> Create(v1::Srdh::Stub& stub, const CallOptions& call, uint64_t size);
  ~SharedRegion();
  SharedRegion(const SharedRegion&) = delete;
  SharedRegion& operator=(const SharedRegion&) = delete;

  uint8_t* data() const { return base_; }
  uint64_t size() const { return size_; }
  const std::string& id() const { return id_; }
  /// The memfd's name as /proc/PID/maps shows it ("/memfd:srdh-shm-PID-N (deleted)").
  const std::string& name() const { return name_; }
  int fd() const { return fd_; }

  /// Binds the region's doorbell (its control block at byte 0, kDoorbellBytes long) to
  /// `request` (no rays, shm, want_steps or want_timing), unless it is bound to it already.
  /// The server's refusal as the status.
  absl::Status Bind(const v1::OccludedRequest& request);
  /// Rings the bound doorbell for the `count` rays at byte `offset` (answers right after them,
  /// as Fill places them) and waits for the answer: spinning briefly, then asleep on the
  /// block's futex, checking every 50 ms that the server lives and still serves the block.
  /// UNAVAILABLE ("shm: ...") when it does not; DEADLINE_EXCEEDED after `timeout_seconds` (0:
  /// none). The response's `occluded` is left empty: the answers are in the region.
  absl::StatusOr<v1::OccludedResponse> Ring(uint64_t offset, size_t count, uint64_t batch, double timeout_seconds);
  /// Where batches start when the doorbell is used: after its control block.
  static constexpr uint64_t kBatchOffset = 4096;

  /// Copies `count` rays to byte `offset` and points `req` at them, with the answers right after.
  void Fill(uint64_t offset, const char* rays, size_t count, v1::OccludedRequest* req) const;
  /// The answer bits of a batch Fill placed at `offset`.
  const char* Answers(uint64_t offset, size_t count) const { return reinterpret_cast<const char*>(base_ + offset + 32 * count); }
  /// Bytes one batch of `count` rays takes in a region: its rays and answers, 64-aligned.
  static uint64_t BatchBytes(size_t count) { return (32 * uint64_t{count} + (count + 7) / 8 + 63) / 64 * 64; }

 private:
  SharedRegion() = default;
  int fd_ = -1;
  uint8_t* base_ = nullptr;
  uint64_t size_ = 0;
  std::string id_, name_;
  uint32_t server_pid_ = 0;
  std::string bound_;   ///< the serialized request the doorbell is bound to ("": unbound)
  uint32_t ring_ = 0;   ///< the last batch rung
  std::unique_ptr<grpc::ClientContext> ctx_;
  std::unique_ptr<grpc::ClientReaderWriter<v1::RegisterRegionRequest, v1::RegisterRegionResponse>> stream_;
};

}  // namespace srdh::client
