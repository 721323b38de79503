// A scene's rebuild across the replicas that share a data directory, as files in the
// scene's directory (docs/replicas.md, "One rebuild of a scene at a time, across replicas"):
//
//  1. request: asking for a rebuild writes rebuild.wanted (its job and replica), so that if
//     the replica dies or stops before it finishes, another takes the request over;
//  2. claim: the builder takes the scene's lease (replica/store_lease.h) before it reads
//     the merged ray set;
//  3. check: under the lease, a request already answered by a tree stored since it was made
//     (another replica built the scene) ends with that tree, and nothing is built twice;
//  4. store: the version record, then the tree, with a version above every stored one;
//  5. finish: rebuild.wanted removed while the lease is still held.
//
// A request whose lease no one holds is orphaned: its requester is gone, and a poll
// (server/rebuild/store_poller.h) takes it over. Versions, not file times, say what is newer:
// the replicas' clocks and the store's need not agree.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "engine/snapshot.h"
#include "replica/store_lease.h"
#include "store/layout.h"

namespace srdh::service {

class RebuildClaim {
 public:
  RebuildClaim(RebuildClaim&&) noexcept = default;
  RebuildClaim& operator=(RebuildClaim&&) = delete;

  // Without the lease.

  /// Writes the request for job `job_id` of `replica` (atomically).
  static absl::Status Request(const ScenePaths& scene, const std::string& job_id, const std::string& replica);
  /// The version of the scene's stored SRDH tree now; 0 when there is none (or it is refused).
  /// A job keeps the one from its request for Check.
  static uint64_t StoredVersion(const ScenePaths& scene);
  /// A request is outstanding and no one holds the scene's lease: its requester is gone.
  static bool Orphaned(const ScenePaths& scene);
  /// Answers a request that can never run (too few rays), so that no poll takes it over again.
  static void Drop(const ScenePaths& scene);

  /// Claims the scene for job `job_id` of `replica`: nullopt while another holds its lease
  /// (Holder says who). An error when the lease cannot be opened (the scene was deleted).
  static absl::StatusOr<std::optional<RebuildClaim>> TryClaim(const ScenePaths& scene, const std::string& replica, const std::string& job_id);
  /// Who holds the scene's lease (its holder's text, "replica R job J"); empty if unknown.
  static std::string Holder(const ScenePaths& scene);

  // Under the lease.

  /// The request is answered (no rebuild.wanted) and the store holds a tree newer than
  /// `stored_at_request`, the StoredVersion when the job was asked for: another replica
  /// built the scene since, and that tree answers.
  bool BuiltSince(uint64_t stored_at_request) const;
  /// No request is outstanding: another replica finished it (a takeover has nothing to do).
  bool Answered() const;
  /// The highest version the scene's tree has had: its file's (when the checksum holds) and
  /// its version record's, so that a damaged or lost tree file never takes versions back.
  /// What could not be read is named in `unread`.
  uint64_t HighestVersion(std::vector<std::string>* unread = nullptr) const;
  /// Records `version` as the highest written: first, since the record must never be below
  /// the stored tree.
  absl::Status RecordVersion(uint64_t version) const;
  /// Writes the snapshot's SRDH tree, with its version, as the scene's stored tree.
  absl::Status StoreTree(const std::string& scene_id, const SceneSnapshot& snap) const;
  /// Answers the request (removes rebuild.wanted).
  void Finish() const;

 private:
  RebuildClaim(ScenePaths scene, StoreLease lease) : scene_(std::move(scene)), lease_(std::move(lease)) {}
  ScenePaths scene_;
  StoreLease lease_;
};

}  // namespace srdh::service
