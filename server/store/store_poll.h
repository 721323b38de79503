// Inside the store (server/store/*.cc only): what a poll of the store finds that other
// replicas did (docs/replicas.md, "What each replica does"): new and deleted scenes, another
// generation under an id held here, newer stored trees, default precisions, and the other
// parts of each ray set.
#pragma once

#include <memory>

#include "store/scene_catalog.h"
#include "store/scene_load.h"
#include "store/store_context.h"

namespace srdh::service {

class StorePoller {
 public:
  StorePoller(const StoreContext& ctx, SceneCatalog& catalog, SceneLoader& loader) : ctx_(ctx), catalog_(catalog), loader_(loader) {}
  /// SceneStore::Poll.
  PollResult Poll();

 private:
  /// A scene in memory brought up to what the store holds: a new default precision, a newer
  /// stored tree, the other replicas' ray set parts; dropped when it is another generation.
  void Refresh(const std::shared_ptr<SceneEntry>& e, PollResult& r);
  const StoreContext& ctx_;
  SceneCatalog& catalog_;
  SceneLoader& loader_;
};

}  // namespace srdh::service
