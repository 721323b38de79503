// One writer per scene across replicas that share a data directory: a lease on a file in the
// scene's directory, held as an open file description lock (fcntl F_OFD_SETLK). The kernel
// (or, on NFSv4, the server's client lease) drops it when its holder dies, kill -9 included,
// so no holder can leave a scene locked behind it. The file's text names the holder, for
// those who wait.
#pragma once

#include <optional>
#include <string>

#include "absl/status/statusor.h"

namespace srdh::service {

class StoreLease {
 public:
  StoreLease(StoreLease&& o) noexcept : fd_(o.fd_) { o.fd_ = -1; }
  StoreLease& operator=(StoreLease&&) = delete;
  ~StoreLease();

  /// Takes the lease at `path` if no one holds it, writing `holder` into it; nullopt when
  /// another holds it (see Holder). An error when the file cannot be opened (the scene's
  /// directory is gone, for one).
  static absl::StatusOr<std::optional<StoreLease>> TryAcquire(const std::string& path, const std::string& holder);
  /// Whether anyone holds the lease at `path` now (a missing file: no one).
  static bool Held(const std::string& path);
  /// The text its holder wrote (the last holder's, if none holds it now); empty if none.
  static std::string Holder(const std::string& path);

 private:
  explicit StoreLease(int fd) : fd_(fd) {}
  int fd_ = -1;
};

}  // namespace srdh::service
