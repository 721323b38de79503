// Inside the store (server/store/*.cc only): how loads share the memory budget. A load
// reserves bytes of --memory-budget-mib before it parses and builds, so that loads of
// different scenes run side by side, each bounded by what it holds, and together stay within
// the budget with the scenes in memory.
#pragma once

#include <algorithm>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <mutex>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "engine/snapshot.h"

namespace srdh::service {

/// CANCELLED for the load of `id` (logged): its call went away, or the server is stopping.
absl::Status LoadCancelled(const std::string& id);

/// What a load of stored files of `bytes` bytes reserves at first: a JSON document's
/// parse peaks near 8 times its size; a loader that needs more grows its reservation.
uint64_t FirstReservation(uint64_t bytes);

/// Whether a loader refused for want of the bytes it was given (the load budget), as
/// opposed to a triangle, instance or texture limit, which more memory does not lift.
bool OverLoadBudget(const absl::Status& s);

/// The bytes reserved by loads in progress, beside what the scenes in memory hold
/// (`in_use`, the catalog's count).
class LoadBudget {
 public:
  LoadBudget(uint64_t budget_bytes, std::function<uint64_t()> in_use) : budget_(budget_bytes), in_use_(std::move(in_use)) {}
  uint64_t budget() const { return budget_; }
  /// Bytes reserved now by loads in progress.
  uint64_t Reserved() const;

  class Reservation;

 private:
  const uint64_t budget_;
  const std::function<uint64_t()> in_use_;
  mutable std::mutex mu_;
  uint64_t reserved_ = 0;             // under mu_
  std::condition_variable released_;  // a reservation was given back
};

/// Bytes of the budget held for one load of scene `id` while it runs, given back when it
/// ends unless handed over to the scene (HandedOver). `evict_one` makes room (the least
/// recently used scene no call holds; false when none is left; null: the load evicts
/// nothing); `cancelled` stops every wait (CANCELLED).
class LoadBudget::Reservation {
 public:
  Reservation(LoadBudget& budget, std::string id, LoadCancel cancelled, std::function<bool()> evict_one)
      : budget_(budget), id_(std::move(id)), cancelled_(std::move(cancelled)), evict_one_(std::move(evict_one)) {}
  ~Reservation() { Release(); }
  Reservation(const Reservation&) = delete;
  Reservation& operator=(const Reservation&) = delete;
  uint64_t bytes() const { return bytes_; }

  /// Holds `want` bytes (at most the whole budget), never less than it holds already, never
  /// evicting. While other loads hold what is missing, it gives back what it holds and waits
  /// for them (only loads that hold nothing wait, so no two wait for each other), for at most
  /// 30 s; alone, or after that, it takes what is free even if less.
  absl::Status Take(uint64_t want);
  /// The one way a load makes room: holds at least `need` bytes, taking what is free, then
  /// evicting, and, while other loads hold what is still missing, giving back what it holds
  /// and waiting for them, so that a load that would fit alone on this server queues behind
  /// the others instead of failing (until cancelled). RESOURCE_EXHAUSTED, naming `what` and
  /// the budget, only when nothing more can be evicted and no other load holds any of it.
  absl::Status Ensure(uint64_t need, const std::string& what);
  /// Runs `load` (which keeps its result and returns its status) until it succeeds or fails
  /// for a reason other than the bytes it was given (OverLoadBudget): each such refusal, while
  /// the reservation is below the whole budget, doubles it (Ensure, at least 64 MiB) and runs
  /// `load` again. Returns the reservation's own failure (CANCELLED, RESOURCE_EXHAUSTED
  /// naming `what`); OK otherwise, `load`'s last status being the caller's to read.
  absl::Status Retry(const std::function<absl::Status()>& load, const std::string& what);
  /// Gives back what it holds once `placed` has counted it among the scenes in memory (the
  /// catalog's insert): from then on the bytes are the scene's.
  void HandedOver() { Release(); }
  void Release();

 private:
  uint64_t Doubled() const { return std::max<uint64_t>(64ull << 20, bytes_ > UINT64_MAX / 2 ? UINT64_MAX : 2 * bytes_); }
  bool Cancelled() const { return cancelled_ && cancelled_(); }
  LoadBudget& budget_;
  const std::string id_;
  const LoadCancel cancelled_;
  const std::function<bool()> evict_one_;
  uint64_t bytes_ = 0;
};

}  // namespace srdh::service
