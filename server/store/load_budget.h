// Inside the store (server/store/*.cc only): how loads share the memory budget and take
// turns per scene id. A load reserves bytes of --memory-budget-mib before it parses and
// builds, so that loads of different scenes run side by side within the budget; one loader
// of an id runs at a time.
#pragma once

#include <algorithm>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>

#include "absl/status/status.h"
#include "store/scene_store.h"

namespace srdh::service {

/// CANCELLED for the load of `id` (logged): its call went away, or the server is stopping.
absl::Status LoadCancelled(const std::string& id);

/// What a load of stored files of `bytes` bytes reserves at first: a JSON document's
/// parse peaks near 8 times its size; a loader that needs more grows its reservation.
uint64_t FirstReservation(uint64_t bytes);

/// Bytes of the memory budget held for one load while it runs: loads of different scenes
/// run side by side, each bounded by what it holds, so together they stay within the budget.
class SceneStore::Reservation {
 public:
  explicit Reservation(SceneStore& store) : store_(store) {}
  ~Reservation() { Release(); }
  Reservation(const Reservation&) = delete;
  Reservation& operator=(const Reservation&) = delete;
  uint64_t bytes() const { return bytes_; }
  /// Holds `want` bytes (at most the whole budget), never less than it holds already. While
  /// other loads hold what is missing, it gives back what it holds and waits for them (only
  /// loads that hold nothing wait, so no two wait for each other), for at most 30 s; alone,
  /// or after that, it takes what is free even if less. CANCELLED when `cancelled` says so.
  absl::Status Take(uint64_t want, const std::string& id, const LoadCancel& cancelled);
  /// Twice what it holds (at least 64 MiB): a loader that needed more than estimated.
  uint64_t Doubled() const { return std::max<uint64_t>(64ull << 20, bytes_ > UINT64_MAX / 2 ? UINT64_MAX : 2 * bytes_); }
  /// The one way a load makes room: holds at least `need` bytes, taking what is free, then
  /// evicting (`evict_one`: the least recently used scene no call holds; false when none is
  /// left), and, while other loads hold what is still missing, giving back what it holds and
  /// waiting for them, as a load that would fit alone on this server queues behind the
  /// others instead of failing (until `cancelled`: its call's deadline, its client gone, the
  /// server stopping). RESOURCE_EXHAUSTED, naming `what` and the budget, only when nothing
  /// more can be evicted and no other load holds any of the budget.
  absl::Status Ensure(uint64_t need, const std::string& id, const LoadCancel& cancelled, const std::function<bool()>& evict_one,
                      const std::string& what);
  /// The bytes become the scene's, counted in MemoryInUse from now: called with the store's
  /// mu_ held, in the same section that puts the scene into memory.
  void HandOverLocked() {
    store_.reserved_ -= bytes_;
    bytes_ = 0;
  }
  void Release();

 private:
  SceneStore& store_;
  uint64_t bytes_ = 0;
};

/// One loader of a scene id at a time: a flag under a mutex (not a timed mutex, whose timed
/// lock ThreadSanitizer cannot follow), waited on in slices so that a wait can be cancelled.
struct SceneStore::LoadSlot {
  std::mutex mu;
  std::condition_variable freed;
  bool busy = false;
  /// Takes the slot if it is free now.
  bool TryTake() {
    std::lock_guard<std::mutex> lock(mu);
    if (busy) return false;
    busy = true;
    return true;
  }
  void Give() {
    {
      std::lock_guard<std::mutex> lock(mu);
      busy = false;
    }
    freed.notify_all();
  }
};
struct SceneStore::LoadGuard {
  std::shared_ptr<LoadSlot> slot;  ///< held (taken) while non-null
  LoadGuard() = default;
  explicit LoadGuard(std::shared_ptr<LoadSlot> s) : slot(std::move(s)) {}
  LoadGuard(LoadGuard&& o) noexcept : slot(std::move(o.slot)) {}
  LoadGuard& operator=(LoadGuard&& o) noexcept {
    if (this != &o) {
      if (slot) slot->Give();
      slot = std::move(o.slot);
    }
    return *this;
  }
  ~LoadGuard() {
    if (slot) slot->Give();
  }
};

}  // namespace srdh::service
