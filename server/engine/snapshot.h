// A scene's trees at one version, and how they are built: the unit the engine answers on and
// the store publishes. Nothing here knows files beyond the tree files it is handed, gRPC or
// HTTP.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/bvh/node.h"
#include "core/embree/embree_scene.h"
#include "core/scene/scene.h"
#include "core/trace/trace.h"
#include "engine/stats.h"

namespace srdh::service {

enum class KindLayout : uint8_t;  // engine/query_engine.h

/// One version of a scene's trees. Immutable once published: a query holds a shared_ptr to
/// it for its own duration; a rebuild publishes a new one with one atomic swap.
struct SceneSnapshot {
  std::shared_ptr<const Scene> scene;
  std::shared_ptr<const Bvh> sah;
  std::shared_ptr<const EmbreeScene> embree;
  std::shared_ptr<const Bvh> srdh;   ///< null until a rebuild has published one
  uint64_t version = 1;
  Kernel sah_kernel = Kernel::kFrontToBack;  ///< the SAH tree's best measured fixed order
  std::shared_ptr<const WideTree> sah_wide;   ///< the SAH tree collapsed under sah_kernel
  std::shared_ptr<const WideTree> srdh_wide;  ///< the SRDH tree collapsed (null until a rebuild)
  /// What TREE_AUTO answers with (never kAuto): Embree until a rebuild has timed the trees
  /// on the ray set, then the fastest.
  TreeId auto_tree = TreeId::kEmbree;
  /// The layout of the kind measured fastest, which TREE_AUTO answers on when a query names
  /// none (nullopt: the tree's default).
  std::optional<KindLayout> auto_layout;
  std::string auto_reason = "no ray set timed yet: Embree answers until the first rebuild measures the trees";
  std::vector<TreeTiming> timings;   ///< the measurements behind auto_tree
  double sah_build_ms = 0;
  std::shared_ptr<VersionStats> stats;
};

/// Asked while a scene loads: true stops the load (the call's deadline passed or its client
/// went away). Null: never.
using LoadCancel = std::function<bool()>;

/// `base` with the SRDH tree stored at `path` (its version, and the SAH tree's order it
/// names), both collapsed to wide trees; the auto choice is left to the caller.
absl::StatusOr<std::shared_ptr<SceneSnapshot>> WithStoredTree(const SceneSnapshot& base, const std::string& path, const std::string& id,
                                                              std::span<const Ray> rays = {});

/// The snapshot of a freshly loaded scene: SAH tree, Embree scene, at `version`. With
/// `sah_tree_path`, the SAH tree is read from that file when it is there and sound, and built
/// and written there otherwise.
absl::StatusOr<std::shared_ptr<SceneSnapshot>> MakeFirstSnapshot(std::shared_ptr<const Scene> scene, const std::string& sah_tree_path = "",
                                                                  const std::string& id = "", const LoadCancel& cancelled = nullptr, uint64_t version = 1);

/// Bytes a snapshot holds (scene, trees; Embree's BVH estimated like ours).
uint64_t SnapshotBytes(const SceneSnapshot& s);

/// Bytes the first snapshot of `scene` will hold, estimated before its trees are built.
uint64_t EstimateFirstSnapshotBytes(const Scene& scene);

}  // namespace srdh::service
