#include "rpc/regions.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstring>
#include <fstream>
#include <random>
#include <sstream>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"

namespace srdh::service {
namespace {

/// 128 random bits as hex: a region id cannot be guessed, and is bound to its caller besides.
std::string NewRegionId() {
  static std::mutex mu;
  static std::random_device rd;
  std::lock_guard<std::mutex> lock(mu);
  std::string id = "r";
  for (int i = 0; i < 4; ++i) absl::StrAppend(&id, absl::Hex(rd(), absl::kZeroPad8));
  return id;
}

}  // namespace

Region::~Region() { ::munmap(base_, size_); }

bool WithinRegion(uint64_t region_size, uint64_t offset, uint64_t size) { return offset <= region_size && size <= region_size - offset; }

absl::StatusOr<std::span<const uint8_t>> Region::RayBytes(uint64_t offset, uint64_t count) const {
  if (count > (size_ / sizeof(Ray)) || !WithinRegion(size_, offset, count * sizeof(Ray)))
    return absl::OutOfRangeError(absl::StrCat("shm: ", count, " rays at byte ", offset, " do not lie within region ", id_, " of ",
                                              size_, " bytes"));
  return std::span<const uint8_t>(base_ + offset, count * sizeof(Ray));
}

absl::Status Region::WriteAnswers(uint64_t offset, const std::string& bits) const {
  if (!WithinRegion(size_, offset, bits.size()))
    return absl::OutOfRangeError(absl::StrCat("shm: ", bits.size(), " answer bytes at byte ", offset, " do not lie within region ", id_,
                                              " of ", size_, " bytes"));
  std::memcpy(base_ + offset, bits.data(), bits.size());
  return absl::OkStatus();
}

bool IsLocalPeer(const std::string& peer) {
  if (absl::StartsWith(peer, "unix:") || absl::StartsWith(peer, "unix-abstract:")) return true;
  if (absl::StartsWith(peer, "ipv4:127.")) return true;
  // gRPC writes an IPv6 peer's brackets percent-encoded ("ipv6:%5B::1%5D:5000").
  for (const char* p : {"ipv6:[::1]:", "ipv6:%5B::1%5D:", "ipv6:[::ffff:127.", "ipv6:%5B::ffff:127."})
    if (absl::StartsWith(peer, p)) return true;
  return false;
}

uint64_t ProcessStartTime(pid_t pid) {
  if (pid <= 0) return 0;
  std::ifstream in(absl::StrCat("/proc/", pid, "/stat"));
  std::string text((std::istreambuf_iterator<char>(in)), {});
  size_t close = text.rfind(')');  // the command name may hold spaces and parentheses
  if (close == std::string::npos) return 0;
  std::istringstream rest(text.substr(close + 2));
  std::string field;
  // Fields from 3 (state) on; the start time is field 22.
  for (int i = 3; i <= 22 && rest >> field; ++i)
    if (i == 22) return std::strtoull(field.c_str(), nullptr, 10);
  return 0;
}

RegionTable::RegionTable(RegionLimits limits) : limits_(limits), reaper_([this] { Reap(); }) {}

RegionTable::~RegionTable() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
  }
  cv_.notify_all();
  reaper_.join();
  Clear();
}

absl::StatusOr<std::shared_ptr<Region>> RegionTable::Register(HandedFd handed, uint64_t size, const std::string& owner) {
  const int fd = handed.fd.get();
  if (size == 0) return absl::InvalidArgumentError("RegisterRegion: size 0");
  if (size > limits_.max_bytes)
    return absl::ResourceExhaustedError(absl::StrCat("RegisterRegion: ", size, " bytes exceeds --shm-max-mib (", limits_.max_bytes >> 20, " MiB)"));
  // The seals first: once it cannot shrink, the size read below holds for the mapping's life.
  int seals = ::fcntl(fd, F_GET_SEALS);
  if (seals < 0)
    return absl::FailedPreconditionError("RegisterRegion: the descriptor passed is not a memfd that takes seals (memfd_create with MFD_ALLOW_SEALING)");
  if (!(seals & F_SEAL_SHRINK))
    return absl::FailedPreconditionError("RegisterRegion: the memfd is not sealed against shrinking (fcntl F_ADD_SEALS F_SEAL_SHRINK)");
#ifndef F_SEAL_FUTURE_WRITE
#define F_SEAL_FUTURE_WRITE 0x0010
#endif
  if (seals & (F_SEAL_WRITE | F_SEAL_FUTURE_WRITE))
    return absl::FailedPreconditionError("RegisterRegion: the memfd is sealed against writes; the server writes the answers into it");
  struct stat st {};
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode))
    return absl::FailedPreconditionError("RegisterRegion: the descriptor passed is not a memfd (not a regular file)");
  if (st.st_uid != ::geteuid())
    return absl::FailedPreconditionError(absl::StrCat("RegisterRegion: the memfd belongs to uid ", st.st_uid, ", not the server's ", ::geteuid()));
  if ((::fcntl(fd, F_GETFL) & O_ACCMODE) != O_RDWR)
    return absl::FailedPreconditionError("RegisterRegion: the memfd was passed open read-only; the server writes the answers into it");
  if (static_cast<uint64_t>(st.st_size) != size)
    return absl::FailedPreconditionError(absl::StrCat("RegisterRegion: size mismatch: the memfd holds ", st.st_size, " bytes, ", size, " were claimed"));
  uint64_t started = ProcessStartTime(handed.pid);
  if (started == 0) return absl::NotFoundError("RegisterRegion: the process that passed the memfd has ended");
  const Region::Object object{st.st_dev, st.st_ino};
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (objects_.count(object))
      return absl::AlreadyExistsError("RegisterRegion: this memory object is registered already (one region per memfd, by one caller)");
    if (regions_.size() >= static_cast<size_t>(limits_.max_regions))
      return absl::ResourceExhaustedError(absl::StrCat("RegisterRegion: too many regions: ", regions_.size(), " mapped, --shm-max-regions ",
                                                       limits_.max_regions));
    if (bytes_ + size > limits_.max_bytes)
      return absl::ResourceExhaustedError(absl::StrCat("RegisterRegion: ", bytes_, " bytes mapped and ", size, " more exceeds --shm-max-mib (",
                                                       limits_.max_bytes >> 20, " MiB)"));
    bytes_ += size;              // reserved; given back below when mapping fails
    objects_[object] = "";       // claimed; named below
  }
  void* base = ::mmap(nullptr, size, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
  if (base == MAP_FAILED) {
    int e = errno;
    std::lock_guard<std::mutex> lock(mu_);
    bytes_ -= size;
    objects_.erase(object);
    return absl::FailedPreconditionError(absl::StrCat("RegisterRegion: cannot map the memfd: ", std::strerror(e)));
  }
  auto region = std::make_shared<Region>(NewRegionId(), owner, handed.pid, started, object, static_cast<uint8_t*>(base), size);
  std::lock_guard<std::mutex> lock(mu_);
  regions_[region->id()] = region;
  objects_[object] = region->id();
  return region;
}

void RegionTable::Unregister(const std::string& id) {
  std::shared_ptr<Region> gone;  // unmapped outside the lock
  std::lock_guard<std::mutex> lock(mu_);
  auto it = regions_.find(id);
  if (it == regions_.end()) return;
  gone = std::move(it->second);
  bytes_ -= gone->size();
  objects_.erase(gone->object());
  regions_.erase(it);
}

absl::StatusOr<std::shared_ptr<Region>> RegionTable::Find(const std::string& id, const std::string& owner) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = regions_.find(id);
  if (it == regions_.end())
    return absl::NotFoundError(absl::StrCat("shm: no region '", id.substr(0, 64), "' (unregistered, or never registered)"));
  if (it->second->owner() != owner) return absl::PermissionDeniedError(absl::StrCat("shm: region ", id, " was registered by another caller"));
  return it->second;
}

void RegionTable::Clear() {
  std::map<std::string, std::shared_ptr<Region>> gone;
  std::lock_guard<std::mutex> lock(mu_);
  gone.swap(regions_);
  objects_.clear();
  bytes_ = 0;
}

uint64_t RegionTable::count() const {
  std::lock_guard<std::mutex> lock(mu_);
  return regions_.size();
}

uint64_t RegionTable::bytes() const {
  std::lock_guard<std::mutex> lock(mu_);
  return bytes_;
}

void RegionTable::SetOnReaped(std::function<void(const std::string& id)> f) {
  std::lock_guard<std::mutex> lock(mu_);
  on_reaped_ = std::move(f);
}

void RegionTable::Reap() {
  std::unique_lock<std::mutex> lock(mu_);
  while (!cv_.wait_for(lock, std::chrono::seconds(1), [this] { return stopping_; })) {
    std::vector<std::shared_ptr<Region>> check;
    for (const auto& [id, r] : regions_) check.push_back(r);
    lock.unlock();
    std::vector<std::string> dead;
    for (const auto& r : check)
      if (ProcessStartTime(r->pid()) != r->start_time()) dead.push_back(r->id());
    check.clear();
    for (const std::string& id : dead) Unregister(id);
    lock.lock();
    std::function<void(const std::string&)> reaped = on_reaped_;
    lock.unlock();
    if (reaped)
      for (const std::string& id : dead) reaped(id);
    lock.lock();
  }
}

}  // namespace srdh::service
