// A shared-memory doorbell (srdh.v1 DoorbellBind): one thread serving the control block of a
// registered region (srdh/v1/doorbell.h), so that a local client's batch costs a futex wake
// instead of a gRPC call. Each batch is answered by the function it was bound with, which is
// Occluded's own path: the same checks, limits, statistics and errors.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>

#include "absl/status/status.h"
#include "rpc/regions.h"
#include "srdh/v1/doorbell.h"
#include "srdh/v1/srdh.pb.h"

namespace srdh::service {

class Doorbell {
 public:
  /// Answers one batch: the bound request, its `shm` naming the block's rays and answers.
  using Answer = std::function<absl::Status(const v1::OccludedRequest& req, v1::OccludedResponse* out)>;

  /// Whether `bind` may be served on `region`: the block 64-aligned and within the region, the
  /// request leaving rays, shm, want_steps and want_timing unset. The error names the field.
  /// The rest of the request (its scene, its options) is checked at each batch, as Occluded
  /// checks it, so that its errors are Occluded's.
  static absl::Status Check(const Region& region, const v1::DoorbellBind& bind);

  /// Starts serving (after Check). Batches rung before this are not answered: the block's
  /// `done` is set to its `ring` first.
  Doorbell(std::shared_ptr<Region> region, const v1::DoorbellBind& bind, Answer answer);
  /// Marks the block closed, wakes a waiting client, and joins the thread (after its batch).
  ~Doorbell();
  Doorbell(const Doorbell&) = delete;
  Doorbell& operator=(const Doorbell&) = delete;

  uint64_t offset() const { return offset_; }
  /// Serves `request` from the next batch on (same block; Check it first). A batch rung but not
  /// yet taken is answered ABORTED, not served later under the new request.
  void Rebind(const v1::OccludedRequest& request);

 private:
  void Serve();
  /// Answers the batch rung as `ring` (mu_ held): the block's fields read once, the answer written.
  void AnswerLocked(uint32_t ring);
  /// Writes an answer into the block and marks `ring` done (mu_ held).
  void FinishLocked(uint32_t ring, const absl::Status& s, const v1::OccludedResponse* out);

  const std::shared_ptr<Region> region_;  // held: mapped while served, even once unregistered
  const uint64_t offset_;
  v1::doorbell::Block* const block_;
  const Answer answer_;
  std::mutex mu_;  // the request, the block and seen_, between batches and Rebind
  v1::OccludedRequest request_;
  std::atomic<uint32_t> seen_{0};  ///< the ring value last taken (written under mu_)
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

}  // namespace srdh::service
