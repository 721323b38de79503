#include "store/file_lock.h"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "core/scene/file_source.h"

namespace srdh::service {
namespace {
/// Tries a write lock on the whole file; true if taken.
bool TryLock(int fd) {
  struct flock fl;
  std::memset(&fl, 0, sizeof fl);
  fl.l_type = F_WRLCK;
  fl.l_whence = SEEK_SET;
  return ::fcntl(fd, F_OFD_SETLK, &fl) == 0;
}
}  // namespace

FileLock::~FileLock() {
  if (fd_ >= 0) ::close(fd_);  // closing the last descriptor of the description drops the lock
}

absl::StatusOr<std::optional<FileLock>> FileLock::TryAcquire(const std::string& path, const std::string& holder) {
  int fd = OpenRegularFile(path, O_RDWR | O_CREAT);
  if (fd < 0) return absl::UnavailableError(absl::StrCat("lease: cannot open", errno == EINVAL ? " (not a regular file)" : "", ": ", std::strerror(errno)));
  if (!TryLock(fd)) {
    int e = errno;
    ::close(fd);
    if (e == EAGAIN || e == EACCES) return std::optional<FileLock>();
    return absl::UnavailableError(absl::StrCat("lease: cannot lock: ", std::strerror(e)));
  }
  FileLock lock(fd);
  // The holder's name, for whoever waits; the lock, not this text, is the lease.
  if (::ftruncate(fd, 0) == 0) {
    ssize_t w = ::pwrite(fd, holder.data(), holder.size(), 0);
    (void)w;
  }
  return std::optional<FileLock>(std::move(lock));
}

bool FileLock::Held(const std::string& path) {
  int fd = OpenRegularFile(path);
  if (fd < 0) return false;
  struct flock fl;
  std::memset(&fl, 0, sizeof fl);
  fl.l_type = F_WRLCK;
  fl.l_whence = SEEK_SET;
  bool held = ::fcntl(fd, F_OFD_GETLK, &fl) == 0 && fl.l_type != F_UNLCK;
  ::close(fd);
  return held;
}

std::string FileLock::Holder(const std::string& path) {
  int fd = OpenRegularFile(path);
  if (fd < 0) return "";
  char buf[512];
  ssize_t n = ::pread(fd, buf, sizeof buf, 0);
  ::close(fd);
  return n > 0 ? std::string(buf, static_cast<size_t>(n)) : "";
}

}  // namespace srdh::service
