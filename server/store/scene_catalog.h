// Inside the store (server/store/*.cc only): the catalog. Which scenes are stored (as of the
// last scan), which are in memory and which failed to load; one loader of a scene id at a
// time; and eviction, least recently used first, of scenes no call holds.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/snapshot.h"
#include "store/load_budget.h"
#include "store/posix_file.h"
#include "store/scene_entry.h"
#include "store/scene_store.h"

namespace srdh::service {

class SceneCatalog {
 public:
  struct LoadSlot;
  /// The one loader of a scene id while it is held; given back when it goes.
  class LoadGuard {
   public:
    LoadGuard() = default;
    explicit LoadGuard(std::shared_ptr<LoadSlot> s) : slot_(std::move(s)) {}
    LoadGuard(LoadGuard&& o) noexcept : slot_(std::move(o.slot_)) {}
    LoadGuard& operator=(LoadGuard&& o) noexcept;
    ~LoadGuard();

   private:
    std::shared_ptr<LoadSlot> slot_;
  };

  /// Waits (until `stop`) to be the one loader of `id`.
  absl::StatusOr<LoadGuard> LockLoad(const std::string& id, const LoadCancel& stop);

  std::shared_ptr<SceneEntry> Find(const std::string& id) const;
  /// Stored (as of the last scan) or in memory.
  bool Has(const std::string& id) const;
  std::vector<std::shared_ptr<SceneEntry>> List() const;
  std::vector<SceneStore::Listed> Listing() const;
  size_t Stored() const;
  /// Bytes of the scenes in memory: snapshot (scene and trees) and this replica's ray set part.
  uint64_t MemoryInUse() const;
  uint64_t Loads() const { return loads_.load(); }
  uint64_t Evictions() const { return evictions_.load(); }

  /// Lists a stored scene by name.
  void NoteStored(const std::string& id, const std::string& name);
  /// Why a stored scene is refused: it failed to load, and its manifest is still `manifest`
  /// (a changed one, a repair or another generation, is tried again). nullopt: not refused.
  std::optional<std::string> Refusal(const std::string& id, const FileStamp& manifest);
  /// The scene failed to load: refused until its manifest changes, and no longer listed.
  void MarkBroken(const std::string& id, const std::string& why, const FileStamp& manifest);
  /// Puts a loaded scene into memory and lists it, the reservation's bytes handed over to it
  /// (counted in MemoryInUse before they leave the budget's reservations). A scene already in
  /// memory (loaded meanwhile) stays, and is returned instead (`placed` false).
  std::shared_ptr<SceneEntry> Place(std::shared_ptr<SceneEntry> e, LoadBudget::Reservation& reserved, bool* placed = nullptr);
  /// Forgets a scene being deleted (its load lock held): its entry if it was in memory;
  /// NOT_FOUND when it was neither stored nor in memory.
  absl::StatusOr<std::shared_ptr<SceneEntry>> Forget(const std::string& id);
  /// Drops `e` from memory if it is still the entry held for its id (a stale generation).
  void DropStale(const std::shared_ptr<SceneEntry>& e);
  /// Drops the least recently used scene in memory that no call holds, other than `keep`,
  /// its ray set part written first; false when there is none.
  bool EvictOne(const std::string& keep);

  /// What a scan of the store finds against the catalog: scenes no longer on disk are forgotten
  /// (their entries, marked deleted, in `gone`); scenes on disk not listed and not refused are
  /// `fresh`; `loaded` is every scene in memory.
  struct Reconciled {
    std::vector<std::string> removed, fresh;
    std::vector<std::shared_ptr<SceneEntry>> loaded;
  };
  Reconciled Reconcile(const std::set<std::string>& on_disk);

 private:
  mutable std::mutex mu_;
  std::map<std::string, std::weak_ptr<LoadSlot>> loading_;     // under mu_: scenes being loaded or uploaded
  std::map<std::string, std::shared_ptr<SceneEntry>> scenes_;  // under mu_: in memory
  std::map<std::string, std::string> known_;                   // under mu_: id -> name, every stored scene as of the last scan
  struct Broken {
    std::string why;
    FileStamp manifest;
  };
  std::map<std::string, Broken> broken_;  // under mu_: stored scenes that failed to load
  std::atomic<uint64_t> loads_{0}, evictions_{0};
};

/// One loader of a scene id at a time: a flag under a mutex (not a timed mutex, whose timed
/// lock ThreadSanitizer cannot follow), waited on in slices so that a wait can be cancelled.
struct SceneCatalog::LoadSlot {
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

}  // namespace srdh::service
