// A scene's rebuild lease: one builder per scene across the replicas that share a data
// directory. It is a lock on rebuild.lease in the scene's directory (store/file_lock.h: an
// open file description lock that the kernel, or NFSv4's client lease, drops when its
// holder dies, kill -9 included), whose text names the holder for those who wait.
#pragma once

#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "store/file_lock.h"
#include "store/layout.h"

namespace srdh::service {

class StoreLease {
 public:
  StoreLease(StoreLease&&) noexcept = default;
  StoreLease& operator=(StoreLease&&) = delete;

  /// Takes the scene's lease if no one holds it, writing `holder` into it; nullopt when
  /// another holds it (see Holder). An error when the file cannot be opened (the scene's
  /// directory is gone, for one).
  static absl::StatusOr<std::optional<StoreLease>> TryAcquire(const ScenePaths& scene, const std::string& holder);
  /// Whether anyone holds the scene's lease now (no lease file: no one).
  static bool Held(const ScenePaths& scene);
  /// The text its holder wrote, without its trailing newlines (the last holder's, if none
  /// holds it now); empty if none.
  static std::string Holder(const ScenePaths& scene);

 private:
  explicit StoreLease(FileLock lock) : lock_(std::move(lock)) {}
  FileLock lock_;
};

}  // namespace srdh::service
