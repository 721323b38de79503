#include "replica/store_lease.h"

namespace srdh::service {

absl::StatusOr<std::optional<StoreLease>> StoreLease::TryAcquire(const ScenePaths& scene, const std::string& holder) {
  absl::StatusOr<std::optional<FileLock>> lock = FileLock::TryAcquire(scene.RebuildLease(), holder);
  if (!lock.ok()) return lock.status();
  if (!*lock) return std::optional<StoreLease>();
  return std::optional<StoreLease>(StoreLease(std::move(**lock)));
}

bool StoreLease::Held(const ScenePaths& scene) { return FileLock::Held(scene.RebuildLease()); }

std::string StoreLease::Holder(const ScenePaths& scene) {
  std::string holder = FileLock::Holder(scene.RebuildLease());
  while (!holder.empty() && holder.back() == '\n') holder.pop_back();
  return holder;
}

}  // namespace srdh::service
