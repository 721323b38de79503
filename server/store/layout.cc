#include "store/layout.h"

#include <cctype>
#include <filesystem>

#include "absl/strings/str_cat.h"

namespace srdh::service {
namespace fs = std::filesystem;

namespace {
/// What an invalid name becomes: a name no scene, replica or upload is ever given (they
/// cannot start with '.'), inside the directory it was asked for.
constexpr const char* kNoSuchName = ".invalid";

std::string Join(const std::string& a, const std::string& b) { return (fs::path(a) / b).string(); }
const std::string& SceneName(const std::string& id) {
  static const std::string none = kNoSuchName;
  return IsSceneIdName(id) ? id : none;
}
const std::string& ReplicaName(const std::string& replica) {
  static const std::string none = kNoSuchName;
  return ValidReplicaName(replica) ? replica : none;
}
}  // namespace

bool IsSceneIdName(const std::string& id) {
  if (id.size() != 64) return false;
  for (char c : id)
    if (!((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'))) return false;
  return true;
}

bool ValidReplicaName(const std::string& name) {
  if (name.empty() || name.size() > 64 || name[0] == '.') return false;
  for (char c : name)
    if (!(std::isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '_' || c == '-')) return false;
  return true;
}

bool SafeRelativePath(const std::string& p) {
  if (p.empty() || p.size() > 512 || p[0] == '/' || p.find('\0') != std::string::npos || p.find('\\') != std::string::npos) return false;
  for (const auto& part : fs::path(p)) {
    std::string s = part.string();
    if (s.empty() || s == ".." || s == ".") return false;
  }
  return true;
}

std::string ScenePaths::Files() const { return Join(dir_, "files"); }
std::string ScenePaths::File(const std::string& rel) const { return (fs::path(Files()) / (SafeRelativePath(rel) ? rel : kNoSuchName)).string(); }
std::string ScenePaths::Manifest() const { return Join(dir_, kManifestFile); }
std::string ScenePaths::SahTree() const { return Join(dir_, kSahTreeFile); }
std::string ScenePaths::SrdhTree() const { return Join(dir_, kTreeFile); }
std::string ScenePaths::RayParts() const { return Join(dir_, "rays"); }
std::string ScenePaths::Part(const std::string& replica) const { return Join(RayParts(), ReplicaName(replica) + ".rays"); }
std::string ScenePaths::PartSeen(const std::string& replica) const { return Join(RayParts(), ReplicaName(replica) + ".seen"); }
std::string ScenePaths::RebuildWanted() const { return Join(dir_, kRebuildWanted); }
std::string ScenePaths::RebuildLease() const { return Join(dir_, kRebuildLease); }

std::string StoreLayout::Scenes() const { return Join(root_, "scenes"); }
ScenePaths StoreLayout::Scene(const std::string& id) const { return ScenePaths(Join(Scenes(), SceneName(id))); }
std::string StoreLayout::Staging() const { return Join(root_, "staging"); }
std::string StoreLayout::StagingOf(const std::string& replica) const { return Join(Staging(), ReplicaName(replica)); }
ScenePaths StoreLayout::Upload(const std::string& replica, uint64_t n) const {
  return ScenePaths(Join(StagingOf(replica), absl::StrCat("upload-", n)));
}
std::string StoreLayout::Trash(const std::string& replica, const std::string& id, uint64_t n) const {
  return Join(StagingOf(replica), absl::StrCat("deleted-", SceneName(id), "-", n));
}
std::string StoreLayout::Replicas() const { return Join(root_, "replicas"); }
std::string StoreLayout::ReplicaLock(const std::string& replica) const { return Join(Replicas(), ReplicaName(replica) + ".lock"); }
std::string StoreLayout::Tombstones() const { return Join(root_, kTombstones); }
std::string StoreLayout::Tombstone(const std::string& id) const { return Join(Tombstones(), SceneName(id)); }

}  // namespace srdh::service
