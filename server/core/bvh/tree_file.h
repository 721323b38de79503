// Trees on disk: a rebuild's SRDH tree written into the store with its version, so that a
// restart (or, later, another replica) loads it instead of rebuilding. The file holds the
// nodes and the leaves' triangle ids, never vertices: a loaded tree takes its triangles from
// the scene it is loaded for, and is validated against it (structure, ranges, boxes).
//
// Format 2 (little-endian): "SRDHTRE2", u32 format (2), u32 the SAH tree's order (Kernel),
// u64 version, u64 node count, u64 leaf triangle count, i32 depth, u32 0, 64 bytes: the scene
// id (hex), 64 bytes: the SHA-256 of the 112 bytes before them (hex digits), then the nodes
// (32 bytes each), the triangle ids (u32 each), and the SHA-256 of everything before it (64
// hex digits). The header's own checksum lets a version be read (ReadTreeFileVersion) without
// reading the whole file, and never a damaged one.
//
// Format 1 ("SRDHTRE1": the same 112-byte header without its checksum) is refused: its tree is
// rebuilt. Its whole-file checksum covers its header too, so RecoverTreeFileVersion still reads
// its version, which the next tree's must exceed.
//
// Versions: 1 is the SAH tree; a tree's version is never 0 nor 2^64 - 1 (it leaves no next).
// Beside a scene's SRDH tree, a version record (WriteTreeVersionRecord) keeps the highest
// version written, so that a tree file lost or damaged does not take the versions back.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/bvh/kernel.h"
#include "core/scene/scene.h"

namespace srdh {

struct StoredTree {
  Bvh bvh;
  uint64_t version = 0;
  Kernel sah_kernel = Kernel::kFrontToBack;  ///< the order the SAH tree answered under
};

/// A tree file's bytes (format 2), as WriteTreeFile writes them: what WatchTree sends an
/// attached client inside its tree bundle (engine/tree_bundle.h).
std::vector<uint8_t> EncodeTreeFile(const Bvh& tree, uint64_t version, Kernel sah_kernel, const std::string& scene_id);

/// Tree file bytes decoded for `scene`, with every check and error of ReadTreeFile.
absl::StatusOr<StoredTree> DecodeTreeFile(std::span<const uint8_t> bytes, const Scene& scene, const std::string& scene_id);

/// Writes `tree` to `path` atomically (temp file, fsync, rename), in format 2.
absl::Status WriteTreeFile(const std::string& path, const Bvh& tree, uint64_t version, Kernel sah_kernel,
                           const std::string& scene_id);

/// Reads a tree file for `scene` (whose id is `scene_id`). DATA_LOSS naming the fault when the
/// file is truncated, of format 1, fails either checksum, is oversized for the scene, is for
/// another scene, carries version 0 or 2^64 - 1, or does not describe a valid tree over the
/// scene's triangles.
absl::StatusOr<StoredTree> ReadTreeFile(const std::string& path, const Scene& scene, const std::string& scene_id);

/// The version in a tree file's header, its header checksum checked, without reading the rest
/// (whether a replica's poll has a newer tree to load). NOT_FOUND when there is no file;
/// DATA_LOSS when the header is damaged, of format 1, or not a tree file's.
absl::StatusOr<uint64_t> ReadTreeFileVersion(const std::string& path);

/// The version of a tree file whose checksum holds, format 1 or 2: what the next tree's
/// version must exceed. Format 2 reads the header only; format 1 (whose header is covered
/// only by the whole file's checksum) reads the whole file. Errors as ReadTreeFileVersion.
absl::StatusOr<uint64_t> RecoverTreeFileVersion(const std::string& path);

/// The version record of the tree file at `tree_path` (at TreeVersionRecordPath): the highest
/// version written there. Written atomically, with its own checksum.
std::string TreeVersionRecordPath(const std::string& tree_path);
absl::Status WriteTreeVersionRecord(const std::string& tree_path, uint64_t version);
/// NOT_FOUND when there is none; DATA_LOSS when it is damaged.
absl::StatusOr<uint64_t> ReadTreeVersionRecord(const std::string& tree_path);

/// The highest version the tree at `tree_path` is known to have had: the tree file's (when
/// its checksum holds: RecoverTreeFileVersion) and its version record's, 0 when neither
/// says. What could not be read (a damaged file or record) is described in `notes`.
uint64_t HighestTreeVersion(const std::string& tree_path, std::vector<std::string>* notes = nullptr);

}  // namespace srdh
