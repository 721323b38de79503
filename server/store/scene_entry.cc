#include "store/scene_entry.h"

#include <filesystem>
#include <utility>

namespace srdh::service {

SceneEntry::SceneEntry(std::string id, std::string name, ScenePaths paths, SceneContent content, std::string replica, uint64_t ray_cap)
    : id_(std::move(id)),
      name_(std::move(name)),
      paths_(std::move(paths)),
      content_(std::move(content)),
      rays_(paths_, id_, std::move(replica), ray_cap, [this] { return SameGeneration(); }) {
  Touch();
}

bool SceneEntry::SameGeneration() const {
  absl::StatusOr<Manifest> m = ReadManifest(paths_, id_);
  // A manifest that cannot be read now (damaged, being repaired) is not another generation.
  if (!m.ok()) return std::filesystem::exists(paths_.Manifest());
  return m->generation == content_.generation;
}

void SceneEntry::Publish(std::shared_ptr<const SceneSnapshot> s) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    history_.push_back(s->stats);
    if (history_.size() > kStatsVersionsKept) history_.erase(history_.begin(), history_.end() - kStatsVersionsKept);
  }
  std::shared_ptr<const SceneSnapshot> old;
  {
    std::lock_guard<std::mutex> lock(snapshot_mu_);
    old = std::exchange(snapshot_, std::move(s));
  }  // the old snapshot, if this was its last holder, is freed outside the lock
}

bool SceneEntry::PublishIfNewer(std::shared_ptr<const SceneSnapshot> s) {
  std::lock_guard<std::mutex> one(publish_mu_);
  if (std::shared_ptr<const SceneSnapshot> now = Snapshot(); now && now->version >= s->version) return false;
  Publish(std::move(s));
  return true;
}

std::vector<std::shared_ptr<VersionStats>> SceneEntry::History() const {
  std::lock_guard<std::mutex> lock(mu_);
  return history_;
}

void SceneEntry::AddRebuildRecord(RebuildRecord r) {
  std::lock_guard<std::mutex> lock(mu_);
  rebuilds_.push_back(std::move(r));
  if (rebuilds_.size() > 64) rebuilds_.erase(rebuilds_.begin());
}

std::vector<RebuildRecord> SceneEntry::Rebuilds() const {
  std::lock_guard<std::mutex> lock(mu_);
  return rebuilds_;
}

}  // namespace srdh::service
