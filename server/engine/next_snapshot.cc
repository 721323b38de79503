#include "engine/next_snapshot.h"

#include <chrono>
#include <vector>

#include "core/srdh/ray_set.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"
#include "engine/query_engine.h"
#include "engine/stats_report.h"

namespace srdh::service {
namespace {

bool Cancelled(const NextSnapshotOptions& o) { return o.cancel && o.cancel->load(); }

void Phase(const NextSnapshotOptions& o, int phase) {
  if (o.on_phase) o.on_phase(phase);
}

/// The builder's options: the rebuild's, the SAH tree's best fixed order for the silent
/// subtrees (or larger-area-first, whichever is cheaper on the rays).
SrdhBuildOptions BuildOptions(const SceneSnapshot& base, std::span<const Ray> rays, const NextSnapshotOptions& o) {
  SrdhBuildOptions bo;
  bo.threads = o.threads;
  bo.cancel = o.cancel;
  bo.triangles_done = o.triangles_done;
  bo.rotate = o.rotate_passes > 0;
  bo.rotate_passes = o.rotate_passes;
  bo.refine = o.refine;
  bo.occluders = o.occluders;
  ChooseFallbackOrder(*base.sah, *base.scene, rays, &bo, o.threads);
  if (o.restrict_silent) bo.sah_tree = base.sah.get();  // base holds it past the build
  return bo;
}

/// `base` with the SRDH tree built and both wide trees collapsed, into `next`.
absl::Status BuildTrees(const SceneSnapshot& base, std::shared_ptr<SceneSnapshot>* next, const RaySet& set, const SrdhBuildOptions& bo, const NextSnapshotOptions& o,
                        NextSnapshotReport* report) {
  auto t = std::chrono::steady_clock::now();
  SrdhBuildStats st;
  absl::StatusOr<Bvh> srdh = BuildSrdhBvh(*base.scene, set, bo, &st);
  if (!srdh.ok()) return srdh.status();
  // The SRDH tree collapsed keeping its order (for the ray set, unless wide_for_rays is off),
  // and the SAH tree re-collapsed under its best fixed order.
  absl::StatusOr<WideTree> srdh_wide =
      WideTree::BuildForRays(*srdh, Kernel::kStored, *base.scene, o.wide_for_rays ? std::span<const Ray>(set.rays) : std::span<const Ray>());
  if (!srdh_wide.ok()) return srdh_wide.status();
  absl::StatusOr<WideTree> sah_wide = WideTree::Build(*base.sah, bo.fallback_kernel);
  if (!sah_wide.ok()) return sah_wide.status();
  report->build_ms = MsSince(t);
  report->restricted_subtrees = st.restricted_subtrees;
  *next = WithSrdhTree(base, {std::move(*srdh), std::move(*srdh_wide), bo.fallback_kernel, std::move(*sah_wide)}, base.version);
  return absl::OkStatus();
}

}  // namespace

void SetVersion(SceneSnapshot& snap, uint64_t version) {
  snap.version = version;
  snap.stats = std::make_shared<VersionStats>(version);
}

std::shared_ptr<SceneSnapshot> WithSrdhTree(const SceneSnapshot& base, SrdhTrees trees, uint64_t version) {
  auto next = std::make_shared<SceneSnapshot>(base);
  next->srdh = std::make_shared<const Bvh>(std::move(trees.srdh));
  next->srdh_wide = std::make_shared<const WideTree>(std::move(trees.srdh_wide));
  next->sah_kernel = trees.sah_kernel;
  if (trees.sah_wide) next->sah_wide = std::make_shared<const WideTree>(std::move(*trees.sah_wide));
  SetVersion(*next, version);
  return next;
}

absl::StatusOr<std::shared_ptr<SceneSnapshot>> BuildNextSnapshot(const SceneSnapshot& base, std::vector<Ray> rays,
                                                                 const NextSnapshotOptions& o, NextSnapshotReport* report) {
  NextSnapshotReport ignored;
  if (!report) report = &ignored;
  Phase(o, kPhaseAllHits);
  RaySet set;
  set.rays = std::move(rays);
  auto t = std::chrono::steady_clock::now();
  absl::StatusOr<RayHits> hits = AllHitsEmbree(*base.embree, set.rays, {.threads = o.threads});
  if (!hits.ok()) return hits.status();
  set.hits = std::move(*hits);
  report->all_hits_ms = MsSince(t);
  if (Cancelled(o)) return absl::CancelledError("cancelled after the all-hits pass");
  Phase(o, kPhaseBuilding);
  const SrdhBuildOptions bo = BuildOptions(base, set.rays, o);
  std::shared_ptr<SceneSnapshot> next;
  if (absl::Status s = BuildTrees(base, &next, set, bo, o, report); !s.ok()) return s;
  Phase(o, kPhaseEvaluating);
  // Predicted gain: exact steps on the training rays, SRDH against the best SAH order.
  std::vector<uint8_t> occ(set.rays.size());
  report->sah_steps =
      TraceOccluded(*base.sah, *base.scene, set.rays, {.kernel = bo.fallback_kernel, .threads = o.threads}, occ.data()).counters.traversal_steps;
  report->srdh_steps =
      TraceOccluded(*next->srdh, *base.scene, set.rays, {.kernel = Kernel::kStored, .threads = o.threads}, occ.data()).counters.traversal_steps;
  if (Cancelled(o)) return absl::CancelledError("cancelled after the evaluation");
  ChooseAutoTree(*next, set.rays);
  return next;
}

}  // namespace srdh::service
