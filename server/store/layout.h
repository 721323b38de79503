// Every path in a data directory (--data-dir), in one place. The layout is documented in
// docs/design.md ("The data directory"); nothing else in the store, the replicas or the
// rebuilds joins a path of its own. Names that come from outside (a scene id from a client,
// a replica name from a flag or another replica's file) are checked here too: one that is
// not a valid name never becomes a path outside the data directory.
#pragma once

#include <cstdint>
#include <string>

namespace srdh::service {

/// File names in a scene's directory.
inline constexpr const char* kManifestFile = "manifest.json";
/// A scene's newest SRDH tree (core/bvh/tree_file.h); beside it, <tree>.version records the
/// highest version written (core/bvh/tree_file.h names that file).
inline constexpr const char* kTreeFile = "srdh.tree";
/// Its SAH tree, in the same format.
inline constexpr const char* kSahTreeFile = "sah.tree";
/// A rebuild asked for and not finished, and the lease of its builder (server/replica/).
inline constexpr const char* kRebuildWanted = "rebuild.wanted";
inline constexpr const char* kRebuildLease = "rebuild.lease";
/// Where a deleted scene's highest version is kept (data/tombstones/<id>), so that the
/// same content stored again continues above it.
inline constexpr const char* kTombstones = "tombstones";
/// The two files of a raw-triangle upload.
inline constexpr const char* kRawPositions = "positions.f32";
inline constexpr const char* kRawIndices = "indices.u32";

/// A directory name that can be a scene id: 64 lowercase hex digits. Anything else never
/// reaches the file system (an id from a client is a path component).
bool IsSceneIdName(const std::string& id);
/// Whether `name` may name a replica: 1-64 of [A-Za-z0-9._-], not starting with '.'.
bool ValidReplicaName(const std::string& name);
/// A relative path that stays inside an upload: no absolute paths, no "..", no empties.
bool SafeRelativePath(const std::string& p);

/// One scene's directory (scenes/<id>/), or an upload being staged, which has the same
/// shape until it is renamed into place.
class ScenePaths {
 public:
  explicit ScenePaths(std::string dir) : dir_(std::move(dir)) {}
  const std::string& dir() const { return dir_; }
  /// files/: the upload as sent.
  std::string Files() const;
  /// files/<rel>, where `rel` is a path the manifest or the upload's header gave (checked
  /// by SafeRelativePath when they were read; one that fails it is found nowhere).
  std::string File(const std::string& rel) const;
  std::string Manifest() const;
  std::string SahTree() const;
  std::string SrdhTree() const;
  /// rays/: each replica's part of the ray set.
  std::string RayParts() const;
  /// rays/<replica>.rays and rays/<replica>.seen (how many rays that replica was sent).
  std::string Part(const std::string& replica) const;
  std::string PartSeen(const std::string& replica) const;
  std::string RebuildWanted() const;
  std::string RebuildLease() const;

 private:
  std::string dir_;
};

class StoreLayout {
 public:
  explicit StoreLayout(std::string data_dir) : root_(std::move(data_dir)) {}
  const std::string& root() const { return root_; }

  /// scenes/, and scenes/<id>/ for a valid id (another name gives a path inside scenes/
  /// that no scene can have, so that it is found nowhere).
  std::string Scenes() const;
  ScenePaths Scene(const std::string& id) const;
  /// staging/, staging/<replica>/ (that replica's uploads in progress and deletions on their
  /// way out), and in it upload-<n>/ and deleted-<id>-<n>.
  std::string Staging() const;
  std::string StagingOf(const std::string& replica) const;
  ScenePaths Upload(const std::string& replica, uint64_t n) const;
  std::string Trash(const std::string& replica, const std::string& id, uint64_t n) const;
  /// replicas/, and replicas/<replica>.lock, held while a server runs as that replica.
  std::string Replicas() const;
  std::string ReplicaLock(const std::string& replica) const;
  /// tombstones/ and tombstones/<id>.
  std::string Tombstones() const;
  std::string Tombstone(const std::string& id) const;

 private:
  std::string root_;
};

}  // namespace srdh::service
