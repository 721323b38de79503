#include "core/scene/file_source.h"

#include <fcntl.h>
#include <linux/openat2.h>
#include <sys/stat.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"

namespace srdh {
namespace {

/// Input echoed into a message is cut short, so that a hostile name cannot blow up a gRPC
/// status (trailing metadata has a hard size limit).
std::string Quote(const std::string& s) {
  std::string out = s.size() > 200 ? s.substr(0, 200) + "..." : s;
  for (char& c : out)
    if (static_cast<unsigned char>(c) < 0x20) c = '?';
  return absl::StrCat("'", out, "'");
}

bool HasScheme(const std::string& ref) {
  // RFC 3986 scheme: ALPHA *( ALPHA / DIGIT / "+" / "-" / "." ) ":"
  size_t colon = ref.find(':');
  if (colon == std::string::npos || colon == 0) return false;
  for (size_t i = 0; i < colon; ++i) {
    char c = ref[i];
    if (!(absl::ascii_isalnum(c) || c == '+' || c == '-' || c == '.')) return false;
  }
  return absl::ascii_isalpha(ref[0]);
}

/// Opens `path` for reading beneath `dir_fd` without following any symlink (openat2 with
/// RESOLVE_BENEATH | RESOLVE_NO_SYMLINKS); O_NONBLOCK so that a FIFO cannot pin the thread.
int OpenNoFollow(int dir_fd, const std::string& path) {
  struct open_how how {};
  how.flags = O_RDONLY | O_CLOEXEC | O_NONBLOCK | O_NOFOLLOW | O_NOCTTY;
  how.resolve = RESOLVE_NO_SYMLINKS | RESOLVE_NO_MAGICLINKS | (dir_fd == AT_FDCWD ? 0 : RESOLVE_BENEATH);
  long fd = ::syscall(SYS_openat2, dir_fd, path.c_str(), &how, sizeof(how));
  if (fd >= 0 || errno != ENOSYS) return static_cast<int>(fd);
  // Kernels before 5.6: O_NOFOLLOW guards the last component.
  return ::openat(dir_fd, path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK | O_NOFOLLOW | O_NOCTTY);
}

absl::StatusOr<std::string> ReadFd(int fd, uint64_t max_bytes, const std::string& display) {
  struct stat st {};
  if (::fstat(fd, &st) != 0) return absl::InternalError(absl::StrCat(display, ": cannot stat: ", std::strerror(errno)));
  if (!S_ISREG(st.st_mode)) return absl::InvalidArgumentError(absl::StrCat(display, ": not a regular file"));
  if (static_cast<uint64_t>(st.st_size) > max_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(display, ": ", st.st_size, " bytes exceeds the load budget left by --memory-budget-mib: ", max_bytes));
  // Back to blocking reads: a regular file never blocks for long.
  ::fcntl(fd, F_SETFL, ::fcntl(fd, F_GETFL) & ~O_NONBLOCK);
  std::string out;
  out.resize(static_cast<size_t>(st.st_size));
  size_t done = 0;
  while (done < out.size()) {
    ssize_t n = ::read(fd, out.data() + done, out.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) return absl::InternalError(absl::StrCat(display, ": read failed: ", std::strerror(errno)));
    if (n == 0) break;
    done += static_cast<size_t>(n);
  }
  out.resize(done);
  return out;
}

}  // namespace

absl::StatusOr<std::string> NormalizeInside(const std::string& referrer, const std::string& reference) {
  auto refuse = [&](const std::string& why) {
    return absl::InvalidArgumentError(absl::StrCat(referrer, ": reference ", Quote(reference), " ", why));
  };
  if (reference.empty()) return refuse("is empty");
  if (reference.find('\0') != std::string::npos) return refuse("holds a NUL byte");
  if (reference.find('\\') != std::string::npos) return refuse("holds a backslash");
  if (reference[0] == '/') return refuse("is an absolute path; references must stay inside the upload");
  if (HasScheme(reference)) return refuse("is a URI with a scheme; only relative paths inside the upload (and data: URIs) are allowed");
  std::vector<std::string> parts;
  size_t slash = referrer.rfind('/');
  if (slash != std::string::npos)
    for (absl::string_view p : absl::StrSplit(referrer.substr(0, slash), '/', absl::SkipEmpty())) parts.emplace_back(p);
  for (absl::string_view p : absl::StrSplit(reference, '/', absl::SkipEmpty())) {
    if (p == ".") continue;
    if (p == "..") {
      if (parts.empty()) return refuse("leaves the upload ('..' above its root)");
      parts.pop_back();
      continue;
    }
    parts.emplace_back(p);
  }
  if (parts.empty()) return refuse("names no file");
  std::string out;
  for (const std::string& p : parts) absl::StrAppend(&out, out.empty() ? "" : "/", p);
  return out;
}

absl::StatusOr<std::string> UploadFileSource::Resolve(const std::string& referrer, const std::string& reference) const {
  absl::StatusOr<std::string> name = NormalizeInside(referrer, reference);
  if (!name.ok()) return name.status();
  if (!files_.contains(*name))
    return absl::NotFoundError(absl::StrCat(referrer, ": reference ", Quote(reference), " names '", *name,
                                            "', which is not a file of this upload"));
  return name;
}

absl::StatusOr<std::string> UploadFileSource::Read(const std::string& name, uint64_t max_bytes) const {
  auto it = files_.find(name);
  if (it == files_.end()) return absl::InvalidArgumentError(absl::StrCat(Quote(name), " is not a file of this upload"));
  if (it->second > max_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(name, ": ", it->second, " bytes exceeds the load budget left by --memory-budget-mib: ", max_bytes));
  int dir = ::open(root_.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dir < 0) return absl::InternalError(absl::StrCat("upload directory: ", std::strerror(errno)));
  int fd = OpenNoFollow(dir, name);
  int open_errno = errno;
  ::close(dir);
  if (fd < 0) return absl::InvalidArgumentError(absl::StrCat(name, ": cannot open: ", std::strerror(open_errno)));
  absl::StatusOr<std::string> bytes = ReadFd(fd, max_bytes, name);
  ::close(fd);
  return bytes;
}

absl::StatusOr<std::string> MemoryFileSource::Resolve(const std::string& referrer, const std::string& reference) const {
  absl::StatusOr<std::string> name = NormalizeInside(referrer, reference);
  if (!name.ok()) return name.status();
  if (!files_.contains(*name))
    return absl::NotFoundError(absl::StrCat(referrer, ": reference ", Quote(reference), " names no file of this set"));
  return name;
}

absl::StatusOr<std::string> MemoryFileSource::Read(const std::string& name, uint64_t max_bytes) const {
  auto it = files_.find(name);
  if (it == files_.end()) return absl::InvalidArgumentError(absl::StrCat(Quote(name), " is not a file of this set"));
  if (it->second.size() > max_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(name, ": ", it->second.size(), " bytes exceeds the load budget of ", max_bytes));
  return it->second;
}

absl::StatusOr<std::string> LocalFileSource::Resolve(const std::string& referrer, const std::string& reference) const {
  if (reference.empty()) return absl::InvalidArgumentError(absl::StrCat(referrer, ": empty reference"));
  std::string ref = reference;
  if (ref.rfind("file://", 0) == 0) ref = ref.substr(7);
  std::filesystem::path p(ref);
  if (p.is_absolute()) return ref;
  return (std::filesystem::path(referrer).parent_path() / p).lexically_normal().string();
}

absl::StatusOr<std::string> LocalFileSource::Read(const std::string& name, uint64_t max_bytes) const {
  return ReadRegularFile(name, max_bytes, name);
}

int OpenRegularFile(const std::string& path, int flags) {
  int fd = ::open(path.c_str(), flags | O_CLOEXEC | O_NONBLOCK | O_NOCTTY, 0600);
  if (fd < 0) return -1;
  struct stat st {};
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    errno = EINVAL;
    return -1;
  }
  ::fcntl(fd, F_SETFL, ::fcntl(fd, F_GETFL) & ~O_NONBLOCK);  // a regular file never blocks for long
  return fd;
}

absl::StatusOr<std::string> ReadRegularFile(const std::string& path, uint64_t max_bytes, const std::string& display) {
  int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK | O_NOCTTY);
  if (fd < 0) {
    if (errno == ENOENT) return absl::NotFoundError(absl::StrCat(display, ": no such file"));
    return absl::InvalidArgumentError(absl::StrCat(display, ": cannot open: ", std::strerror(errno)));
  }
  absl::StatusOr<std::string> bytes = ReadFd(fd, max_bytes, display);
  ::close(fd);
  return bytes;
}

int JsonDepth(const char* text, size_t size, int limit) {
  int depth = 0, deepest = 0;
  bool in_string = false;
  for (size_t i = 0; i < size; ++i) {
    char c = text[i];
    if (in_string) {
      if (c == '\\') ++i;
      else if (c == '"') in_string = false;
      continue;
    }
    if (c == '"') in_string = true;
    else if (c == '[' || c == '{') {
      deepest = std::max(deepest, ++depth);
      if (deepest > limit) return deepest;
    } else if (c == ']' || c == '}') --depth;
  }
  return deepest;
}

}  // namespace srdh
