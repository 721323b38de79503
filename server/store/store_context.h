// Inside the store (server/store/*.cc only): what every part of the store shares and never
// changes after the store is made (its layout, limits and options), the flag that stops
// every load, and the counter that names staging and trash directories.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>

#include "core/scene/file_source.h"
#include "engine/snapshot.h"
#include "store/layout.h"
#include "store/limits.h"
#include "store/scene_entry.h"
#include "store/scene_store.h"

namespace srdh::service {

struct StoreContext {
  StoreContext(std::string data_dir, ServerLimits l, StoreOptions o) : layout(std::move(data_dir)), limits(l), options(std::move(o)) {}

  const StoreLayout layout;
  const ServerLimits limits;
  const StoreOptions options;
  /// Set once the server stops: every load in progress and every later one is CANCELLED.
  std::atomic<bool> stopping{false};
  /// Distinct names for this replica's staging and trash directories.
  std::atomic<uint64_t> staging_counter{0};

  /// `cancelled`, or the server stopping.
  LoadCancel CancelOf(const LoadCancel& cancelled) const;
  /// The loader's limits for a load holding `reserved` bytes of the budget, of a scene whose
  /// upload is `upload_bytes` long (what it may expand to: ServerLimits::TriangleAllowance).
  LoadLimits LoadLimitsFor(uint64_t reserved, const LoadCancel& cancelled, uint64_t upload_bytes) const;
  /// A new entry for a scene of this store.
  std::shared_ptr<SceneEntry> NewEntry(const std::string& id, const std::string& name, SceneContent content) const;
};

}  // namespace srdh::service
