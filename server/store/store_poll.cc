// What a poll of the store finds that other replicas did (docs/replicas.md, "What each
// replica does"): new and deleted scenes, another generation under an id held here, newer
// stored trees, default precisions, and the other parts of each ray set.
#include <cstdio>
#include <filesystem>
#include <set>

#include "store/load_budget.h"
#include "store/scene_store.h"

namespace srdh::service {
namespace fs = std::filesystem;

PollResult SceneStore::Poll() {
  PollResult r;
  std::set<std::string> on_disk;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(layout_.Scenes(), ec)) {
    std::string id = e.path().filename().string();
    if (IsSceneIdName(id) && fs::exists(layout_.Scene(id).Manifest())) on_disk.insert(id);
  }
  if (ec) return r;  // the store is unreachable now: change nothing
  std::vector<std::shared_ptr<SceneEntry>> gone, loaded;
  std::vector<std::string> fresh;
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
      if (!known_.count(id) && !broken_.count(id)) fresh.push_back(id);
    for (const auto& [id, e] : scenes_) loaded.push_back(e);
  }
  for (auto& e : gone) e->MarkDeleted();
  for (const std::string& id : fresh) {
    absl::StatusOr<Manifest> m = ReadManifest(layout_.Scene(id), id);
    if (!m.ok()) continue;  // an upload being renamed in, or damaged: the next poll sees
    {
      std::lock_guard<std::mutex> lock(mu_);
      known_[id] = m->name;
    }
    r.added.push_back(id);
    if (options_.preload) {  // warm, when it fits beside what is loaded
      if (absl::StatusOr<LoadGuard> one_load = LockLoad(id, nullptr); one_load.ok()) LoadLazily(id, /*may_evict=*/false).IgnoreError();
    }
  }
  for (const auto& e : loaded) {
    if (e->Deleted()) continue;
    if (StampOf(e->paths().Manifest()) != e->ManifestStamp()) {
      // Another replica set a default precision, or deleted the scene and stored the same
      // content again (another generation: what this replica holds of it is stale).
      FileStamp stamp;
      absl::StatusOr<Manifest> m = ReadManifest(e->paths(), e->id(), &stamp);
      if (m.ok() && m->generation != e->generation()) {
        DropStale(e);
        r.removed.push_back(e->id());
        r.added.push_back(e->id());
        continue;
      }
      if (m.ok()) {
        e->SetManifestStamp(stamp);
        e->SetDefaultPrecisionInMemory(m->precision);
      }
    }
    uint64_t before = e->Snapshot()->version;
    absl::StatusOr<uint64_t> v = LoadStoredTree(*e);
    if (!v.ok())
      std::fprintf(stderr, "srdh-server: scene %s: stored SRDH tree not loaded: %s\n", e->id().c_str(), std::string(v.status().message()).c_str());
    else if (*v > before)
      r.new_versions.emplace_back(e->id(), *v);
    e->CountOtherParts();
  }
  r.stored.assign(on_disk.begin(), on_disk.end());
  return r;
}

}  // namespace srdh::service
