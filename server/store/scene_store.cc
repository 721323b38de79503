#include "store/scene_store.h"

#include <dirent.h>
#include <malloc.h>
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <chrono>
#include <cstring>
#include <filesystem>
#include <random>
#include <set>
#include <utility>
#include <nlohmann/json.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/tree_file.h"
#include "core/rays/ray_io.h"
#include "core/scene/loaders.h"
#include "core/scene/frame.h"
#include "core/util/hash.h"
#include "core/util/scene_id.h"
#include "core/util/sha256.h"
#include "core/util/timer.h"
#include "engine/query_engine.h"
#include "store/store_lease.h"

namespace srdh::service {
namespace fs = std::filesystem;
using nlohmann::json;

namespace {

constexpr const char* kManifest = "manifest.json";
constexpr const char* kRaySet = "rayset.rays";  // one server's ray set, before replicas
constexpr const char* kRayParts = "rays";        // rays/<replica>.rays and .seen: each replica's part
constexpr const char* kRawPositions = "positions.f32";
constexpr const char* kRawIndices = "indices.u32";

/// A failed system call: RESOURCE_EXHAUSTED when the disk is full, INTERNAL otherwise; the
/// message names what failed as the client knows it, never a server path.
absl::Status Errno(const std::string& what) {
  int e = errno;
  std::string msg = absl::StrCat(what, ": ", std::strerror(e));
  if (e == ENOSPC || e == EDQUOT) return absl::ResourceExhaustedError(absl::StrCat(msg, " (the server's data directory is full)"));
  return absl::InternalError(msg);
}

/// fsync on a directory, so that a rename inside it is durable.
void SyncDir(const std::string& dir) {
  int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd >= 0) ::fsync(fd), ::close(fd);
}

/// A relative path that stays inside the upload: no absolute paths, no "..", no empties.
bool SafeRelativePath(const std::string& p) {
  if (p.empty() || p.size() > 512 || p[0] == '/' || p.find('\0') != std::string::npos || p.find('\\') != std::string::npos) return false;
  for (const auto& part : fs::path(p)) {
    std::string s = part.string();
    if (s.empty() || s == ".." || s == ".") return false;
  }
  return true;
}

/// The content id (core/util/scene_id.h): the SHA-256 of the canonical manifest of sorted
/// paths with each file's own SHA-256 and size, so that it does not depend on the order in
/// which the files were sent. `legacy`, if given, receives the id that versions before the
/// canonical manifest made (one hash over path, size and bytes in header order), which a
/// data directory written by them still holds.
absl::StatusOr<std::string> HashFiles(const std::string& root, const std::vector<StoredFile>& files, const std::string& main_file,
                                      std::string* legacy = nullptr) {
  Sha256 old_scheme;
  std::vector<FileDigest> digests;
  std::vector<char> buf(1 << 20);
  for (const StoredFile& f : files) {
    if (legacy) {  // only a stored scene's load asks for the old id
      std::string head = absl::StrCat(f.path, std::string(1, '\0'), f.size, std::string(1, '\0'));
      old_scheme.Update(head.data(), head.size());
    }
    int fd = OpenRegularFile((fs::path(root) / f.path).string());
    if (fd < 0) return absl::DataLossError(absl::StrCat(f.path, errno == EINVAL ? ": not a regular file" : ": missing"));
    Sha256 one;
    uint64_t total = 0;
    for (;;) {
      ssize_t n = ::read(fd, buf.data(), buf.size());
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) break;
      one.Update(buf.data(), static_cast<size_t>(n));
      if (legacy) old_scheme.Update(buf.data(), static_cast<size_t>(n));
      total += static_cast<uint64_t>(n);
    }
    ::close(fd);
    if (total != f.size) return absl::DataLossError(absl::StrCat(f.path, ": ", total, " bytes, expected ", f.size));
    digests.push_back({f.path, one.HexDigest(), f.size});
  }
  if (legacy) *legacy = old_scheme.HexDigest();
  return SceneIdOf(main_file, digests);
}

/// An upload's warnings as a client sees them: each once, in first-seen order, with the
/// server's own directories cut so that a file is named as the client sent it.
std::vector<std::string> CleanWarnings(const Scene& scene, const std::string& root) {
  std::vector<std::string> out;
  std::vector<std::string> in = scene.warnings;
  if (scene.warnings_dropped > 0) in.push_back(absl::StrCat(scene.warnings_dropped, " more warnings not kept (the first ", Scene::kMaxWarnings, " distinct ones are)"));
  for (std::string w : in) {
    for (size_t at; (at = w.find(root + "/")) != std::string::npos;) w.erase(at, root.size() + 1);
    for (size_t at; (at = w.find(root)) != std::string::npos;) w.replace(at, root.size(), "<upload>");
    if (std::find(out.begin(), out.end(), w) == out.end()) out.push_back(std::move(w));
  }
  return out;
}

/// The closed set of an upload's files, for the loaders.
UploadFileSource SourceOf(const std::string& root, const std::vector<StoredFile>& files) {
  std::map<std::string, uint64_t> set;
  for (const StoredFile& f : files) set[f.path] = f.size;
  return UploadFileSource(root, std::move(set));
}

absl::StatusOr<Scene> LoadRaw(const std::string& dir) {
  auto pos = ReadFileBytes((fs::path(dir) / kRawPositions).string());
  auto idx = ReadFileBytes((fs::path(dir) / kRawIndices).string());
  if (!pos.ok()) return pos.status();
  if (!idx.ok()) return idx.status();
  if (pos->size() % 12 != 0) return absl::InvalidArgumentError(absl::StrCat("positions: ", pos->size(), " bytes is not a whole number of float32 xyz"));
  if (idx->size() % 12 != 0) return absl::InvalidArgumentError(absl::StrCat("indices: ", idx->size(), " bytes is not a whole number of uint32 triangles"));
  Scene s;
  s.source = "raw triangles";
  s.positions.resize(pos->size() / 12);
  s.indices.resize(idx->size() / 4);
  if (!pos->empty()) std::memcpy(s.positions.data(), pos->data(), pos->size());
  if (!idx->empty()) std::memcpy(s.indices.data(), idx->data(), idx->size());
  if (absl::Status st = s.Validate(); !st.ok()) return st;
  return s;
}

}  // namespace

bool ValidReplicaName(const std::string& name) {
  if (name.empty() || name.size() > 64 || name[0] == '.') return false;
  for (char c : name)
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '_' || c == '-')) return false;
  return true;
}

FileStamp StampOf(const std::string& path) {
  struct stat st;
  if (::stat(path.c_str(), &st) != 0) return {};
  return {int64_t{st.st_mtim.tv_sec} * 1'000'000'000 + st.st_mtim.tv_nsec, static_cast<uint64_t>(st.st_size), static_cast<uint64_t>(st.st_ino),
          static_cast<uint64_t>(st.st_dev)};
}

namespace {
/// A directory name that can be a scene id: 64 lowercase hex digits. Anything else never
/// reaches the file system (an id from a client is a path component).
bool IsSceneIdName(const std::string& id) {
  if (id.size() != 64) return false;
  for (char c : id)
    if (!((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'))) return false;
  return true;
}
}  // namespace

absl::StatusOr<Manifest> ParseManifest(const std::string& text, const std::string& id) {
  json m = json::parse(text, nullptr, false);
  // Every field is checked for its type: a manifest such as {"id":5,"files":[]} is skipped
  // with a message, never an uncaught exception at start-up.
  auto is_string = [&](const char* k) { return m.contains(k) && m[k].is_string(); };
  if (m.is_discarded() || !m.is_object() || !is_string("id") || !m.contains("files") || !m["files"].is_array() ||
      (m.contains("name") && !m["name"].is_string()) || (m.contains("main_file") && !m["main_file"].is_string()) ||
      (m.contains("precision") && !(m["precision"] == "fast" || m["precision"] == "robust")))
    return absl::DataLossError("manifest unreadable or malformed");
  if (m["id"].get<std::string>() != id) return absl::DataLossError("manifest names another scene id");
  Manifest out;
  out.name = m.value("name", "");
  out.main_file = m.value("main_file", "");
  if (m.contains("precision")) out.precision = m["precision"] == "robust" ? Precision::kRobust : Precision::kFast;
  if (m.contains("generation")) {
    if (!m["generation"].is_string() || m["generation"].get<std::string>().size() > 64) return absl::DataLossError("manifest: a malformed generation");
    out.generation = m["generation"].get<std::string>();
  }
  if (m.contains("first_version")) {
    if (!m["first_version"].is_number_unsigned() || m["first_version"].get<uint64_t>() == 0 || m["first_version"].get<uint64_t>() > (uint64_t{1} << 62))
      return absl::DataLossError("manifest: a malformed first_version");
    out.first_version = m["first_version"].get<uint64_t>();
  }
  for (const auto& f : m["files"]) {
    if (!f.is_object() || !f.contains("path") || !f["path"].is_string() || !f.contains("size") || !f["size"].is_number_unsigned() ||
        !SafeRelativePath(f["path"].get<std::string>()))
      return absl::DataLossError("manifest: a malformed file entry");
    out.files.push_back({f["path"].get<std::string>(), f["size"].get<uint64_t>()});
  }
  if (!out.main_file.empty() && !SafeRelativePath(out.main_file)) return absl::DataLossError("manifest: a malformed main_file");
  return out;
}

namespace {
/// A stored scene's manifest.json, read and parsed; `stamp`, if given, receives the file's
/// stamp (the poll re-reads it when that changes).
absl::StatusOr<Manifest> ReadManifest(const std::string& dir, const std::string& id, FileStamp* stamp = nullptr) {
  std::string path = (fs::path(dir) / kManifest).string();
  if (stamp) *stamp = StampOf(path);
  auto text = ReadFileBytes(path);
  if (!text.ok()) return absl::DataLossError("no manifest (an upload that never finished)");
  return ParseManifest(std::string(text->begin(), text->end()), id);
}
}  // namespace

// --- SceneEntry ---------------------------------------------------------------------------

bool SceneEntry::SameGeneration() const {
  absl::StatusOr<Manifest> m = ReadManifest(dir_, id_);
  // A manifest that cannot be read now (damaged, being repaired) is not another generation.
  if (!m.ok()) return fs::exists(fs::path(dir_) / kManifest);
  return m->generation == generation;
}

void SceneEntry::Publish(std::shared_ptr<const SceneSnapshot> s) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    history_.push_back(s->stats);
    if (history_.size() > kStatsVersionsKept) history_.erase(history_.begin(), history_.end() - kStatsVersionsKept);
  }
  std::shared_ptr<const SceneSnapshot> old;
  {
    std::lock_guard<std::mutex> lock(snapshot_mu_);
    old = std::exchange(snapshot_, std::move(s));
  }  // the old snapshot, if this was its last holder, is freed outside the lock
}

bool SceneEntry::PublishIfNewer(std::shared_ptr<const SceneSnapshot> s) {
  std::lock_guard<std::mutex> one(publish_mu_);
  if (std::shared_ptr<const SceneSnapshot> now = Snapshot(); now && now->version >= s->version) return false;
  Publish(std::move(s));
  return true;
}

std::vector<std::shared_ptr<VersionStats>> SceneEntry::History() const {
  std::lock_guard<std::mutex> lock(mu_);
  return history_;
}

namespace {
/// Algorithm R over `rays` into `set`, `seen` rays offered before.
void Sample(std::span<const Ray> rays, uint64_t cap, std::vector<Ray>& set, uint64_t& seen, std::mt19937_64& rng) {
  for (const Ray& r : rays) {
    ++seen;
    if (set.size() < cap) {
      set.push_back(r);
    } else {
      uint64_t j = std::uniform_int_distribution<uint64_t>(0, seen - 1)(rng);
      if (j < cap) set[j] = r;
    }
  }
}

absl::Status Gone(const std::string& id) {
  return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (it was deleted)"));
}
}  // namespace

absl::StatusOr<uint64_t> SceneEntry::AddRays(std::span<const Ray> rays, uint64_t cap) {
  uint64_t size;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (deleted_) return Gone(id_);
    dirty_ |= !rays.empty();
    Sample(rays, cap, ray_set_, rays_seen_, rng_);
    // A durable write in progress replaces the set when it is done: what is sampled
    // meanwhile is kept aside (at most a set's worth) and sampled in again after it.
    if (durable_writes_ > 0)
      for (size_t i = 0; i < rays.size() && traffic_during_write_.size() < cap; ++i) traffic_during_write_.push_back(rays[i]);
    size = ray_set_.size();
  }
  rays_since_build_ += rays.size();
  return size;
}

absl::StatusOr<uint64_t> SceneEntry::AddRaysDurably(std::span<const Ray> rays, uint64_t cap) {
  std::lock_guard<std::mutex> persist(persist_mu_);
  std::vector<Ray> set;
  uint64_t seen;
  std::mt19937_64 rng;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (deleted_) return Gone(id_);
    set = ray_set_, seen = rays_seen_, rng = rng_;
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
  if (deleted_) return Gone(id_);
  // The durable set replaces the one in memory; traffic sampled while it was written is
  // sampled into it again (kept in memory, written with the next write or at eviction).
  uint64_t traffic_seen = std::min<uint64_t>(rays_seen_, traffic.size());
  ray_set_ = std::move(set);
  rays_seen_ = std::max(rays_seen_ - traffic_seen, seen);
  rng_ = rng;
  if (!traffic.empty()) {
    Sample(traffic, cap, ray_set_, rays_seen_, rng_);
    dirty_ = true;
  }
  size_t size = ray_set_.size();
  rays_since_build_ += rays.size();
  return size;
}

void SceneEntry::MarkDeleted() {
  std::lock_guard<std::mutex> persist(persist_mu_);
  std::lock_guard<std::mutex> lock(mu_);
  deleted_ = true;
}

bool SceneEntry::Deleted() const {
  std::lock_guard<std::mutex> lock(mu_);
  return deleted_;
}

absl::Status SceneEntry::PersistRaySet() {
  std::lock_guard<std::mutex> persist(persist_mu_);
  std::vector<Ray> copy;
  uint64_t seen;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (deleted_) return Gone(id_);
    if (!dirty_) return absl::OkStatus();
    copy = ray_set_;
    seen = rays_seen_;
    dirty_ = false;
  }
  absl::Status s = WritePart(copy, seen);
  if (!s.ok()) {
    std::lock_guard<std::mutex> lock(mu_);
    dirty_ = true;
  }
  return s;
}

std::vector<Ray> SceneEntry::RaySetCopy() const {
  std::lock_guard<std::mutex> lock(mu_);
  return ray_set_;
}

uint64_t SceneEntry::LocalRaySetSize() const {
  std::lock_guard<std::mutex> lock(mu_);
  return ray_set_.size();
}

uint64_t SceneEntry::RaySetSize() const { return std::min(ray_cap_, LocalRaySetSize() + other_rays_.load()); }

std::string SceneEntry::PartPath(const std::string& replica, const char* ext) const {
  return (fs::path(dir_) / kRayParts / (replica + ext)).string();
}

namespace {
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

/// Other replicas' parts in rays/: (replica name, path).
std::vector<std::pair<std::string, std::string>> OtherParts(const std::string& dir, const std::string& self) {
  std::vector<std::pair<std::string, std::string>> out;
  std::error_code ec;
  for (const auto& f : fs::directory_iterator(fs::path(dir) / kRayParts, ec)) {
    std::string name = f.path().filename().string();
    if (name.size() <= 5 || name.substr(name.size() - 5) != ".rays") continue;
    std::string replica = name.substr(0, name.size() - 5);
    if (replica == self || !ValidReplicaName(replica)) continue;
    out.emplace_back(replica, f.path().string());
  }
  std::sort(out.begin(), out.end());
  return out;
}
}  // namespace

absl::Status SceneEntry::WritePart(std::span<const Ray> set, uint64_t seen) {
  // rays/ is made here, never the scene's directory: a part written after another replica
  // deleted the scene fails (ENOENT) instead of bringing the directory back.
  if (::mkdir((fs::path(dir_) / kRayParts).c_str(), 0700) != 0 && errno != EEXIST) {
    if (errno == ENOENT) return Gone(id_);
    return Errno("ray set directory");
  }
  // A scene deleted (or deleted and stored again) while this replica held it: its part is
  // not written into the directory that now stands under its id.
  if (!SameGeneration()) return Gone(id_);
  absl::Status s = WriteRaysFile(PartPath(replica_, ".rays"), set);
  if (s.ok()) {
    std::string n = absl::StrCat(seen, "\n");
    s = WriteFileAtomically(PartPath(replica_, ".seen"), {reinterpret_cast<const uint8_t*>(n.data()), n.size()});
  }
  // Deleted under the write (its directory renamed away by this or another replica).
  if (!s.ok() && !fs::exists(fs::path(dir_) / kManifest)) return Gone(id_);
  return s;
}

uint64_t SceneEntry::CountOtherParts() {
  uint64_t n = 0;
  for (const auto& [replica, path] : OtherParts(dir_, replica_)) {
    std::error_code ec;
    uint64_t bytes = fs::file_size(path, ec);
    if (!ec) n += bytes / sizeof(Ray);
  }
  other_rays_ = n;
  return n;
}

std::vector<Ray> SceneEntry::MergedRaySet(std::vector<std::string>* skipped) {
  struct Part {
    std::vector<Ray> rays;
    uint64_t seen;
  };
  std::vector<Part> parts;
  {
    std::lock_guard<std::mutex> lock(mu_);
    parts.push_back({ray_set_, std::max<uint64_t>(rays_seen_, ray_set_.size())});
  }
  for (const auto& [replica, path] : OtherParts(dir_, replica_)) {
    absl::StatusOr<std::vector<Ray>> rays = ReadRaysFile(path);
    if (!rays.ok()) {
      if (skipped) skipped->push_back(absl::StrCat(replica, ": ", rays.status().message()));
      continue;
    }
    uint64_t seen = SeenOf(PartPath(replica, ".seen"), rays->size());
    parts.push_back({std::move(*rays), seen});
  }
  uint64_t total = 0, seen_total = 0;
  for (const Part& p : parts) total += p.rays.size(), seen_total += p.seen;
  other_rays_ = total - parts[0].rays.size();
  std::vector<Ray> out;
  out.reserve(std::min(total, ray_cap_));
  if (total <= ray_cap_) {
    for (const Part& p : parts) out.insert(out.end(), p.rays.begin(), p.rays.end());
    return out;
  }
  // Each part's share of the cap follows the rays its replica was sent; within a part, a
  // uniform subset (a partial Fisher-Yates shuffle, seeded for a repeatable rebuild).
  std::mt19937_64 rng(0x5eedULL ^ seen_total);
  uint64_t left = ray_cap_;
  for (size_t i = 0; i < parts.size(); ++i) {
    Part& p = parts[i];
    uint64_t take = i + 1 == parts.size() ? left : std::min<uint64_t>(left, std::llround(double(ray_cap_) * double(p.seen) / double(seen_total)));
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

absl::Status SceneEntry::LoadRaySet() {
  std::string path = PartPath(replica_, ".rays");
  // A data directory from before replicas holds one rayset.rays: the first replica to load
  // the scene adopts it as its part (a rename: only one can).
  std::string legacy = (fs::path(dir_) / kRaySet).string();
  if (!fs::exists(path) && fs::exists(legacy)) {
    if ((::mkdir((fs::path(dir_) / kRayParts).c_str(), 0700) == 0 || errno == EEXIST) && ::rename(legacy.c_str(), path.c_str()) == 0)
      SyncDir((fs::path(dir_) / kRayParts).string());
  }
  CountOtherParts();
  if (!fs::exists(path)) return absl::OkStatus();
  absl::StatusOr<std::vector<Ray>> rays = ReadRaysFile(path);
  if (!rays.ok()) return rays.status();
  uint64_t seen = SeenOf(PartPath(replica_, ".seen"), rays->size());
  std::lock_guard<std::mutex> lock(mu_);
  ray_set_ = std::move(*rays);
  rays_seen_ = seen;
  rays_since_build_ = ray_set_.size();
  return absl::OkStatus();
}

void SceneEntry::AddRebuildRecord(RebuildRecord r) {
  std::lock_guard<std::mutex> lock(mu_);
  rebuilds_.push_back(std::move(r));
  if (rebuilds_.size() > 64) rebuilds_.erase(rebuilds_.begin());
}

std::vector<RebuildRecord> SceneEntry::Rebuilds() const {
  std::lock_guard<std::mutex> lock(mu_);
  return rebuilds_;
}

// --- PendingUpload ------------------------------------------------------------------------

PendingUpload::~PendingUpload() {
  if (fd_ >= 0) ::close(fd_);
  std::error_code ec;
  if (!root_.empty()) fs::remove_all(root_, ec);  // the whole upload-N directory, not only files/
}

absl::Status PendingUpload::Begin(const std::string& main_file, std::vector<StoredFile> files, const std::string& name) {
  if (begun_) return absl::InvalidArgumentError("header: sent twice");
  begun_ = true;
  name_ = name;
  main_file_ = main_file;
  if (files.empty()) return absl::InvalidArgumentError("header.files: empty (and no raw positions)");
  if (files.size() > kMaxUploadFiles)
    return absl::InvalidArgumentError(absl::StrCat("header.files: ", files.size(), " files; an upload holds at most ", kMaxUploadFiles));
  uint64_t total = 0;
  bool has_main = false;
  std::set<std::string> seen;
  for (size_t i = 0; i < files.size(); ++i) {
    if (!SafeRelativePath(files[i].path))
      return absl::InvalidArgumentError(absl::StrCat("header.files[", i, "].path: '", files[i].path.substr(0, 200), "' must be relative, without '..'"));
    if (!seen.insert(files[i].path).second)
      return absl::InvalidArgumentError(absl::StrCat("header.files[", i, "].path: '", files[i].path, "' twice"));
    // Checked: sizes of 2^63 + 2^63 must not wrap to 0 and slip under the limit.
    if (!CheckedAdd(total, files[i].size, &total) || total > limits_.max_scene_bytes)
      return absl::ResourceExhaustedError(absl::StrCat("scene size limit: the header declares more than ", limits_.max_scene_bytes,
                                                       " bytes (--max-scene-mib ", limits_.max_scene_bytes >> 20, ") by file ", i));
    has_main |= files[i].path == main_file;
  }
  if (!has_main) return absl::InvalidArgumentError(absl::StrCat("header.main_file: '", main_file.substr(0, 200), "' is not among header.files"));
  if (!IsSceneFileName(main_file))
    return absl::InvalidArgumentError(absl::StrCat("header.main_file: '", main_file.substr(0, 200), "' is not a .gltf, .glb or .obj file"));
  files_ = std::move(files);
  return absl::OkStatus();
}

absl::Status PendingUpload::BeginRaw(std::string positions, std::string indices, const std::string& name) {
  if (begun_) return absl::InvalidArgumentError("header: sent twice");
  begun_ = raw_ = true;
  name_ = name;
  if (positions.size() + indices.size() > limits_.max_scene_bytes)
    return absl::ResourceExhaustedError(absl::StrCat("scene size limit: ", positions.size() + indices.size(), " bytes exceeds --max-scene-mib ", limits_.max_scene_bytes >> 20));
  files_ = {{kRawPositions, positions.size()}, {kRawIndices, indices.size()}};
  for (int i = 0; i < 2; ++i) {
    const std::string& data = i == 0 ? positions : indices;
    absl::Status s = WriteFileAtomically((fs::path(staging_) / files_[i].path).string(),
                                         {reinterpret_cast<const uint8_t*>(data.data()), data.size()});
    if (!s.ok()) return s;
  }
  current_ = files_.size();
  return absl::OkStatus();
}

absl::Status PendingUpload::CloseCurrent() {
  if (fd_ < 0) return absl::OkStatus();
  if (::fsync(fd_) != 0) return Errno(absl::StrCat("file '", files_[current_].path, "': fsync failed"));
  ::close(fd_);
  fd_ = -1;
  if (written_ != files_[current_].size)
    return absl::InvalidArgumentError(absl::StrCat("file '", files_[current_].path, "': ", written_, " bytes sent, header said ", files_[current_].size));
  ++current_;
  written_ = 0;
  return absl::OkStatus();
}

void PendingUpload::SkipEmptyFiles() {
  while (fd_ < 0 && current_ < files_.size() && files_[current_].size == 0) {
    fs::path p = fs::path(staging_) / files_[current_].path;
    std::error_code ec;
    fs::create_directories(p.parent_path(), ec);
    WriteFileAtomically(p.string(), {}).IgnoreError();  // a missing file fails the hash check
    ++current_;
  }
}

absl::Status PendingUpload::Append(const std::string& path, const std::string& data) {
  if (!begun_) return absl::InvalidArgumentError("the first chunk must be the header");
  if (raw_) return absl::InvalidArgumentError("a raw-triangle upload takes no file data");
  while (current_ < files_.size() && files_[current_].path != path) {
    if (fd_ >= 0) {
      if (absl::Status s = CloseCurrent(); !s.ok()) return s;
    } else if (files_[current_].size == 0) {
      SkipEmptyFiles();
    } else {
      return absl::InvalidArgumentError(absl::StrCat("data for '", path, "' but '", files_[current_].path, "' comes first"));
    }
  }
  if (current_ >= files_.size()) return absl::InvalidArgumentError(absl::StrCat("data for '", path, "', which is not (or no longer) expected"));
  if (fd_ < 0) {
    fs::path p = fs::path(staging_) / path;
    std::error_code ec;
    fs::create_directories(p.parent_path(), ec);
    fd_ = ::open(p.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_NOFOLLOW | O_CLOEXEC, 0600);
    if (fd_ < 0) return Errno(absl::StrCat("file '", path, "': cannot create"));
  }
  if (written_ + data.size() > files_[current_].size)
    return absl::InvalidArgumentError(absl::StrCat("file '", path, "': more bytes than the header's ", files_[current_].size));
  size_t done = 0;
  while (done < data.size()) {
    ssize_t w = ::write(fd_, data.data() + done, data.size() - done);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) return Errno(absl::StrCat("file '", path, "': write failed"));
    done += static_cast<size_t>(w);
  }
  written_ += data.size();
  return absl::OkStatus();
}

// --- SceneStore ---------------------------------------------------------------------------

absl::Status StoreTree(const SceneEntry& entry, const SceneSnapshot& snap) {
  if (!snap.srdh) return absl::OkStatus();
  return WriteTreeFile((fs::path(entry.dir()) / kTreeFile).string(), *snap.srdh, snap.version, snap.sah_kernel, entry.id());
}

uint64_t SceneStore::MemoryInUse() const {
  std::lock_guard<std::mutex> lock(mu_);
  uint64_t total = 0;
  for (const auto& [id, e] : scenes_) total += SnapshotBytes(*e->Snapshot()) + e->LocalRaySetSize() * sizeof(Ray);
  return total;
}

uint64_t SceneStore::Reserved() const {
  std::lock_guard<std::mutex> lock(mu_);
  return reserved_;
}

LoadCancel SceneStore::CancelOf(const LoadCancel& cancelled) const {
  return [this, cancelled] { return stopping_.load() || (cancelled && cancelled()); };
}

LoadLimits SceneStore::LoadLimitsFor(uint64_t reserved, const LoadCancel& cancelled) const {
  LoadLimits l;
  l.max_load_bytes = reserved;
  l.max_triangles = limits_.max_triangles;
  l.max_node_visits = limits_.max_node_instances;
  l.max_texture_texels = limits_.max_texture_texels;
  l.cancelled = CancelOf(cancelled);
  return l;
}

namespace {
absl::Status LoadCancelled(const std::string& id) {
  std::fprintf(stderr, "srdh-server: scene %s: load cancelled (its call went away or passed its deadline, or the server is stopping)\n",
               id.substr(0, 100).c_str());
  return absl::CancelledError(absl::StrCat("the load of scene ", id.substr(0, 100),
                                           " stopped: the call was cancelled or its deadline passed, or the server is stopping"));
}
}  // namespace

/// Bytes of the memory budget held for one load while it runs: loads of different scenes
/// run side by side, each bounded by what it holds, so together they stay within the budget.
class SceneStore::Reservation {
 public:
  explicit Reservation(SceneStore& store) : store_(store) {}
  ~Reservation() { Release(); }
  Reservation(const Reservation&) = delete;
  Reservation& operator=(const Reservation&) = delete;
  uint64_t bytes() const { return bytes_; }
  /// Holds `want` bytes (at most the whole budget), never less than it holds already. While
  /// other loads hold what is missing, it gives back what it holds and waits for them (only
  /// loads that hold nothing wait, so no two wait for each other), for at most 30 s; alone,
  /// or after that, it takes what is free even if less. CANCELLED when `cancelled` says so.
  absl::Status Take(uint64_t want, const std::string& id, const LoadCancel& cancelled) {
    want = std::min(want, store_.limits_.memory_budget_bytes);
    auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(30);
    for (;;) {
      uint64_t in_use = store_.MemoryInUse();
      std::unique_lock<std::mutex> lock(store_.mu_);
      uint64_t others = store_.reserved_ - bytes_;
      uint64_t budget = store_.limits_.memory_budget_bytes;
      uint64_t free = budget > in_use + others ? budget - in_use - others : 0;
      if (free >= want || others == 0 || std::chrono::steady_clock::now() >= give_up) {
        uint64_t take = std::max(bytes_, std::min(want, free));
        store_.reserved_ = store_.reserved_ - bytes_ + take;
        bytes_ = take;
        return absl::OkStatus();
      }
      if (bytes_ > 0) {  // give back, then wait holding nothing
        store_.reserved_ -= bytes_;
        bytes_ = 0;
        lock.unlock();
        store_.released_.notify_all();
        continue;
      }
      if (cancelled && cancelled()) return LoadCancelled(id);
      store_.released_.wait_for(lock, std::chrono::milliseconds(100));
    }
  }
  /// Twice what it holds (at least 64 MiB): a loader that needed more than estimated.
  absl::Status Grow(const std::string& id, const LoadCancel& cancelled) {
    return Take(std::max<uint64_t>(64ull << 20, bytes_ > UINT64_MAX / 2 ? UINT64_MAX : 2 * bytes_), id, cancelled);
  }
  /// The bytes become the scene's, counted in MemoryInUse from now: called with the store's
  /// mu_ held, in the same section that puts the scene into memory.
  void HandOverLocked() {
    store_.reserved_ -= bytes_;
    bytes_ = 0;
  }
  void Release() {
    if (bytes_ == 0) return;
    {
      std::lock_guard<std::mutex> lock(store_.mu_);
      store_.reserved_ -= bytes_;
      bytes_ = 0;
    }
    store_.released_.notify_all();
  }

 private:
  SceneStore& store_;
  uint64_t bytes_ = 0;
};

/// One loader of a scene id at a time: a flag under a mutex (not a timed mutex, whose timed
/// lock ThreadSanitizer cannot follow), waited on in slices so that a wait can be cancelled.
struct SceneStore::LoadSlot {
  std::mutex mu;
  std::condition_variable freed;
  bool busy = false;
  /// Takes the slot if it is free now.
  bool TryTake() {
    std::lock_guard<std::mutex> lock(mu);
    if (busy) return false;
    busy = true;
    return true;
  }
  void Give() {
    {
      std::lock_guard<std::mutex> lock(mu);
      busy = false;
    }
    freed.notify_all();
  }
};
struct SceneStore::LoadGuard {
  std::shared_ptr<LoadSlot> slot;  ///< held (taken) while non-null
  LoadGuard() = default;
  explicit LoadGuard(std::shared_ptr<LoadSlot> s) : slot(std::move(s)) {}
  LoadGuard(LoadGuard&& o) noexcept : slot(std::move(o.slot)) {}
  LoadGuard& operator=(LoadGuard&& o) noexcept {
    if (this != &o) {
      if (slot) slot->Give();
      slot = std::move(o.slot);
    }
    return *this;
  }
  ~LoadGuard() {
    if (slot) slot->Give();
  }
};

absl::StatusOr<SceneStore::LoadGuard> SceneStore::LockLoad(const std::string& id, const LoadCancel& cancelled) {
  std::shared_ptr<LoadSlot> slot;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (loading_.size() > 64) std::erase_if(loading_, [](const auto& kv) { return kv.second.expired(); });
    std::weak_ptr<LoadSlot>& w = loading_[id];
    slot = w.lock();
    if (!slot) w = slot = std::make_shared<LoadSlot>();
  }
  LoadCancel stop = CancelOf(cancelled);
  {
    std::unique_lock<std::mutex> lock(slot->mu);
    while (slot->busy) {
      if (stop()) return LoadCancelled(id);
      slot->freed.wait_for(lock, std::chrono::milliseconds(100));
    }
    slot->busy = true;
  }
  return LoadGuard(std::move(slot));
}

/// What a load of stored files of `bytes` bytes reserves at first: a JSON document's
/// parse peaks near 8 times its size; a loader that needs more grows its reservation.
static uint64_t FirstReservation(uint64_t bytes) {
  uint64_t want = 0;
  if (!CheckedMul(bytes, 8, &want)) want = UINT64_MAX;
  return std::max<uint64_t>(want, 64ull << 20);
}

std::string SceneStore::SceneDir(const std::string& id) const { return (fs::path(data_dir_) / "scenes" / id).string(); }
std::string SceneStore::StagingDir() const { return (fs::path(data_dir_) / "staging" / options_.replica).string(); }

absl::StatusOr<size_t> SceneStore::Open() {
  if (!ValidReplicaName(options_.replica))
    return absl::InvalidArgumentError(absl::StrCat("replica name '", options_.replica, "': use 1-64 of A-Z a-z 0-9 . _ -"));
  std::error_code ec;
  fs::create_directories(fs::path(data_dir_) / "scenes", ec);
  if (ec) return absl::InternalError(absl::StrCat(data_dir_, ": cannot create: ", ec.message()));
  // One running server per replica name in a data directory: two would write the same ray
  // set parts and clean each other's uploads away.
  fs::create_directories(fs::path(data_dir_) / "replicas", ec);
  absl::StatusOr<std::optional<StoreLease>> name = StoreLease::TryAcquire(
      (fs::path(data_dir_) / "replicas" / (options_.replica + ".lock")).string(), absl::StrCat("pid ", ::getpid(), "\n"));
  if (!name.ok()) return name.status();
  if (!*name)
    return absl::FailedPreconditionError(absl::StrCat("replica name '", options_.replica, "' is in use in ", data_dir_,
                                                      " by a running server: give each replica sharing a data directory its own --replica-name"));
  name_lease_.emplace(std::move(**name));
  // Torn uploads from before a crash: this replica's own, and those of a server from before
  // replicas (staging/upload-*, staging/deleted-*). Other replicas' staging areas are theirs.
  fs::remove_all(StagingDir(), ec);
  for (const auto& e : fs::directory_iterator(fs::path(data_dir_) / "staging", ec)) {
    std::string name = e.path().filename().string();
    if (absl::StartsWith(name, "upload-") || absl::StartsWith(name, "deleted-")) fs::remove_all(e.path(), ec);
  }
  fs::create_directories(StagingDir(), ec);
  if (ec) return absl::InternalError(absl::StrCat(data_dir_, ": cannot create the staging directory: ", ec.message()));
  std::vector<std::string> ids;
  for (const auto& e : fs::directory_iterator(fs::path(data_dir_) / "scenes", ec)) {
    if (!e.is_directory()) continue;
    std::string id = e.path().filename().string();
    absl::StatusOr<Manifest> manifest = IsSceneIdName(id) ? ReadManifest(e.path().string(), id)
                                                          : absl::DataLossError("not a scene id (64 hex digits)");
    if (!manifest.ok()) {
      std::fprintf(stderr, "srdh-server: skipping stored scene %s: %s\n", id.c_str(), std::string(manifest.status().message()).c_str());
      continue;
    }
    std::lock_guard<std::mutex> lock(mu_);
    known_[id] = manifest->name;
    ids.push_back(id);
  }
  size_t loaded = 0;
  if (!options_.preload) return loaded;
  for (const std::string& id : ids) {
    absl::StatusOr<LoadGuard> one_load = LockLoad(id, nullptr);
    if (!one_load.ok()) break;  // stopping
    absl::StatusOr<std::shared_ptr<SceneEntry>> entry = LoadLazily(id, /*may_evict=*/false);
    if (entry.ok()) {
      ++loaded;
    } else if (entry.status().code() == absl::StatusCode::kResourceExhausted) {
      std::fprintf(stderr, "srdh-server: stored scene %s not loaded now (it loads on its first query): %s\n", id.c_str(),
                   std::string(entry.status().message()).c_str());
    }
  }
  return loaded;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::LoadLazily(const std::string& id, bool may_evict, const LoadCancel& cancelled) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(id); it != scenes_.end()) return it->second;
    // A scene that failed to load stays refused until its manifest changes (a repair, or
    // another generation stored under its id).
    if (auto it = broken_.find(id); it != broken_.end()) {
      if (StampOf((fs::path(SceneDir(id)) / kManifest).string()) == it->second.manifest)
        return absl::DataLossError(absl::StrCat("stored scene '", id, "' cannot be loaded: ", it->second.why));
      broken_.erase(it);
    }
  }
  std::string dir = SceneDir(id);
  if (!fs::exists(fs::path(dir) / kManifest)) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found"));
  FileStamp stamp;
  absl::StatusOr<Manifest> manifest = ReadManifest(dir, id, &stamp);
  // Room first, from the files' size (a scene in memory is about its files' size, plus its
  // trees); LoadEntry's own limit then refuses a scene that is larger than estimated.
  uint64_t bytes = 0;
  if (manifest.ok())
    for (const StoredFile& f : manifest->files) bytes += f.size;
  if (manifest.ok() && may_evict) {
    while (MemoryInUse() + 2 * bytes > limits_.memory_budget_bytes && EvictOne(id)) {
    }
  }
  LoadCancel stop = CancelOf(cancelled);
  Reservation reserved(*this);
  if (absl::Status r = reserved.Take(FirstReservation(bytes), id, stop); !r.ok()) return r;
  for (;;) {
    double ms = 0;
    std::string phases;
    absl::StatusOr<std::shared_ptr<SceneEntry>> entry;
    try {
      entry = manifest.ok() ? LoadEntry(id, dir, *manifest, &ms, LoadLimitsFor(reserved.bytes(), cancelled), &phases)
                            : absl::StatusOr<std::shared_ptr<SceneEntry>>(manifest.status());
    } catch (const std::bad_alloc&) {
      entry = absl::ResourceExhaustedError(absl::StrCat("scene ", id, ": out of memory while loading"));
    } catch (const std::exception& ex) {
      entry = absl::DataLossError(absl::StrCat("cannot load: ", ex.what()));
    }
    if (!entry.ok()) {
      if (entry.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(id);
      if (entry.status().code() == absl::StatusCode::kResourceExhausted) {
        // More than reserved: take what is free, then what evictions free, before refusing.
        uint64_t held = reserved.bytes();
        if (absl::Status r = reserved.Grow(id, stop); !r.ok()) return r;
        if (reserved.bytes() > held) continue;
        if (may_evict && EvictOne(id)) {
          if (absl::Status r = reserved.Grow(id, stop); !r.ok()) return r;
          continue;
        }
        return entry.status();
      }
      std::fprintf(stderr, "srdh-server: skipping stored scene %s: %s\n", id.c_str(), std::string(entry.status().message()).c_str());
      std::lock_guard<std::mutex> lock(mu_);
      broken_[id] = {std::string(entry.status().message()), stamp};
      known_.erase(id);  // not listed: it cannot answer
      return absl::DataLossError(absl::StrCat("stored scene '", id, "' cannot be loaded: ", entry.status().message()));
    }
    // What the scene holds stays reserved until it counts in MemoryInUse.
    uint64_t need = SnapshotBytes(*(*entry)->Snapshot()) + (*entry)->LocalRaySetSize() * sizeof(Ray);
    if (absl::Status r = reserved.Take(need, id, stop); !r.ok()) return r;
    while (reserved.bytes() < need && may_evict && EvictOne(id))
      if (absl::Status r = reserved.Take(need, id, stop); !r.ok()) return r;
    if (reserved.bytes() < need)
      return absl::ResourceExhaustedError(absl::StrCat("memory budget: scene ", id, " needs ", need, " bytes, ", MemoryInUse(), " of --memory-budget-mib ",
                                                       limits_.memory_budget_bytes >> 20, " MiB are held by scenes in use and ", Reserved(),
                                                       " by loads in progress"));
    if (!fs::exists(dir)) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (it was deleted)"));
    (*entry)->SetManifestStamp(stamp);
    {
      std::lock_guard<std::mutex> lock(mu_);
      scenes_[id] = *entry;
      known_[id] = (*entry)->name();
      reserved.HandOverLocked();
      ++loads_;
    }
    released_.notify_all();
    std::fprintf(stderr, "srdh-server: scene %s loaded in %.0f ms (v%llu; ms: %s)\n", id.c_str(), ms,
                 (unsigned long long)(*entry)->Snapshot()->version, phases.c_str());
    return *entry;
  }
}

bool SceneStore::EvictOne(const std::string& keep) {
  std::shared_ptr<SceneEntry> victim;
  // The victim's load lock is held until its ray set part is written: a query that reloads
  // it meanwhile waits, and reads the part with every ray sampled into it.
  LoadGuard slot_held;
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<std::map<std::string, std::shared_ptr<SceneEntry>>::iterator> candidates;
    for (auto it = scenes_.begin(); it != scenes_.end(); ++it) {
      // use_count 1: only this map holds it; a call or a rebuild in flight keeps its scene.
      if (it->first == keep || it->second.use_count() != 1) continue;
      candidates.push_back(it);
    }
    std::sort(candidates.begin(), candidates.end(), [](auto a, auto b) { return a->second->LastUsed() < b->second->LastUsed(); });
    for (auto it : candidates) {
      std::weak_ptr<LoadSlot>& w = loading_[it->first];
      std::shared_ptr<LoadSlot> s = w.lock();
      if (!s) w = s = std::make_shared<LoadSlot>();
      if (!s->TryTake()) continue;  // being loaded: not a victim now
      slot_held = LoadGuard(std::move(s));
      victim = it->second;
      scenes_.erase(it);
      break;
    }
    if (!victim) return false;
  }
  if (absl::Status s = victim->PersistRaySet(); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: ray set not saved at eviction: %s\n", victim->id().c_str(), std::string(s.message()).c_str());
  std::fprintf(stderr, "srdh-server: scene %s evicted (least recently used; it reloads on its next query)\n", victim->id().c_str());
  ++evictions_;
  victim.reset();
  ::malloc_trim(0);
  return true;
}

absl::StatusOr<uint64_t> SceneStore::LoadStoredTree(SceneEntry& entry) {
  std::shared_ptr<const SceneSnapshot> base = entry.Snapshot();
  std::string path = (fs::path(entry.dir()) / kTreeFile).string();
  absl::StatusOr<uint64_t> stored = ReadTreeFileVersion(path);
  if (!stored.ok() || *stored <= base->version) return base->version;
  absl::StatusOr<std::shared_ptr<SceneSnapshot>> next = WithStoredTree(*base, path, entry.id());
  if (!next.ok()) return next.status();
  ChooseAutoTree(**next, entry.MergedRaySet());
  entry.PublishIfNewer(*next);
  entry.MarkBuilt();
  return entry.Snapshot()->version;
}

PollResult SceneStore::Poll() {
  PollResult r;
  std::set<std::string> on_disk;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(fs::path(data_dir_) / "scenes", ec)) {
    std::string id = e.path().filename().string();
    if (IsSceneIdName(id) && fs::exists(e.path() / kManifest)) on_disk.insert(id);
  }
  if (ec) return r;  // the store is unreachable now: change nothing
  std::vector<std::shared_ptr<SceneEntry>> gone, loaded;
  std::vector<std::string> fresh;
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto it = known_.begin(); it != known_.end();) {
      if (on_disk.count(it->first)) {
        ++it;
        continue;
      }
      r.removed.push_back(it->first);
      if (auto s = scenes_.find(it->first); s != scenes_.end()) gone.push_back(s->second), scenes_.erase(s);
      it = known_.erase(it);
    }
    for (const std::string& id : on_disk)
      if (!known_.count(id) && !broken_.count(id)) fresh.push_back(id);
    for (const auto& [id, e] : scenes_) loaded.push_back(e);
  }
  for (auto& e : gone) e->MarkDeleted();
  for (const std::string& id : fresh) {
    absl::StatusOr<Manifest> m = ReadManifest(SceneDir(id), id);
    if (!m.ok()) continue;  // an upload being renamed in, or damaged: the next poll sees
    {
      std::lock_guard<std::mutex> lock(mu_);
      known_[id] = m->name;
    }
    r.added.push_back(id);
    if (options_.preload) {  // warm, when it fits beside what is loaded
      if (absl::StatusOr<LoadGuard> one_load = LockLoad(id, nullptr); one_load.ok()) LoadLazily(id, /*may_evict=*/false).IgnoreError();
    }
  }
  for (const auto& e : loaded) {
    if (e->Deleted()) continue;
    if (StampOf((fs::path(e->dir()) / kManifest).string()) != e->ManifestStamp()) {
      // Another replica set a default precision, or deleted the scene and stored the same
      // content again (another generation: what this replica holds of it is stale).
      FileStamp stamp;
      absl::StatusOr<Manifest> m = ReadManifest(e->dir(), e->id(), &stamp);
      if (m.ok() && m->generation != e->generation) {
        DropStale(e);
        r.removed.push_back(e->id());
        r.added.push_back(e->id());
        continue;
      }
      if (m.ok()) {
        e->SetManifestStamp(stamp);
        e->SetDefaultPrecisionInMemory(m->precision);
      }
    }
    uint64_t before = e->Snapshot()->version;
    absl::StatusOr<uint64_t> v = LoadStoredTree(*e);
    if (!v.ok())
      std::fprintf(stderr, "srdh-server: scene %s: stored SRDH tree not loaded: %s\n", e->id().c_str(), std::string(v.status().message()).c_str());
    else if (*v > before)
      r.new_versions.emplace_back(e->id(), *v);
    e->CountOtherParts();
  }
  for (const std::string& id : on_disk) {
    std::string dir = SceneDir(id);
    if (fs::exists(fs::path(dir) / kRebuildWanted) && !StoreLease::Held((fs::path(dir) / kRebuildLease).string()))
      r.orphaned_rebuilds.push_back(id);
  }
  return r;
}

void SceneStore::DropStale(const std::shared_ptr<SceneEntry>& e) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(e->id()); it != scenes_.end() && it->second == e) scenes_.erase(it);
  }
  e->MarkDeleted();  // its ray set and trees belong to the deleted generation: never written
  std::fprintf(stderr, "srdh-server: scene %s was deleted and stored again elsewhere: the old copy in memory is dropped\n", e->id().c_str());
}

namespace {
std::string NewGeneration() {
  static std::atomic<uint64_t> counter{0};
  std::random_device rd;
  uint64_t x = (uint64_t{rd()} << 32 ^ rd()) + counter.fetch_add(1);
  return absl::StrFormat("%016x", SplitMix64(x));
}

std::string TombstonePath(const std::string& data_dir, const std::string& id) {
  return (fs::path(data_dir) / kTombstones / id).string();
}

/// The highest version a deleted generation of `id` served (0: none is recorded).
uint64_t TombstoneVersion(const std::string& data_dir, const std::string& id) {
  absl::StatusOr<std::vector<uint8_t>> text = ReadFileBytes(TombstonePath(data_dir, id));
  uint64_t v = 0;
  if (!text.ok() || !absl::SimpleAtoi(absl::StripAsciiWhitespace(std::string(text->begin(), text->end())), &v)) return 0;
  return std::min<uint64_t>(v, uint64_t{1} << 61);
}

/// What a manifest written now says.
struct PendingManifest {
  std::string name, main_file;
  const std::vector<StoredFile>* files;
  std::optional<Precision> precision;
  std::string generation;
  uint64_t first_version = 1;
};

std::string ManifestText(const std::string& id, const PendingManifest& m) {
  json manifest = {{"id", id}, {"name", m.name}, {"main_file", m.main_file}, {"files", json::array()},
                   {"generation", m.generation}, {"first_version", m.first_version}};
  if (m.precision) manifest["precision"] = *m.precision == Precision::kRobust ? "robust" : "fast";
  for (const StoredFile& f : *m.files) manifest["files"].push_back({{"path", f.path}, {"size", f.size}});
  return manifest.dump(2);
}
}  // namespace

/// What can be read of a damaged manifest's generation and first version (a truncated
/// file keeps its first fields), so that a repair does not make every replica drop its copy.
void RecoverIdentity(const std::string& dir, StoredIdentity* who) {
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes((fs::path(dir) / kManifest).string());
  if (!bytes.ok()) return;
  std::string text(bytes->begin(), bytes->end());
  auto field = [&](const char* key) -> std::string {
    size_t at = text.find(absl::StrCat("\"", key, "\""));
    if (at == std::string::npos) return "";
    at = text.find(':', at);
    if (at == std::string::npos) return "";
    size_t begin = text.find_first_not_of(" \t\n\"", at + 1), end = begin == std::string::npos ? begin : text.find_first_of("\",\n}", begin);
    return begin == std::string::npos || end == std::string::npos ? "" : text.substr(begin, end - begin);
  };
  std::string g = field("generation");
  if (!g.empty() && g.size() <= 64 && std::all_of(g.begin(), g.end(), [](char c) { return std::isxdigit(static_cast<unsigned char>(c)); }))
    who->generation = g;
  uint64_t v = 0;
  if (absl::SimpleAtoi(field("first_version"), &v) && v > 0 && v < (uint64_t{1} << 62)) who->first_version = v;
}

absl::Status SceneStore::RepairStored(const std::string& id, PendingUpload& up, const StoredIdentity& who) {
  std::string dir = SceneDir(id);
  if (!fs::is_directory(fs::path(dir) / "files")) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (it was deleted)"));
  absl::StatusOr<Manifest> stored = ReadManifest(dir, id);
  bool sizes_ok = stored.ok() && stored->files.size() == up.files_.size();
  for (size_t i = 0; sizes_ok && i < stored->files.size(); ++i) {
    std::error_code ec;
    sizes_ok = fs::file_size(fs::path(dir) / "files" / stored->files[i].path, ec) == stored->files[i].size && !ec;
  }
  absl::StatusOr<std::string> hash = sizes_ok ? HashFiles((fs::path(dir) / "files").string(), stored->files, stored->main_file)
                                              : absl::StatusOr<std::string>(absl::DataLossError("sizes differ"));
  bool files_ok = hash.ok() && *hash == id;
  if (stored.ok() && files_ok) return absl::OkStatus();
  std::lock_guard<std::mutex> one_writer(manifest_mu_);
  if (!files_ok) {  // each file of the upload renamed over the stored one (same content: the same name and bytes)
    absl::StatusOr<std::string> mine = HashFiles(up.staging_, up.files_, up.raw_ ? std::string() : up.main_file_);
    if (!mine.ok() || *mine != id) return absl::InternalError("repair: the upload's files do not hash to the scene id");
    for (const StoredFile& f : up.files_) {
      fs::path to = fs::path(dir) / "files" / f.path;
      std::error_code ec;
      fs::create_directories(to.parent_path(), ec);  // below files/, which exists
      if (::rename((fs::path(up.staging_) / f.path).c_str(), to.c_str()) != 0) return Errno("repair: replace a stored file");
      SyncDir(to.parent_path().string());
    }
  }
  std::string text = ManifestText(id, {who.name, up.raw_ ? "" : up.main_file_, &up.files_, who.precision, who.generation, who.first_version});
  if (absl::Status s = WriteFileAtomically((fs::path(dir) / kManifest).string(), {reinterpret_cast<const uint8_t*>(text.data()), text.size()});
      !s.ok())
    return s;
  SyncDir(dir);
  std::fprintf(stderr, "srdh-server: scene %s repaired from an upload of the same content (%s)\n", id.c_str(),
               !files_ok ? "its files were damaged" : "its manifest was damaged");
  return absl::OkStatus();
}

std::vector<SceneStore::Listed> SceneStore::Catalog() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<Listed> out;
  for (const auto& [id, name] : known_) {
    auto it = scenes_.find(id);
    out.push_back({id, name, it == scenes_.end() ? nullptr : it->second});
  }
  return out;
}

size_t SceneStore::Stored() const {
  std::lock_guard<std::mutex> lock(mu_);
  return known_.size();
}

namespace {
/// Publishes a scene's stored SRDH tree over its first snapshot `first` when the tree is
/// there and sound (its version continued); otherwise, when the store is known to have held
/// trees up to some version (a refused or lost file), `first` again above that version, so
/// that a version never goes back nor names another tree.
void PublishStoredTreeOrAbove(SceneEntry& entry, const std::shared_ptr<SceneSnapshot>& first, const std::string& dir, const std::string& id) {
  std::string tree_path = (fs::path(dir) / kTreeFile).string();
  if (fs::exists(tree_path)) {
    absl::StatusOr<std::shared_ptr<SceneSnapshot>> next = WithStoredTree(*first, tree_path, id);
    if (next.ok()) {
      ChooseAutoTree(**next, entry.MergedRaySet());
      entry.Publish(*next);
      entry.MarkBuilt();
      return;
    }
    std::fprintf(stderr, "srdh-server: scene %s: stored SRDH tree not used (rebuilt from the ray set instead): %s\n", id.c_str(),
                 std::string(next.status().message()).c_str());
  }
  if (uint64_t highest = HighestTreeVersion(tree_path); highest >= first->version) {
    auto above = std::make_shared<SceneSnapshot>(*first);
    above->version = highest + 1;
    above->stats = std::make_shared<VersionStats>(above->version);
    entry.Publish(above);
  }
}
}  // namespace

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::LoadEntry(const std::string& id, const std::string& dir, const Manifest& manifest,
                                                                   double* ms, const LoadLimits& limits, std::string* phases) {
  auto t0 = std::chrono::steady_clock::now(), t = t0;
  auto lap = [&](const char* what) {  // where a load's time goes, for the log line
    if (phases) *phases += absl::StrFormat("%s%s %.0f", phases->empty() ? "" : ", ", what, MsSince(t));
    t = std::chrono::steady_clock::now();
  };
  const std::vector<StoredFile>& files = manifest.files;
  std::string legacy;
  absl::StatusOr<std::string> hash = HashFiles((fs::path(dir) / "files").string(), files, manifest.main_file, &legacy);
  if (!hash.ok()) return hash.status();
  if (*hash != id && legacy != id) return absl::DataLossError(absl::StrCat("content hash ", *hash, " does not match"));
  lap("hash");
  std::string main = manifest.main_file;
  absl::StatusOr<Scene> scene = main.empty() ? LoadRaw((fs::path(dir) / "files").string())
                                             : LoadScene(SourceOf((fs::path(dir) / "files").string(), files), main, limits);
  if (!scene.ok()) return scene.status();
  std::vector<Vec3>().swap(scene->base_colour);  // shading only: the server never reads it
  ApplySceneFrame(*scene);  // tiny or huge scenes: scaled by a power of two (core/scene/frame.h)
  auto entry = std::make_shared<SceneEntry>(id, manifest.name, dir, options_.replica, limits_.ray_set_cap);
  entry->files = files;
  entry->main_file = main;
  entry->SetDefaultPrecisionInMemory(manifest.precision);
  entry->generation = manifest.generation;
  entry->first_version = manifest.first_version;
  entry->warnings = CleanWarnings(*scene, (fs::path(dir) / "files").string());
  lap("parse");
  if (limits.Cancelled()) return absl::CancelledError("load cancelled");
  auto snap = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(*scene)), (fs::path(dir) / kSahTreeFile).string(), id, limits.cancelled);
  if (!snap.ok()) return snap.status();
  (*snap)->version = manifest.first_version;
  (*snap)->stats = std::make_shared<VersionStats>(manifest.first_version);
  lap("SAH and Embree trees");
  entry->Publish(*snap);
  if (absl::Status s = entry->LoadRaySet(); !s.ok())
    std::fprintf(stderr, "srdh-server: scene %s: ray set dropped: %s\n", id.c_str(), std::string(s.message()).c_str());
  lap("ray set");
  // The stored SRDH tree, if any: loaded instead of rebuilt, its version continued.
  PublishStoredTreeOrAbove(*entry, *snap, dir, id);
  lap("stored SRDH tree");
  *ms = MsSince(t0);
  return entry;
}

absl::StatusOr<std::unique_ptr<PendingUpload>> SceneStore::StartUpload() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (known_.size() >= limits_.max_scenes)
      return absl::ResourceExhaustedError(absl::StrCat("scene count limit: ", known_.size(), " scenes stored, --max-scenes is ", limits_.max_scenes));
  }
  std::string staging = (fs::path(StagingDir()) / absl::StrCat("upload-", upload_counter_++)).string();
  std::error_code ec;
  fs::create_directories(fs::path(staging) / "files", ec);
  if (ec) {
    fs::remove_all(staging, ec);
    return absl::InternalError(absl::StrCat("staging directory: ", ec.message()));
  }
  std::unique_ptr<PendingUpload> up(new PendingUpload(staging, limits_));
  return up;
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::Commit(std::unique_ptr<PendingUpload> up, bool* already_stored,
                                                                const LoadCancel& cancelled) {
  *already_stored = false;
  if (!up->begun_) return absl::InvalidArgumentError("upload: no header");
  if (!up->raw_) {
    if (absl::Status s = up->CloseCurrent(); !s.ok()) return s;
    up->SkipEmptyFiles();
    if (up->current_ < up->files_.size())
      return absl::InvalidArgumentError(absl::StrCat("upload ended before file '", up->files_[up->current_].path, "' was sent"));
  }
  absl::StatusOr<std::string> id = HashFiles(up->staging_, up->files_, up->raw_ ? std::string() : up->main_file_);
  if (!id.ok()) return id.status();
  if (auto existing = Get(*id, cancelled); existing.ok()) {
    *already_stored = true;
    // The same content again repairs a stored copy whose manifest or files were damaged
    // (under the id's load lock: a delete of it waits).
    absl::StatusOr<LoadGuard> one = LockLoad(*id, cancelled);
    if (!one.ok()) return one.status();
    if (absl::Status s = RepairStored(*id, *up, {(*existing)->name(), (*existing)->DefaultPrecision(), (*existing)->generation, (*existing)->first_version});
        !s.ok())
      return s;
    if (up->precision_ && (*existing)->DefaultPrecision() != up->precision_)
      if (absl::Status s = SetDefaultPrecision(**existing, up->precision_); !s.ok()) return s;
    return existing;
  }
  // One upload or load of this content at a time; other scenes load and upload meanwhile.
  absl::StatusOr<LoadGuard> one_load = LockLoad(*id, cancelled);
  if (!one_load.ok()) return one_load.status();
  uint64_t upload_bytes = 0;
  for (const StoredFile& f : up->files_) upload_bytes += f.size;
  LoadCancel stop = CancelOf(cancelled);
  Reservation reserved(*this);
  if (absl::Status r = reserved.Take(FirstReservation(upload_bytes), *id, stop); !r.ok()) return r;
  auto parse = [&] {
    return up->raw_ ? LoadRaw(up->staging_) : LoadScene(SourceOf(up->staging_, up->files_), up->main_file_, LoadLimitsFor(reserved.bytes(), cancelled));
  };
  absl::StatusOr<Scene> scene = parse();
  // Over what it holds: take what is free, then evict the least recently used scenes no
  // call holds, and try again.
  while (!scene.ok() && scene.status().code() == absl::StatusCode::kResourceExhausted && !up->raw_) {
    uint64_t held = reserved.bytes();
    if (absl::Status r = reserved.Grow(*id, stop); !r.ok()) return r;
    if (reserved.bytes() <= held && !EvictOne(*id)) break;
    if (absl::Status r = reserved.Grow(*id, stop); !r.ok()) return r;
    scene = parse();
  }
  if (!scene.ok() && scene.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(*id);
  if (!scene.ok()) {
    // Name the file as the client knows it, not our staging path.
    std::string msg(scene.status().message());
    size_t at = msg.find(up->staging_ + "/");
    if (at != std::string::npos) msg.erase(at, up->staging_.size() + 1);
    return absl::Status(scene.status().code() == absl::StatusCode::kResourceExhausted ? absl::StatusCode::kResourceExhausted
                                                                                       : absl::StatusCode::kInvalidArgument, msg);
  }
  if (scene->TriangleCount() > limits_.max_triangles)
    return absl::ResourceExhaustedError(absl::StrCat("triangle limit: ", scene->TriangleCount(), " triangles exceeds --max-triangles ", limits_.max_triangles));
  std::vector<Vec3>().swap(scene->base_colour);  // shading only: the server never reads it
  ApplySceneFrame(*scene);  // tiny or huge scenes: scaled by a power of two (core/scene/frame.h)
  // The budget is reserved before the trees are built, and again for their real size, and
  // held until the scene counts in MemoryInUse. Room for it: the least recently used scenes
  // that no call holds are evicted (they reload on their next query); what is held stays.
  auto room = [&](uint64_t need, const char* about) -> absl::Status {
    if (absl::Status r = reserved.Take(need, *id, stop); !r.ok()) return r;
    while (reserved.bytes() < need && EvictOne(*id))
      if (absl::Status r = reserved.Take(need, *id, stop); !r.ok()) return r;
    if (reserved.bytes() >= need) return absl::OkStatus();
    return absl::ResourceExhaustedError(absl::StrCat("memory budget: this scene needs ", about, need, " bytes, ", MemoryInUse(), " of --memory-budget-mib ",
                                                     limits_.memory_budget_bytes >> 20, " MiB are in use and ", Reserved(), " reserved by loads in progress"));
  };
  if (absl::Status r = room(EstimateFirstSnapshotBytes(*scene), "about "); !r.ok()) return r;
  // The SAH tree is stored with the upload (staging, then renamed in with it).
  auto snap = MakeFirstSnapshot(std::make_shared<const Scene>(std::move(*scene)), (fs::path(up->staging_).parent_path() / kSahTreeFile).string(), *id, stop);
  if (!snap.ok() && snap.status().code() == absl::StatusCode::kCancelled) return LoadCancelled(*id);
  if (!snap.ok()) return snap.status();
  // A new generation; its versions continue above a deleted earlier one's.
  uint64_t first_version = TombstoneVersion(data_dir_, *id) + 1;
  std::string generation = NewGeneration();
  (*snap)->version = first_version;
  (*snap)->stats = std::make_shared<VersionStats>(first_version);
  if (absl::Status r = room(SnapshotBytes(**snap), ""); !r.ok()) return r;
  // Durable: manifest written and synced, then the staging directory renamed into place.
  std::string staging_root = fs::path(up->staging_).parent_path().string();
  std::string text = ManifestText(*id, {up->name_, up->raw_ ? "" : up->main_file_, &up->files_, up->precision_, generation, first_version});
  if (absl::Status s = WriteFileAtomically((fs::path(staging_root) / kManifest).string(),
                                           {reinterpret_cast<const uint8_t*>(text.data()), text.size()});
      !s.ok())
    return s;
  for (const StoredFile& f : up->files_) SyncDir((fs::path(up->staging_) / f.path).parent_path().string());
  SyncDir(staging_root);
  std::string final_dir = (fs::path(data_dir_) / "scenes" / *id).string();
  auto entry = std::make_shared<SceneEntry>(*id, up->name_, final_dir, options_.replica, limits_.ray_set_cap);
  entry->files = up->files_;
  entry->main_file = up->raw_ ? "" : up->main_file_;
  entry->SetDefaultPrecisionInMemory(up->precision_);
  entry->warnings = CleanWarnings(*(*snap)->scene, up->staging_);
  // Under this id's load lock: no other upload or load of it in this process runs now.
  if (::rename(staging_root.c_str(), final_dir.c_str()) != 0) {
    // Stored already: by another replica first (the same bytes, so the same scene), or a
    // damaged copy that failed to load, which this upload repairs.
    if (errno != EEXIST && errno != ENOTEMPTY) return Errno("rename into the store");
    *already_stored = true;
    StoredIdentity who{up->name_, up->precision_, generation, first_version};
    if (absl::StatusOr<Manifest> stored = ReadManifest(final_dir, *id); stored.ok())
      who = {stored->name, stored->precision, stored->generation, stored->first_version};
    else
      RecoverIdentity(final_dir, &who);  // a damaged manifest: keep what of it can be read
    if (absl::Status s = RepairStored(*id, *up, who); !s.ok()) return s;
    generation = who.generation, first_version = who.first_version;
    (*snap)->version = first_version;
    (*snap)->stats = std::make_shared<VersionStats>(first_version);
    entry->generation = generation;
    entry->first_version = first_version;
    entry->Publish(*snap);
    PublishStoredTreeOrAbove(*entry, *snap, final_dir, *id);
  } else {
    up->root_.clear();  // nothing left to clean up
    // The new manifest carries the version floor now; a later delete writes a new tombstone.
    std::error_code ec;
    if (fs::remove(TombstonePath(data_dir_, *id), ec)) SyncDir((fs::path(data_dir_) / kTombstones).string());
    entry->generation = generation;
    entry->first_version = first_version;
    entry->Publish(*snap);
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(*id); it != scenes_.end()) {  // loaded meanwhile (a poll, before this upload took the lock)
      *already_stored = true;
      return it->second;
    }
    entry->SetManifestStamp(StampOf((fs::path(final_dir) / kManifest).string()));
    scenes_[*id] = entry;
    known_[*id] = up->name_;
    broken_.erase(*id);
    reserved.HandOverLocked();
    ++loads_;
  }
  released_.notify_all();
  SyncDir((fs::path(data_dir_) / "scenes").string());  // durable before we answer; not under mu_
  return entry;
}

absl::Status SceneStore::SetDefaultPrecision(SceneEntry& entry, std::optional<Precision> p) {
  std::lock_guard<std::mutex> one_writer(manifest_mu_);
  std::string path = (fs::path(entry.dir()) / kManifest).string();
  auto text = ReadFileBytes(path);
  if (!text.ok()) return text.status();
  json m = json::parse(text->begin(), text->end(), nullptr, false);
  if (m.is_discarded() || !m.is_object()) return absl::DataLossError(absl::StrCat("scene ", entry.id(), ": manifest unreadable"));
  if (p) m["precision"] = *p == Precision::kRobust ? "robust" : "fast";
  else m.erase("precision");
  std::string out = m.dump(2);
  if (absl::Status s = WriteFileAtomically(path, {reinterpret_cast<const uint8_t*>(out.data()), out.size()}); !s.ok()) return s;
  SyncDir(entry.dir());
  entry.SetDefaultPrecisionInMemory(p);
  entry.SetManifestStamp(StampOf(path));
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<SceneEntry>> SceneStore::Get(const std::string& id, const LoadCancel& cancelled) {
  if (id.empty()) return absl::InvalidArgumentError("scene_id: empty (the id UploadScene returned, 64 hex digits)");
  std::shared_ptr<SceneEntry> held;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (auto it = scenes_.find(id); it != scenes_.end()) held = it->second;
  }
  if (held) {
    // A changed manifest may be another generation: the scene deleted and stored again by
    // another replica since this one loaded it. A stale copy is dropped and the stored one
    // loaded, so that no replica serves, or writes rays into, what was deleted.
    // One stat per call (about 3 us here); a ray set part is checked again before it is written.
    std::string manifest = (fs::path(held->dir()) / kManifest).string();
    FileStamp now = StampOf(manifest);
    if (now == held->ManifestStamp()) {
      held->Touch();
      return held;
    }
    absl::StatusOr<Manifest> m = ReadManifest(held->dir(), id);
    // Deleted: the manifest and the scene's directory are gone (not a stat that failed).
    bool gone = now == FileStamp{} && !fs::exists(manifest) && !fs::exists(held->dir());
    bool stale = gone || (m.ok() && m->generation != held->generation);
    if (!stale) {
      held->SetManifestStamp(now);  // read once per change, even when it cannot be parsed
      if (m.ok()) held->SetDefaultPrecisionInMemory(m->precision);  // another replica's new default
      held->Touch();
      return held;
    }
    DropStale(held);
    if (gone) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found (it was deleted)"));
  }
  // Stored but not in memory: evicted, or stored by another replica since the last poll. An
  // id that is not stored is answered without waiting for a load in progress.
  if (!IsSceneIdName(id) || !fs::exists(fs::path(SceneDir(id)) / kManifest))
    return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  absl::StatusOr<LoadGuard> one_load = LockLoad(id, cancelled);
  if (!one_load.ok()) return one_load.status();
  return LoadLazily(id, /*may_evict=*/true, cancelled);
}

std::shared_ptr<SceneEntry> SceneStore::Find(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = scenes_.find(id);
  return it == scenes_.end() ? nullptr : it->second;
}

bool SceneStore::Has(const std::string& id) const {
  std::lock_guard<std::mutex> lock(mu_);
  return scenes_.count(id) || known_.count(id);
}

std::vector<std::shared_ptr<SceneEntry>> SceneStore::List() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<std::shared_ptr<SceneEntry>> out;
  for (const auto& [id, e] : scenes_) out.push_back(e);
  return out;
}

absl::Status SceneStore::Delete(const std::string& id, const LoadCancel& cancelled) {
  if (id.empty()) return absl::InvalidArgumentError("scene_id: empty (the id UploadScene returned, 64 hex digits)");
  if (!IsSceneIdName(id)) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
  // Under the id's load lock: no load, upload or repair of it runs while it goes.
  absl::StatusOr<LoadGuard> one = LockLoad(id, cancelled);
  if (!one.ok()) return one.status();
  std::shared_ptr<SceneEntry> e;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = scenes_.find(id);
    if (it == scenes_.end() && !known_.count(id)) return absl::NotFoundError(absl::StrCat("scene '", id.substr(0, 100), "' not found"));
    if (it != scenes_.end()) e = it->second, scenes_.erase(it);
    known_.erase(id);
    broken_.erase(id);
  }
  if (e) e->MarkDeleted();
  // The highest version this scene served, kept past the delete: the same content stored
  // again starts above it, so that a version never names two trees.
  uint64_t highest = e ? e->Snapshot()->version : 0;
  highest = std::max(highest, HighestTreeVersion((fs::path(SceneDir(id)) / kTreeFile).string()));
  if (absl::StatusOr<Manifest> m = ReadManifest(SceneDir(id), id); m.ok()) highest = std::max(highest, m->first_version);
  highest = std::max(highest, TombstoneVersion(data_dir_, id));
  if (highest > 0 && fs::exists(SceneDir(id))) {
    std::error_code ec;
    fs::create_directories(fs::path(data_dir_) / kTombstones, ec);
    std::string text = absl::StrCat(highest, "\n");
    if (absl::Status w = WriteFileAtomically(TombstonePath(data_dir_, id), {reinterpret_cast<const uint8_t*>(text.data()), text.size()}); !w.ok())
      std::fprintf(stderr, "srdh-server: scene %s: highest version not kept past its delete: %s\n", id.c_str(), std::string(w.message()).c_str());
  }
  // Rename first (atomic: the scene is gone from disk in one step), then remove.
  std::string trash = (fs::path(StagingDir()) / absl::StrCat("deleted-", id, "-", upload_counter_++)).string();
  if (::rename(SceneDir(id).c_str(), trash.c_str()) != 0) {
    if (errno == ENOENT) return absl::NotFoundError(absl::StrCat("scene '", id, "' not found (another replica deleted it)"));
    return Errno("remove from the store");
  }
  SyncDir((fs::path(data_dir_) / "scenes").string());
  std::error_code ec;
  fs::remove_all(trash, ec);
  e.reset();
  ::malloc_trim(0);  // hand the scene's pages back, so RSS follows what is stored (glibc keeps them otherwise)
  return absl::OkStatus();
}

}  // namespace srdh::service
