// A snapshot's trees as WatchTree sends them to an attached client (docs/service.md,
// "Attached clients"; client/attached_tracer.h): with the client's own copy of the scene,
// everything it needs to answer exactly as the server does on that version.
//
// Format 1 (little-endian): "SRDHBND1", u32 format (1), u32 part count, then the parts, each
// u32 tag, u32 0, u64 length and its bytes, then the SHA-256 of everything before (64 hex
// digits). The parts, in this order:
//  - 'META': u64 version, i32 auto_tree (a srdh.v1.Tree value), i32 auto_layout (a KindLayout,
//    -1: none), u32 the SAH tree's order (Kernel), u32 0, u64 triangles, 64 bytes: the scene
//    digest (SceneDigest, hex), u32 the auto reason's length, u32 0, the reason (at most 4096);
//  - 'SAHT': the SAH tree as a tree file (core/bvh/tree_file.h, format 2, version 1, its order
//    field front-to-back as the store writes it: META's order is the one that applies);
//  - 'SAHW': the SAH tree's wide layout (below);
//  - 'SRDT' and 'SRDW': the SRDH tree's tree file (at the bundle's version) and wide layout,
//    both or neither.
// A wide layout: u32 width (4 or 8), i32 depth, u64 nodes, u64 packs, u64 leaves, u64
// triangles, u64 per-octant nodes, u64 hot rays, u64 hot stopped, 8 bytes: hot counts, then
// the nodes as WideNode<W> holds them, each pack's four triangle ids (u32; never vertices: a
// pack's corners are taken from the scene, as a tree file's leaves are), and the test-first
// set (8 * kMaxHotLeaves OccluderLeaf). The tree files carry their own checksums and every
// check of ReadTreeFile; a wide layout is checked by ValidateWide against the binary tree it
// was collapsed from, and its test-first set's references are checked in range.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/scene/scene.h"
#include "core/trace/trace.h"
#include "engine/snapshot.h"

namespace srdh::service {

/// The largest bundle a client accepts by default, and the most a server sends (4 GiB).
inline constexpr uint64_t kMaxTreeBundleBytes = uint64_t{1} << 32;

/// The SHA-256 (hex) of a scene as the engine answers on it: its frame, positions, indices and
/// alpha data. Equal digests: the same triangles, bit for bit.
std::string SceneDigest(const Scene& scene);

/// `snap` (of the scene whose id is `scene_id`) as a bundle.
std::vector<uint8_t> EncodeTreeBundle(const SceneSnapshot& snap, const std::string& scene_id);

/// A bundle decoded and checked.
struct DecodedBundle {
  uint64_t version = 0;
  TreeId auto_tree = TreeId::kEmbree;
  std::optional<KindLayout> auto_layout;
  std::string auto_reason;
  Kernel sah_kernel = Kernel::kFrontToBack;
  std::string sah_checksum;  ///< the SAH tree file's own checksum: the same SAH tree when equal
  Bvh sah;
  WideTree sah_wide;
  std::optional<Bvh> srdh;
  std::optional<WideTree> srdh_wide;
};

/// `bytes` decoded for `scene` (whose id is `scene_id`): DATA_LOSS naming the fault when the
/// bundle is truncated, fails its checksum or a tree file's, is for another scene, or holds a
/// tree or wide layout that is not valid over the scene's triangles (indices out of range, a
/// child box outside its parent's, deeper than the traversals allow, ...);
/// FAILED_PRECONDITION when `scene` is not the server's copy, bit for bit (the scene digest).
absl::StatusOr<DecodedBundle> DecodeTreeBundle(std::span<const uint8_t> bytes, const Scene& scene, const std::string& scene_id);

/// The snapshot a decoded bundle answers with, over `scene`. Embree's scene is built anew
/// unless `previous` holds the same SAH tree (then it and its Embree scene are kept).
absl::StatusOr<std::shared_ptr<SceneSnapshot>> SnapshotFromBundle(DecodedBundle b, std::shared_ptr<const Scene> scene,
                                                                  const SceneSnapshot* previous, const std::string& previous_sah_checksum);

}  // namespace srdh::service
