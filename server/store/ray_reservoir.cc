#include "store/ray_reservoir.h"

#include <sys/stat.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <filesystem>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"
#include "store/posix_file.h"

namespace srdh::service {
namespace fs = std::filesystem;

namespace {
/// Algorithm R over `rays` into `set`, `seen` rays offered before: the rays that entered it.
uint64_t Sample(std::span<const Ray> rays, uint64_t cap, std::vector<Ray>& set, uint64_t& seen, std::mt19937_64& rng) {
  uint64_t entered = 0;
  for (const Ray& r : rays) {
    ++seen;
    if (set.size() < cap) {
      set.push_back(r);
      ++entered;
    } else {
      uint64_t j = std::uniform_int_distribution<uint64_t>(0, seen - 1)(rng);
      if (j < cap) set[j] = r;
      entered += j < cap;
    }
  }
  return entered;
}

/// The count of rays a part's replica was sent (its .seen file); the part's size when the
/// file is missing or unreadable.
uint64_t SeenOf(const std::string& path, uint64_t size) {
  absl::StatusOr<std::vector<uint8_t>> text = ReadFileBytes(path);
  if (!text.ok()) return size;
  std::string digits(text->begin(), text->end());
  char* end = nullptr;
  uint64_t n = std::strtoull(digits.c_str(), &end, 10);
  if (end == digits.c_str() || (*end != '\0' && *end != '\n')) return size;
  return std::max<uint64_t>(n, size);
}

/// Other replicas' parts in rays/: replica names, sorted.
std::vector<std::string> OtherParts(const ScenePaths& scene, const std::string& self) {
  std::vector<std::string> out;
  std::error_code ec;
  for (const auto& f : fs::directory_iterator(scene.RayParts(), ec)) {
    std::string name = f.path().filename().string();
    if (name.size() <= 5 || name.substr(name.size() - 5) != ".rays") continue;
    std::string replica = name.substr(0, name.size() - 5);
    if (replica == self || !ValidReplicaName(replica)) continue;
    out.push_back(replica);
  }
  std::sort(out.begin(), out.end());
  return out;
}
}  // namespace

absl::Status RayReservoir::Gone() const {
  return absl::NotFoundError(absl::StrCat("scene '", id_, "' not found (it was deleted)"));
}

absl::StatusOr<uint64_t> RayReservoir::Add(std::span<const Ray> rays, uint64_t cap) {
  uint64_t size, entered;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (deleted_) return Gone();
    dirty_ |= !rays.empty();
    entered = Sample(rays, cap, set_, seen_, rng_);
    // A durable write in progress replaces the set when it is done: what is sampled
    // meanwhile is kept aside (at most a set's worth) and sampled in again after it.
    if (durable_writes_ > 0)
      for (size_t i = 0; i < rays.size() && traffic_during_write_.size() < cap; ++i) traffic_during_write_.push_back(rays[i]);
    size = set_.size();
  }
  // Traffic counts as it enters the set: once the set is full, fewer and fewer of a sampled
  // ray stream's rays do (cap / seen), so a steady stream rebuilds at longer and longer
  // intervals instead of every quarter set.
  since_build_ += entered;
  return size;
}

absl::StatusOr<uint64_t> RayReservoir::AddDurably(std::span<const Ray> rays, uint64_t cap) {
  std::lock_guard<std::mutex> persist(persist_mu_);
  std::vector<Ray> set;
  uint64_t seen;
  std::mt19937_64 rng;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (deleted_) return Gone();
    set = set_, seen = seen_, rng = rng_;
    ++durable_writes_;
  }
  Sample(rays, cap, set, seen, rng);
  // Written outside mu_ (queries that sample traffic never wait for the disk); persist_mu_
  // keeps writers in order, and deleted_ is checked again before the swap.
  absl::Status written = WritePart(set, seen);
  std::lock_guard<std::mutex> lock(mu_);
  --durable_writes_;
  std::vector<Ray> traffic;
  traffic.swap(traffic_during_write_);
  if (!written.ok()) return written;
  if (deleted_) return Gone();
  // The durable set replaces the one in memory; traffic sampled while it was written is
  // sampled into it again (kept in memory, written with the next write or at eviction).
  uint64_t traffic_seen = std::min<uint64_t>(seen_, traffic.size());
  set_ = std::move(set);
  seen_ = std::max(seen_ - traffic_seen, seen);
  rng_ = rng;
  if (!traffic.empty()) {
    Sample(traffic, cap, set_, seen_, rng_);
    dirty_ = true;
  }
  size_t size = set_.size();
  since_build_ += rays.size();
  return size;
}

void RayReservoir::MarkDeleted() {
  std::lock_guard<std::mutex> persist(persist_mu_);
  std::lock_guard<std::mutex> lock(mu_);
  deleted_ = true;
}

bool RayReservoir::Deleted() const {
  std::lock_guard<std::mutex> lock(mu_);
  return deleted_;
}

absl::Status RayReservoir::Persist() {
  std::lock_guard<std::mutex> persist(persist_mu_);
  std::vector<Ray> copy;
  uint64_t seen;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (deleted_) return Gone();
    if (!dirty_) return absl::OkStatus();
    copy = set_;
    seen = seen_;
    dirty_ = false;
  }
  absl::Status s = WritePart(copy, seen);
  if (!s.ok()) {
    std::lock_guard<std::mutex> lock(mu_);
    dirty_ = true;
  }
  return s;
}

std::vector<Ray> RayReservoir::Copy() const {
  std::lock_guard<std::mutex> lock(mu_);
  return set_;
}

uint64_t RayReservoir::LocalSize() const {
  std::lock_guard<std::mutex> lock(mu_);
  return set_.size();
}

uint64_t RayReservoir::Size() const { return std::min(cap_, LocalSize() + other_rays_.load()); }

absl::Status RayReservoir::WritePart(std::span<const Ray> set, uint64_t seen) {
  // rays/ is made here, never the scene's directory: a part written after another replica
  // deleted the scene fails (ENOENT) instead of bringing the directory back.
  if (::mkdir(scene_.RayParts().c_str(), 0700) != 0 && errno != EEXIST) {
    if (errno == ENOENT) return Gone();
    return Errno("ray set directory");
  }
  // A scene deleted (or deleted and stored again) while this replica held it: its part is
  // not written into the directory that now stands under its id.
  if (!same_generation_()) return Gone();
  absl::Status s = WriteRaysFile(scene_.Part(replica_), set);
  if (s.ok()) s = WriteTextAtomically(scene_.PartSeen(replica_), absl::StrCat(seen, "\n"));
  // Deleted under the write (its directory renamed away by this or another replica).
  if (!s.ok() && !fs::exists(scene_.Manifest())) return Gone();
  return s;
}

uint64_t RayReservoir::CountOtherParts() {
  uint64_t n = 0;
  for (const std::string& replica : OtherParts(scene_, replica_)) {
    std::error_code ec;
    uint64_t bytes = fs::file_size(scene_.Part(replica), ec);
    if (!ec) n += bytes / sizeof(Ray);
  }
  other_rays_ = n;
  return n;
}

std::vector<Ray> RayReservoir::Merged(std::vector<std::string>* skipped) {
  struct Part {
    std::vector<Ray> rays;
    uint64_t seen;
  };
  std::vector<Part> parts;
  {
    std::lock_guard<std::mutex> lock(mu_);
    parts.push_back({set_, std::max<uint64_t>(seen_, set_.size())});
  }
  for (const std::string& replica : OtherParts(scene_, replica_)) {
    absl::StatusOr<std::vector<Ray>> rays = ReadRaysFile(scene_.Part(replica));
    if (!rays.ok()) {
      if (skipped) skipped->push_back(absl::StrCat(replica, ": ", rays.status().message()));
      continue;
    }
    uint64_t seen = SeenOf(scene_.PartSeen(replica), rays->size());
    parts.push_back({std::move(*rays), seen});
  }
  uint64_t total = 0, seen_total = 0;
  for (const Part& p : parts) total += p.rays.size(), seen_total += p.seen;
  other_rays_ = total - parts[0].rays.size();
  std::vector<Ray> out;
  out.reserve(std::min(total, cap_));
  if (total <= cap_) {
    for (const Part& p : parts) out.insert(out.end(), p.rays.begin(), p.rays.end());
    return out;
  }
  // Each part's share of the cap follows the rays its replica was sent; within a part, a
  // uniform subset (a partial Fisher-Yates shuffle, seeded for a repeatable rebuild).
  std::mt19937_64 rng(0x5eedULL ^ seen_total);
  uint64_t left = cap_;
  for (size_t i = 0; i < parts.size(); ++i) {
    Part& p = parts[i];
    uint64_t take = i + 1 == parts.size() ? left : std::min<uint64_t>(left, std::llround(double(cap_) * double(p.seen) / double(seen_total)));
    take = std::min<uint64_t>(take, p.rays.size());
    for (uint64_t k = 0; k < take; ++k) {
      uint64_t j = k + std::uniform_int_distribution<uint64_t>(0, p.rays.size() - 1 - k)(rng);
      std::swap(p.rays[k], p.rays[j]);
      out.push_back(p.rays[k]);
    }
    left -= take;
  }
  return out;
}

absl::Status RayReservoir::Load() {
  std::string path = scene_.Part(replica_);
  CountOtherParts();
  if (!fs::exists(path)) return absl::OkStatus();
  absl::StatusOr<std::vector<Ray>> rays = ReadRaysFile(path);
  if (!rays.ok()) return rays.status();
  uint64_t seen = SeenOf(scene_.PartSeen(replica_), rays->size());
  std::lock_guard<std::mutex> lock(mu_);
  set_ = std::move(*rays);
  seen_ = seen;
  since_build_ = set_.size();
  return absl::OkStatus();
}

}  // namespace srdh::service
