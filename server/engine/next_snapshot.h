// The next snapshot of a scene: from the one answering now and a ray set, the SRDH tree built
// and collapsed, the SAH tree re-collapsed under its best fixed order, and TREE_AUTO timed.
// What a rebuild does between reading its rays and publishing (rebuild/rebuild.cc), and what
// the embedded library (client/local_tracer.h) does in its own background thread. And the
// one family that gives a snapshot its SRDH tree and its version: every snapshot the server
// or the embedded library publishes gets its version, and that version's counters
// (VersionStats), from SetVersion.
#pragma once

#include <atomic>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <vector>

#include "absl/status/statusor.h"
#include "core/ray.h"
#include "engine/snapshot.h"

namespace srdh::service {

struct NextSnapshotOptions {
  int threads = 0;              ///< the all-hits pass, the build and the evaluation; 0: all cores
  int rotate_passes = 4;        ///< SrdhBuildOptions::rotate_passes; 0: no rotations
  bool refine = true;           ///< SrdhBuildOptions::refine
  bool restrict_silent = false; ///< silent subtrees: the SAH tree restricted to them (SrdhBuildOptions::sah_tree)
  bool occluders = false;       ///< SrdhBuildOptions::occluders: the occluder split beside the planes
  bool wide_for_rays = true;    ///< the SRDH tree's wide layout collapsed for the ray set (WideTree::BuildForRays)
  /// Polled by the build, and between the phases: set, the call returns CANCELLED.
  const std::atomic<bool>* cancel = nullptr;
  /// Incremented by the triangles each finished leaf holds (SrdhBuildOptions::triangles_done).
  std::atomic<uint64_t>* triangles_done = nullptr;
  /// Called as each phase begins: kPhaseAllHits, kPhaseBuilding, kPhaseEvaluating
  /// (engine/stats_report.h). Null: none.
  std::function<void(int phase)> on_phase;
};

/// What the build measured. Filled as the phases end, so a caller reads what was measured
/// before a failure or a cancellation too.
struct NextSnapshotReport {
  double all_hits_ms = 0;
  double build_ms = 0;               ///< the SRDH build and both collapses
  uint64_t restricted_subtrees = 0;  ///< SrdhBuildStats::restricted_subtrees
  uint64_t sah_steps = 0;            ///< exact steps on the training rays: the SAH tree under its best fixed order
  uint64_t srdh_steps = 0;           ///< and the SRDH tree
  /// 1 - srdh_steps / sah_steps (0 without SAH steps).
  double PredictedStepReduction() const { return sah_steps ? 1.0 - double(srdh_steps) / sah_steps : 0.0; }
};

/// The one place a snapshot's version is set: `snap` serves as `version`, with counters of its
/// own for it (VersionStats), none counted yet. Called before the snapshot is published.
void SetVersion(SceneSnapshot& snap, uint64_t version);

/// An SRDH tree and its wide layout, and the SAH tree's fixed order that goes with it (with
/// the SAH tree's wide layout under that order, when it was collapsed anew).
struct SrdhTrees {
  Bvh srdh;
  WideTree srdh_wide;
  Kernel sah_kernel = Kernel::kFrontToBack;
  std::optional<WideTree> sah_wide;  ///< nullopt: base's stays
};

/// A copy of `base` answering with `trees` at `version` (SetVersion); the auto choice is
/// base's until the caller runs ChooseAutoTree.
std::shared_ptr<SceneSnapshot> WithSrdhTree(const SceneSnapshot& base, SrdhTrees trees, uint64_t version);

/// `base` with an SRDH tree built for `rays` (moved in: a server's ray set is large) (their hits found by AllHitsEmbree on base's
/// Embree scene), the wide trees collapsed and ChooseAutoTree run on `rays`, at base's version
/// with counters of its own: the caller sets the version it publishes (SetVersion). CANCELLED when `options.cancel` was set.
absl::StatusOr<std::shared_ptr<SceneSnapshot>> BuildNextSnapshot(const SceneSnapshot& base, std::vector<Ray> rays,
                                                                 const NextSnapshotOptions& options, NextSnapshotReport* report);

}  // namespace srdh::service
