// Shared-memory regions of local clients (RegisterRegion, OccludedRequest.shm): sealed memfds
// that the client itself handed to the server (rpc/fd_handoff.h), mapped after checking that
// they are what the client claims. The deliberate exception to "the server touches only its
// data directory" (docs/security.md): memory of a process of the server's own user that the
// process passed in, sealed so that it cannot shrink under the mapping (touching pages a
// shrink had removed would raise SIGBUS here).
#pragma once

#include <sys/types.h>

#include <atomic>
#include <condition_variable>
#include <functional>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "core/ray.h"
#include "rpc/fd_handoff.h"

namespace srdh::service {

struct RegionLimits {
  int max_regions = 64;                 ///< mapped at once, all clients together (--shm-max-regions)
  uint64_t max_bytes = uint64_t{1} << 30;  ///< mapped at once, all clients together (--shm-max-mib)
};

/// Whether `size` bytes at `offset` lie within a region of `region_size` bytes, without
/// overflow.
bool WithinRegion(uint64_t region_size, uint64_t offset, uint64_t size);

/// One mapped region. Unmapped when the last holder lets go: the table, and each query that
/// is using it, so that an unregister in the middle of a query never pulls pages from under it.
class Region {
 public:
  /// The memory object's identity: one region per object at a time.
  struct Object {
    dev_t dev = 0;
    ino_t ino = 0;
    auto operator<=>(const Object&) const = default;
  };
  Region(std::string id, std::string owner, pid_t pid, uint64_t start_time, Object object, uint8_t* base, uint64_t size)
      : id_(std::move(id)), owner_(std::move(owner)), pid_(pid), start_time_(start_time), object_(object), base_(base), size_(size) {}
  ~Region();
  Region(const Region&) = delete;
  Region& operator=(const Region&) = delete;

  const std::string& id() const { return id_; }
  const std::string& owner() const { return owner_; }
  pid_t pid() const { return pid_; }
  uint64_t start_time() const { return start_time_; }
  Object object() const { return object_; }
  uint64_t size() const { return size_; }

  /// The bytes of the `count` rays at byte `offset`, where they lie; OUT_OF_RANGE when they do
  /// not lie within the region. The client may rewrite them at any time: they are copied out
  /// (a block at a time, or whole) before they are checked and traced.
  absl::StatusOr<std::span<const uint8_t>> RayBytes(uint64_t offset, uint64_t count) const;
  /// The `size` bytes at `offset`, or null when they do not lie within the region (a doorbell's
  /// control block). The client may write them at any time.
  uint8_t* At(uint64_t offset, uint64_t size) const { return WithinRegion(size_, offset, size) ? base_ + offset : nullptr; }
  /// Writes `bits` at byte `offset`; OUT_OF_RANGE when they do not fit.
  absl::Status WriteAnswers(uint64_t offset, const std::string& bits) const;

 private:
  const std::string id_, owner_;
  const pid_t pid_;
  const uint64_t start_time_;
  const Object object_;
  uint8_t* const base_;
  const uint64_t size_;
};

/// Whether a gRPC peer ("unix:...", "ipv4:127.0.0.1:5000", "ipv6:[::1]:5000") is on this host's
/// loopback or a unix socket.
bool IsLocalPeer(const std::string& peer);

/// The start time of process `pid` (field 22 of /proc/PID/stat, clock ticks since boot), or 0
/// when there is no such process.
uint64_t ProcessStartTime(pid_t pid);

/// The mapped regions, their limits, and a reaper that drops the regions of processes that
/// ended (checked every second, by pid and start time, so that a reused pid does not count).
class RegionTable {
 public:
  explicit RegionTable(RegionLimits limits);
  ~RegionTable();
  RegionTable(const RegionTable&) = delete;
  RegionTable& operator=(const RegionTable&) = delete;

  /// Checks the descriptor a client handed over (its seals first, then: a regular file of this
  /// user, open for reading and writing, `size` bytes, within the limits, not registered
  /// already), maps it and adds it for `owner` (Caller::identity), alive while the process that
  /// sent it lives. Nothing is opened: the descriptor is the client's own. Errors name what was
  /// wrong: FAILED_PRECONDITION (not a memfd, not sealed, another user's, read-only, a size that
  /// differs), ALREADY_EXISTS (the object is registered, by this caller or another),
  /// RESOURCE_EXHAUSTED (a limit), NOT_FOUND (the sender has ended).
  absl::StatusOr<std::shared_ptr<Region>> Register(HandedFd handed, uint64_t size, const std::string& owner);
  /// Drops `id` from the table (unmapped once no query holds it). Nothing for an unknown id.
  void Unregister(const std::string& id);
  /// The region `id` of `owner`: NOT_FOUND for an unknown id, PERMISSION_DENIED for another
  /// caller's.
  absl::StatusOr<std::shared_ptr<Region>> Find(const std::string& id, const std::string& owner) const;
  /// Drops every region (shutdown).
  void Clear();
  /// Called (from the reaper's thread, no lock held) with the id of each region it dropped
  /// because its process ended, so that what else holds the region lets go too.
  void SetOnReaped(std::function<void(const std::string& id)> f);
  uint64_t count() const;
  uint64_t bytes() const;

 private:
  void Reap();

  const RegionLimits limits_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool stopping_ = false;
  std::map<std::string, std::shared_ptr<Region>> regions_;
  std::map<Region::Object, std::string> objects_;  ///< the memory objects registered, and their region
  uint64_t bytes_ = 0;
  std::function<void(const std::string&)> on_reaped_;  // under mu_
  std::thread reaper_;
};

}  // namespace srdh::service
