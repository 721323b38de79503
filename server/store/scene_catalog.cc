#include "store/scene_catalog.h"

#include <malloc.h>

#include <algorithm>
#include <chrono>
#include <cstdio>

#include "absl/strings/str_cat.h"

namespace srdh::service {

SceneCatalog::LoadGuard& SceneCatalog::LoadGuard::operator=(LoadGuard&& o) noexcept {
  if (this != &o) {
    if (slot_) slot_->Give();
    slot_ = std::move(o.slot_);
  }
  return *this;
}

SceneCatalog::LoadGuard::~LoadGuard() {
  if (slot_) slot_->Give();
}

absl::StatusOr<SceneCatalog::LoadGuard> SceneCatalog::LockLoad(const std::string& id, const LoadCancel& stop) {
  std::shared_ptr<LoadSlot> slot;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (loading_.size() > 64) std::erase_if(loading_, [](const auto& kv) { return kv.second.expired(); });
    std::weak_ptr<LoadSlot>& w = loading_[id];
    slot = w.lock();
    if (!slot) w = slot = std::make_shared<LoadSlot>();
  }
  {
    std::unique_lock<std::mutex> lock(slot->mu);
    while (slot->busy) {
      if (stop && stop()) return LoadCancelled(id);
      slot->freed.wait_for(lock, std::chrono::milliseconds(100));
    }
    slot->busy = true;
  }
  return LoadGuard(std::move(slot));
}

std::shared_ptr<SceneEntry> SceneCatalog::Find(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = scenes_.find(id);
  return it == scenes_.end() ? nullptr : it->second;
}

bool SceneCatalog::Has(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  return scenes_.count(id) || known_.count(id);
}

std::vector<std::shared_ptr<SceneEntry>> SceneCatalog::List() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<std::shared_ptr<SceneEntry>> out;
  for (const auto& [id, e] : scenes_) out.push_back(e);
  return out;
}

std::vector<SceneStore::Listed> SceneCatalog::Listing() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<SceneStore::Listed> out;
  for (const auto& [id, name] : known_) {
    auto it = scenes_.find(id);
    out.push_back({id, name, it == scenes_.end() ? nullptr : it->second});
  }
  return out;
}

size_t SceneCatalog::Stored() const {
  std::lock_guard<std::mutex> lock(mu_);
  return known_.size();
}

uint64_t SceneCatalog::MemoryInUse() const {
  std::lock_guard<std::mutex> lock(mu_);
  uint64_t total = 0;
  for (const auto& [id, e] : scenes_) total += SnapshotBytes(*e->Snapshot()) + e->LocalRaySetSize() * sizeof(Ray);
  return total;
}

void SceneCatalog::NoteStored(const std::string& id, const std::string& name) {
  std::lock_guard<std::mutex> lock(mu_);
  known_[id] = name;
}

std::optional<std::string> SceneCatalog::Refusal(const std::string& id, const FileStamp& manifest) {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = broken_.find(id);
  if (it == broken_.end()) return std::nullopt;
  if (manifest == it->second.manifest) return it->second.why;
  broken_.erase(it);
  return std::nullopt;
}

void SceneCatalog::MarkBroken(const std::string& id, const std::string& why, const FileStamp& manifest) {
  std::lock_guard<std::mutex> lock(mu_);
  broken_[id] = {why, manifest};
  known_.erase(id);  // not listed: it cannot answer
}

std::shared_ptr<SceneEntry> SceneCatalog::Place(std::shared_ptr<SceneEntry> e, LoadBudget::Reservation& reserved, bool* placed) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(e->id()); it != scenes_.end()) {
      if (placed) *placed = false;
      return it->second;
    }
    scenes_[e->id()] = e;
    known_[e->id()] = e->name();
    broken_.erase(e->id());
    ++loads_;
  }
  reserved.HandedOver();
  if (placed) *placed = true;
  return e;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneCatalog::Forget(const std::string& id) {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = scenes_.find(id);
  if (it == scenes_.end() && !known_.count(id)) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  std::shared_ptr<SceneEntry> e;
  if (it != scenes_.end()) e = it->second, scenes_.erase(it);
  known_.erase(id);
  broken_.erase(id);
  return e;
}

void SceneCatalog::DropStale(const std::shared_ptr<SceneEntry>& e) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(e->id()); it != scenes_.end() && it->second == e) scenes_.erase(it);
  }
  e->MarkDeleted();  // its ray set and trees belong to the deleted generation: never written
  std::fprintf(stderr, "srdh-server: scene %s was deleted and stored again elsewhere: the old copy in memory is dropped\n", e->id().c_str());
}

bool SceneCatalog::EvictOne(const std::string& keep) {
  std::shared_ptr<SceneEntry> victim;
  // The victim's load lock is held until its ray set part is written: a query that reloads
  // it meanwhile waits, and reads the part with every ray sampled into it.
  LoadGuard slot_held;
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<std::map<std::string, std::shared_ptr<SceneEntry>>::iterator> candidates;
    for (auto it = scenes_.begin(); it != scenes_.end(); ++it) {
      // use_count 1: only this map holds it; a call or a rebuild in flight keeps its scene.
      if (it->first == keep || it->second.use_count() != 1) continue;
      candidates.push_back(it);
    }
    std::sort(candidates.begin(), candidates.end(), [](auto a, auto b) { return a->second->LastUsed() < b->second->LastUsed(); });
    for (auto it : candidates) {
      std::weak_ptr<LoadSlot>& w = loading_[it->first];
      std::shared_ptr<LoadSlot> s = w.lock();
      if (!s) w = s = std::make_shared<LoadSlot>();
      if (!s->TryTake()) continue;  // being loaded: not a victim now
      slot_held = LoadGuard(std::move(s));
      victim = it->second;
      scenes_.erase(it);
      break;
    }
    if (!victim) return false;
  }
  if (absl::Status s = victim->PersistRaySet(); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: ray set not saved at eviction: %s\n", victim->id().c_str(), std::string(s.message()).c_str());
  std::fprintf(stderr, "srdh-server: scene %s evicted (least recently used; it reloads on its next query)\n", victim->id().c_str());
  ++evictions_;
  victim.reset();
  ::malloc_trim(0);
  return true;
}

SceneCatalog::Reconciled SceneCatalog::Reconcile(const std::set<std::string>& on_disk) {
  Reconciled r;
  std::vector<std::shared_ptr<SceneEntry>> gone;
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto it = known_.begin(); it != known_.end();) {
      if (on_disk.count(it->first)) {
        ++it;
        continue;
      }
      r.removed.push_back(it->first);
      if (auto s = scenes_.find(it->first); s != scenes_.end()) gone.push_back(s->second), scenes_.erase(s);
      it = known_.erase(it);
    }
    for (const std::string& id : on_disk)
      if (!known_.count(id) && !broken_.count(id)) r.fresh.push_back(id);
    for (const auto& [id, e] : scenes_) r.loaded.push_back(e);
  }
  for (auto& e : gone) e->MarkDeleted();
  return r;
}

}  // namespace srdh::service
