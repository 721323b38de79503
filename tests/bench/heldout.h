// srdh-experiment --held-out (heldout.cc).
#pragma once

#include <string>
#include <vector>

#include "core/bvh/bvh.h"
#include "core/bvh/wide.h"
#include "core/ray.h"
#include "core/scene/scene.h"
#include "core/srdh/srdh_builder.h"
#include "core/workload/view.h"

namespace srdh::bench {

/// The baseline every held-out figure is against, chosen on each ray set itself: the SAH tree
/// under each fixed order and larger-area-first, in binary steps and in wide8 nodes per ray.
class SahBaseline {
 public:
  explicit SahBaseline(const Bvh& sah);
  double BestSteps(const Scene& scene, const std::vector<Ray>& rays) const;
  double BestWideNodes(const Scene& scene, const std::vector<Ray>& rays) const;

 private:
  const Bvh& sah_;
  Bvh larger_;
  std::vector<Wide8Bvh> wides_;
};

/// The held-out sets every held-out figure uses: the view at `res`x`res` with light seed 2, and
/// the three moved cameras (seeds 3..; a move that would pass through geometry is shortened,
/// or skipped when even an eighth of it would). Names as heldout.md gives them.
std::vector<std::pair<std::string, std::vector<Ray>>> HeldOutSets(const Scene& scene, const Bvh& sah, const View& view, int res);

/// The SRDH tree (the server's defaults) built from every shadow ray of `view` at `res`x`res`,
/// seed 1: the all-rays tree a sparse training set is measured against.
Bvh AllRaysTree(const Scene& scene, const Bvh& sah, const View& view, int res, SrdhBuildStats* stats = nullptr);

/// Trains on a 16x16 pre-render of each scene's view and evaluates on other seeds, moved
/// cameras and a camera path; writes heldout.md, heldout.csv and staleness.csv into `out`.
int RunHeldOut(const std::vector<std::string>& scene_dirs, const std::string& out, int res, const std::string& command);

/// The wide collapse on the same sets: wide8 nodes per ray of the SRDH tree collapsed greedily
/// and for its training rays, against the SAH tree's best fixed order; writes heldout_wide.md/csv.
int RunHeldOutWide(const std::vector<std::string>& scene_dirs, const std::string& out, int res, const std::string& command);

/// Denser training sets from the same 16x16 pre-render (several light samples, a second
/// bounce's shadow rays) and a 32x32 one, judged on the held-out sets in binary steps and
/// wide8 nodes, with their build times; writes sparse_rays.md/csv.
int RunSparseRays(const std::vector<std::string>& scene_dirs, const std::string& out, int res, const std::string& command);

/// Whether the wide cost (exact nodes and leaf packs per ray) predicts the single-ray wide
/// kernel's time per ray: one least-squares fit across every scene; writes wide_cost_fit.md.
int RunWideCostFit(const std::vector<std::string>& scene_dirs, const std::string& out, int res, const std::string& command);

/// A rebuild's phases from a 16x16 pre-render against the SAH build, interleaved runs, medians,
/// with the silent subtrees built afresh and restricted from the SAH tree, and what each tree
/// costs on the view's rays at `res` (build_time.cc); writes build_time.md.
int RunBuildTime(const std::vector<std::string>& scene_dirs, const std::string& out, int repeats, int res, const std::string& command);

/// The default rebuild with and without the occluder split (occluders.cc): held-out binary steps,
/// wide8 nodes and leaf packs against the SAH tree's best fixed order, answers against the SAH
/// tree's, the rebuild's time against the SAH build; writes occluders.md.
int RunOccluders(const std::vector<std::string>& scene_dirs, const std::string& out, int repeats, int res, const std::string& command);

}  // namespace srdh::bench
