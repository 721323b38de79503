#include "core/rays/ray_io.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <random>
#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_check.h"
#include "core/scene/file_source.h"

namespace srdh {

namespace {
bool Beyond(const Vec3& v) {
  return std::fabs(v.x) > kMaxRayComponent || std::fabs(v.y) > kMaxRayComponent || std::fabs(v.z) > kMaxRayComponent;
}

/// Whether every ray passes (RayPassesChecks), without a branch per ray: the common case costs
/// a few instructions a ray; ValidateRays names the first fault when this says there is one.
bool AllRaysValid(std::span<const Ray> rays) {
  bool ok = true;
  for (const Ray& r : rays) ok &= RayPassesChecks(r);
  return ok;
}
}  // namespace

absl::Status ValidateRays(std::span<const Ray> rays) {
  if (AllRaysValid(rays)) return absl::OkStatus();
  for (size_t i = 0; i < rays.size(); ++i) {
    const Ray& r = rays[i];
    const char* fault = nullptr;
    if (!IsFinite(r.org)) fault = "origin is NaN or infinite";
    else if (!IsFinite(r.dir)) fault = "direction is NaN or infinite";
    else if (Beyond(r.org)) fault = "origin has a component beyond +-1.844e18 (Embree's limit)";
    else if (Beyond(r.dir)) fault = "direction has a component beyond +-1.844e18 (Embree's limit)";
    else if (r.dir.x == 0 && r.dir.y == 0 && r.dir.z == 0) fault = "direction is zero";
    else if (std::isnan(r.tmin) || std::isnan(r.tmax)) fault = "tmin or tmax is NaN";
    else if (!(r.tmin >= 0)) fault = "tmin is negative";
    else if (std::isinf(r.tmin)) fault = "tmin is infinite";
    else if (r.tmin > r.tmax) fault = "tmin is greater than tmax";
    if (fault)
      return absl::InvalidArgumentError(absl::StrCat(
          "ray ", i, ": ", fault, " (o = ", r.org.x, " ", r.org.y, " ", r.org.z, ", d = ",
          r.dir.x, " ", r.dir.y, " ", r.dir.z, ", t = [", r.tmin, ", ", r.tmax, "])"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<Ray>> ParseRays(std::span<const uint8_t> bytes, const std::string& what) {
  if (bytes.size() % sizeof(Ray) != 0)
    return absl::InvalidArgumentError(absl::StrCat(what, ": ", bytes.size(),
                                                   " bytes is not a whole number of 32-byte rays"));
  std::vector<Ray> rays;
  if (reinterpret_cast<uintptr_t>(bytes.data()) % alignof(Ray) == 0) {
    // Copied straight in (no zeroed vector first): the records are Rays where they lie.
    const Ray* first = reinterpret_cast<const Ray*>(bytes.data());
    rays.assign(first, first + bytes.size() / sizeof(Ray));
  } else {
    rays.resize(bytes.size() / sizeof(Ray));
    if (!bytes.empty()) std::memcpy(rays.data(), bytes.data(), bytes.size());
  }
  if (absl::Status s = ValidateRays(rays); !s.ok())
    return absl::InvalidArgumentError(absl::StrCat(what, ": ", s.message()));
  return rays;
}

absl::StatusOr<std::vector<uint8_t>> ReadFileBytes(const std::string& path) {
  // Never blocking, regular files only: a FIFO or a device in the store cannot pin a thread.
  int fd = OpenRegularFile(path);
  if (fd < 0) {
    if (errno == EINVAL) return absl::DataLossError(absl::StrCat(path, ": not a regular file"));
    return absl::NotFoundError(absl::StrCat(path, ": cannot open: ", std::strerror(errno)));
  }
  struct stat st {};
  if (::fstat(fd, &st) != 0) {
    ::close(fd);
    return absl::InvalidArgumentError(absl::StrCat(path, ": cannot read its size"));
  }
  std::vector<uint8_t> bytes(static_cast<size_t>(st.st_size));
  size_t done = 0;
  while (done < bytes.size()) {
    ssize_t n = ::read(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;
    done += static_cast<size_t>(n);
  }
  ::close(fd);
  if (done != bytes.size()) return absl::DataLossError(absl::StrCat(path, ": short read"));
  return bytes;
}

namespace {
/// A failed write: RESOURCE_EXHAUSTED when the disk or quota is full (the caller can free
/// space and retry), INTERNAL otherwise; both name the file and the system's reason.
absl::Status WriteError(const std::string& path, const char* what, int e) {
  std::string msg = absl::StrCat(path, ": ", what, ": ", std::strerror(e));
  if (e == ENOSPC || e == EDQUOT) return absl::ResourceExhaustedError(absl::StrCat(msg, " (the disk is full)"));
  return absl::InternalError(msg);
}
}  // namespace

absl::Status WriteFileAtomically(const std::string& path, std::span<const uint8_t> bytes) {
  // Unique per writer: replicas in containers may all be pid 1 over one shared directory,
  // and one process may write the same path from two threads.
  static const uint64_t process_tag = std::random_device{}() ^ (uint64_t{std::random_device{}()} << 32);
  static std::atomic<uint64_t> counter{0};
  std::string tmp = absl::StrCat(path, ".tmp.", ::getpid(), ".", absl::Hex(process_tag), ".", counter++);
  int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return WriteError(path, "cannot create", errno);
  size_t done = 0;
  while (done < bytes.size()) {
    ssize_t w = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) {
      int e = errno;
      ::close(fd);
      ::unlink(tmp.c_str());
      return WriteError(path, "write failed", e);
    }
    done += static_cast<size_t>(w);
  }
  if (::fsync(fd) != 0 || ::close(fd) != 0) {
    int e = errno;
    ::unlink(tmp.c_str());
    return WriteError(path, "fsync failed", e);
  }
  if (::rename(tmp.c_str(), path.c_str()) != 0) {
    int e = errno;
    ::unlink(tmp.c_str());
    return WriteError(path, "rename failed", e);
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<Ray>> ReadRaysFile(const std::string& path) {
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes(path);
  if (!bytes.ok()) return bytes.status();
  return ParseRays(*bytes, path);
}

absl::Status WriteRaysFile(const std::string& path, std::span<const Ray> rays) {
  return WriteFileAtomically(
      path, {reinterpret_cast<const uint8_t*>(rays.data()), rays.size() * sizeof(Ray)});
}

absl::StatusOr<std::vector<uint8_t>> ReadOccFile(const std::string& path) {
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes(path);
  if (!bytes.ok()) return bytes.status();
  for (size_t i = 0; i < bytes->size(); ++i)
    if ((*bytes)[i] > 1)
      return absl::InvalidArgumentError(absl::StrCat(path, ": byte ", i, " is ", (*bytes)[i], ", not 0 or 1"));
  return bytes;
}

absl::Status WriteOccFile(const std::string& path, std::span<const uint8_t> occluded) {
  return WriteFileAtomically(path, occluded);
}

}  // namespace srdh
