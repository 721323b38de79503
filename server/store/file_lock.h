// An exclusive lock on a file, held as an open file description lock (fcntl F_OFD_SETLK).
// The kernel (or, on NFSv4, the server's client lease) drops it when its holder dies,
// kill -9 included, so no holder can leave a file locked behind it. The file's text names
// the holder, for those who wait. The store holds one per running replica name
// (replicas/<replica>.lock); a scene's rebuild lease (server/replica/store_lease.h) is one.
#pragma once

#include <optional>
#include <string>

#include "absl/status/statusor.h"

namespace srdh::service {

class FileLock {
 public:
  FileLock(FileLock&& o) noexcept : fd_(o.fd_) { o.fd_ = -1; }
  FileLock& operator=(FileLock&&) = delete;
  ~FileLock();

  /// Takes the lock at `path` if no one holds it, writing `holder` into it; nullopt when
  /// another holds it (see Holder). An error when the file cannot be opened (its directory
  /// is gone, for one).
  static absl::StatusOr<std::optional<FileLock>> TryAcquire(const std::string& path, const std::string& holder);
  /// Whether anyone holds the lock at `path` now (a missing file: no one).
  static bool Held(const std::string& path);
  /// The text its holder wrote (the last holder's, if none holds it now); empty if none.
  static std::string Holder(const std::string& path);

 private:
  explicit FileLock(int fd) : fd_(fd) {}
  int fd_ = -1;
};

}  // namespace srdh::service
