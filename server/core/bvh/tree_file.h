// Trees on disk: a rebuild's SRDH tree written into the store with its version, so that a
// restart (or, later, another replica) loads it instead of rebuilding. The file holds the
// nodes and the leaves' triangle ids, never vertices: a loaded tree takes its triangles from
// the scene it is loaded for, and is validated against it (structure, ranges, boxes).
//
// Format (little-endian): "SRDHTRE1", u32 format (1), u32 the SAH tree's order (Kernel),
// u64 version, u64 node count, u64 leaf triangle count, i32 depth, u32 0, 64 bytes: the scene
// id (hex), then the nodes (32 bytes each), the triangle ids (u32 each), and the SHA-256 of
// everything before it (32 bytes, hex-decoded).
#pragma once

#include <cstdint>
#include <string>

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

/// Writes `tree` to `path` atomically (temp file, fsync, rename).
absl::Status WriteTreeFile(const std::string& path, const Bvh& tree, uint64_t version, Kernel sah_kernel,
                           const std::string& scene_id);

/// Reads a tree file for `scene` (whose id is `scene_id`). DATA_LOSS naming the fault when the
/// file is truncated, oversized for the scene, fails its checksum, is for another scene, or
/// does not describe a valid tree over the scene's triangles.
absl::StatusOr<StoredTree> ReadTreeFile(const std::string& path, const Scene& scene, const std::string& scene_id);

/// The version in a tree file's header, without reading or checking the rest (whether a
/// replica's poll has a newer tree to load). NOT_FOUND when there is no file.
absl::StatusOr<uint64_t> ReadTreeFileVersion(const std::string& path);

}  // namespace srdh
