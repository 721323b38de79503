#include "rpc/unix_socket.h"

#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"

namespace srdh::service {

std::string UnixSocketPath(const std::string& listen) {
  if (!absl::StartsWith(listen, "unix:")) return "";
  std::string path = listen.substr(5);
  if (absl::StartsWith(path, "//")) path = path.substr(2);  // unix:///abs/path
  return path;
}

absl::Status PrepareUnixSocket(const std::string& path) {
  if (path.empty()) return absl::InvalidArgumentError("--listen unix: needs a path (unix:/run/srdh/srdh.sock)");
  sockaddr_un addr{};
  if (path.size() >= sizeof addr.sun_path)
    return absl::InvalidArgumentError(absl::StrCat("--listen ", path, ": longer than a unix socket path may be (", sizeof addr.sun_path - 1, ")"));
  struct stat st {};
  if (::lstat(path.c_str(), &st) != 0) {
    if (errno == ENOENT) return absl::OkStatus();
    return absl::FailedPreconditionError(absl::StrCat("--listen ", path, ": ", std::strerror(errno)));
  }
  if (!S_ISSOCK(st.st_mode))
    return absl::FailedPreconditionError(absl::StrCat("--listen ", path, ": exists and is not a socket; refusing to replace it"));
  int fd = ::socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return absl::InternalError(absl::StrCat("socket: ", std::strerror(errno)));
  addr.sun_family = AF_UNIX;
  std::memcpy(addr.sun_path, path.data(), path.size());
  bool answered = ::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) == 0;
  ::close(fd);
  if (answered) return absl::AlreadyExistsError(absl::StrCat("--listen ", path, ": another server listens on this socket"));
  if (::unlink(path.c_str()) != 0 && errno != ENOENT)
    return absl::FailedPreconditionError(absl::StrCat("--listen ", path, ": cannot remove the stale socket: ", std::strerror(errno)));
  return absl::OkStatus();
}

absl::StatusOr<ino_t> SecureUnixSocket(const std::string& path, mode_t mode) {
  if (::chmod(path.c_str(), mode) != 0) return absl::InternalError(absl::StrCat("--listen ", path, ": chmod: ", std::strerror(errno)));
  struct stat st {};
  if (::lstat(path.c_str(), &st) != 0 || !S_ISSOCK(st.st_mode))
    return absl::InternalError(absl::StrCat("--listen ", path, ": not a socket after binding"));
  return st.st_ino;
}

void RemoveUnixSocket(const std::string& path, ino_t inode) {
  struct stat st {};
  if (::lstat(path.c_str(), &st) == 0 && S_ISSOCK(st.st_mode) && st.st_ino == inode) ::unlink(path.c_str());
}

absl::StatusOr<mode_t> ParseSocketMode(const std::string& text) {
  char* end = nullptr;
  unsigned long v = std::strtoul(text.c_str(), &end, 8);
  if (text.empty() || *end != '\0' || v > 0777)
    return absl::InvalidArgumentError(absl::StrCat("--unix-socket-mode '", text, "': want an octal mode such as 0600 or 0660"));
  return static_cast<mode_t>(v);
}

}  // namespace srdh::service
