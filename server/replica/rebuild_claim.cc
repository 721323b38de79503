#include "replica/rebuild_claim.h"

#include <filesystem>

#include "absl/strings/str_cat.h"
#include "core/bvh/tree_file.h"
#include "store/posix_file.h"

namespace srdh::service {
namespace fs = std::filesystem;

absl::Status RebuildClaim::Request(const ScenePaths& scene, const std::string& job_id, const std::string& replica) {
  return WriteTextAtomically(scene.RebuildWanted(), absl::StrCat("job ", job_id, " replica ", replica, "\n"));
}

uint64_t RebuildClaim::StoredVersion(const ScenePaths& scene) {
  absl::StatusOr<uint64_t> stored = ReadTreeFileVersion(scene.SrdhTree());
  return stored.ok() ? *stored : 0;
}

bool RebuildClaim::Orphaned(const ScenePaths& scene) { return fs::exists(scene.RebuildWanted()) && !StoreLease::Held(scene); }

void RebuildClaim::Drop(const ScenePaths& scene) {
  std::error_code ec;
  fs::remove(scene.RebuildWanted(), ec);
}

absl::StatusOr<std::optional<RebuildClaim>> RebuildClaim::TryClaim(const ScenePaths& scene, const std::string& replica, const std::string& job_id) {
  absl::StatusOr<std::optional<StoreLease>> lease = StoreLease::TryAcquire(scene, absl::StrCat("replica ", replica, " job ", job_id, "\n"));
  if (!lease.ok()) return lease.status();
  if (!*lease) return std::optional<RebuildClaim>();
  return std::optional<RebuildClaim>(RebuildClaim(scene, std::move(**lease)));
}

std::string RebuildClaim::Holder(const ScenePaths& scene) { return StoreLease::Holder(scene); }

bool RebuildClaim::BuiltSince(uint64_t stored_at_request) const {
  absl::StatusOr<uint64_t> stored = ReadTreeFileVersion(scene_.SrdhTree());
  return !fs::exists(scene_.RebuildWanted()) && stored.ok() && *stored > stored_at_request;
}

bool RebuildClaim::Answered() const { return !fs::exists(scene_.RebuildWanted()); }

uint64_t RebuildClaim::HighestVersion(std::vector<std::string>* unread) const { return HighestTreeVersion(scene_.SrdhTree(), unread); }

absl::Status RebuildClaim::RecordVersion(uint64_t version) const { return WriteTreeVersionRecord(scene_.SrdhTree(), version); }

absl::Status RebuildClaim::StoreTree(const std::string& scene_id, const SceneSnapshot& snap) const {
  if (!snap.srdh) return absl::OkStatus();
  return WriteTreeFile(scene_.SrdhTree(), *snap.srdh, snap.version, snap.sah_kernel, scene_id);
}

void RebuildClaim::Finish() const {
  std::error_code ec;
  fs::remove(scene_.RebuildWanted(), ec);
}

}  // namespace srdh::service
