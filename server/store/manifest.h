// A stored scene's manifest.json: what an upload stored (its files and sizes, its main file),
// its name and default precision, and its identity across deletes (generation, first
// version). Parsed strictly: the store reads manifests that other replicas, older servers
// or a damaged disk wrote. Also the tombstones that carry a deleted scene's versions past
// its delete (docs/design.md, "The data directory").
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/trace/trace.h"
#include "store/layout.h"
#include "store/posix_file.h"

namespace srdh::service {

/// A file of an upload, as stored.
struct StoredFile {
  std::string path;
  uint64_t size = 0;
};

/// A stored scene's manifest.json: its name, main file and files.
struct Manifest {
  std::string name, main_file;
  std::vector<StoredFile> files;
  std::optional<Precision> precision;  ///< the scene's default precision, when its upload set one
  /// Which upload stored it: a random token made when the content is stored anew, so that a
  /// delete followed by an upload of the same content is seen by every replica as both.
  /// Empty in manifests written before it existed.
  std::string generation;
  /// The version its first tree serves as: above every version a deleted earlier
  /// generation of the same id served, so that a version never names two trees.
  uint64_t first_version = 1;
};
/// Parses a manifest, checking every field's type and every path; DATA_LOSS naming the
/// fault otherwise. `id` is the directory it was found in. Fields it does not know are
/// ignored (a newer server's manifest still loads).
absl::StatusOr<Manifest> ParseManifest(const std::string& text, const std::string& id);
/// A stored scene's manifest.json, read and parsed; `stamp`, if given, receives the file's
/// stamp (a poll re-reads it when that changes).
absl::StatusOr<Manifest> ReadManifest(const ScenePaths& scene, const std::string& id, FileStamp* stamp = nullptr);

/// The text of a manifest written now.
struct ManifestFields {
  std::string name, main_file;
  const std::vector<StoredFile>* files = nullptr;
  std::optional<Precision> precision;
  std::string generation;
  uint64_t first_version = 1;
};
std::string ManifestText(const std::string& id, const ManifestFields& m);
/// `text` with its default precision replaced (nullopt: removed), every other field kept as
/// it is; DATA_LOSS when it is not a JSON object.
absl::StatusOr<std::string> WithPrecision(const std::string& text, std::optional<Precision> p);

/// A new upload's generation: 16 random hex digits.
std::string NewGeneration();

/// What a repaired manifest keeps of the stored scene: its name, default precision,
/// generation and first version.
struct StoredIdentity {
  std::string name;
  std::optional<Precision> precision;
  std::string generation;
  uint64_t first_version = 1;
};
/// What can be read of a damaged manifest's generation and first version (a truncated
/// file keeps its first fields), so that a repair does not make every replica drop its copy.
void RecoverIdentity(const ScenePaths& scene, StoredIdentity* who);

/// The highest version a deleted generation of `id` served (0: none is recorded).
uint64_t TombstoneVersion(const StoreLayout& layout, const std::string& id);
/// Records `version` as that (tombstones/<id>, written atomically).
absl::Status WriteTombstone(const StoreLayout& layout, const std::string& id, uint64_t version);
/// Removes the record (the content is stored anew, its manifest carries the floor now).
void RemoveTombstone(const StoreLayout& layout, const std::string& id);

}  // namespace srdh::service
