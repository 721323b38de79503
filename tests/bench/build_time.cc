// srdh-experiment --build-time: what a rebuild from a 16x16 pre-render costs against the SAH
// build, phase by phase, in interleaved runs (SAH build, then the whole SRDH pipeline, per
// repeat) so that both see the same machine; medians over the repeats.
#include "heldout.h"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>

#include "absl/strings/str_format.h"
#include "bench_util.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/embree/embree_scene.h"
#include "core/scene/loaders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"
#include "core/workload/shadow_rays.h"

namespace srdh::bench {
namespace {

namespace fs = std::filesystem;

/// One scene's phases under one way of making the silent subtrees, ms, one entry per repeat;
/// and what the tree costs on rays it never saw.
struct BuildRow {
  std::string scene, silent;
  size_t triangles = 0, rays = 0;
  std::vector<double> sah, all_hits, fallback, srdh, refine, reach, treelets, emit, reorder, collapse, total, ratio;
  bool kept_greedy = false;
  double binary = 0, wide = 0;  ///< held out: steps and wide8 nodes per ray against the SAH tree's best fixed order
};


bool RunSceneBuild(const std::string& dir, int repeats, int res, std::vector<BuildRow>* rows) {
  const std::string name = fs::path(dir).filename().string();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) return false;
  std::fprintf(stderr, "srdh-experiment --build-time: %s\n", name.c_str());
  auto embree = *EmbreeScene::Create(*scene, {.robust = true, .context_filter = true});
  Bvh first = *BuildSahBvh(*scene, {});  // a warm-up: the first build also pays for the process's first page faults
  std::vector<Ray> rays = GenerateShadowRays(*scene, first, *view, {.resolution = 16, .seed = 7})->rays;
  BuildRow fresh, restricted;
  fresh.silent = "fresh", restricted.silent = "restrict";
  for (BuildRow* r : {&fresh, &restricted}) r->scene = name, r->triangles = scene->TriangleCount(), r->rays = rays.size();
  Bvh trees[2];
  Wide8Bvh wides[2];
  for (int i = 0; i < repeats; ++i) {
    double sah_ms = 0;
    Bvh sah = *BuildSahBvh(*scene, {}, &sah_ms);
    for (int v = 0; v < 2; ++v) {
      BuildRow* row = v ? &restricted : &fresh;
      auto t0 = std::chrono::steady_clock::now();
      RaySet train;
      train.rays = rays;
      train.hits = *AllHitsEmbree(*embree, train.rays);
      auto t1 = std::chrono::steady_clock::now();
      SrdhBuildOptions o;
      ChooseFallbackOrder(sah, *scene, train.rays, &o);
      if (v) o.sah_tree = &sah;
      auto t2 = std::chrono::steady_clock::now();
      SrdhBuildStats st;
      trees[v] = *BuildSrdhBvh(*scene, train, o, &st);
      auto t3 = std::chrono::steady_clock::now();
      CollapseForRaysStats cs;
      wides[v] = *CollapseBvhForRays<8>(trees[v], Kernel::kStored, *scene, train.rays, {}, &cs);
      auto t4 = std::chrono::steady_clock::now();
      row->sah.push_back(sah_ms);
      row->all_hits.push_back(MsBetween(t0, t1));
      row->fallback.push_back(MsBetween(t1, t2));
      row->srdh.push_back(MsBetween(t2, t3) - st.refine_ms);
      row->refine.push_back(st.refine_ms);
      row->reach.push_back(cs.reach_ms);
      row->treelets.push_back(cs.treelets_ms);
      row->emit.push_back(cs.emit_ms);
      row->reorder.push_back(cs.reorder_ms);
      row->collapse.push_back(MsBetween(t3, t4));
      row->total.push_back(MsBetween(t0, t4));
      row->ratio.push_back(MsBetween(t0, t4) / sah_ms);
      row->kept_greedy = cs.kept_greedy;
    }
  }
  // Rays the trees never saw: the view at --res, another seed.
  std::vector<Ray> eval = GenerateShadowRays(*scene, first, *view, {.resolution = res, .seed = 2})->rays;
  const SahBaseline baseline(first);
  const double best_steps = baseline.BestSteps(*scene, eval), best_nodes = baseline.BestWideNodes(*scene, eval);
  for (int v = 0; v < 2; ++v) {
    BuildRow* row = v ? &restricted : &fresh;
    std::vector<uint8_t> occ(eval.size());
    const double n = std::max<size_t>(1, eval.size());
    row->binary = TraceOccluded(trees[v], *scene, eval, {.kernel = Kernel::kStored}, occ.data()).counters.traversal_steps / n / best_steps - 1;
    row->wide = WideCost(wides[v], *scene, eval).nodes_visited / n / best_nodes - 1;
  }
  rows->push_back(std::move(fresh));
  rows->push_back(std::move(restricted));
  return true;
}

void WriteBuild(const std::string& out, const std::vector<BuildRow>& rows, int repeats, int res, const std::string& command) {
  std::ofstream md(fs::path(out) / "build_time.md");
  md << "Command: `" << command << "`\n\n"
     << "Per scene, " << repeats << " interleaved runs of: the SAH build (Embree's builder and our node layout), then a rebuild "
     << "from the view's 16x16 pre-render (seed 7; the pre-render itself not counted): the training rays' all-hits (Embree), "
     << "the fallback order, the SRDH build, its rotations and order refinement, and the wide8 collapse for the rays "
     << "(reach counts, both sets of treelets judged, the chosen tree written, its orders chosen again). Threads: the "
     << "builders' default (every core). Medians, ms; `x SAH`: the median of each run's total over that run's SAH build "
     << ""
     << "(min-max in brackets). `silent`: the subtrees no training ray reaches built afresh (the default) or restricted from the "
     << "SAH tree (`--srdh-silent restrict`). `held out`: on the view's shadow rays at " << res << "x" << res << " (seed 2, never "
     << "seen), binary steps and wide8 nodes per ray against the SAH tree's best fixed order (the four kernels and larger-area-first, "
     << "binary and wide8 each).\n\n"
     << "| scene | silent | triangles | rays | SAH | all hits | fallback | SRDH build | rotations + refine | collapse (reach / treelets / "
        "emit / reorder) | total | **x SAH** | held out: steps / wide8 nodes |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|\n";
  for (const BuildRow& r : rows) {
    auto lo = *std::min_element(r.ratio.begin(), r.ratio.end()), hi = *std::max_element(r.ratio.begin(), r.ratio.end());
    md << absl::StrFormat("| %s | %s | %zu | %zu | %.1f | %.1f | %.1f | %.1f | %.1f | %.1f (%.1f / %.1f / %.1f / %.1f)%s | %.1f | **%.2f** (%.2f-%.2f) | %+.1f%% / %+.1f%% |\n",
                          r.scene, r.silent, r.triangles, r.rays, Median(r.sah), Median(r.all_hits), Median(r.fallback), Median(r.srdh),
                          Median(r.refine), Median(r.collapse), Median(r.reach), Median(r.treelets), Median(r.emit),
                          Median(r.reorder), r.kept_greedy ? ", greedy kept" : "", Median(r.total), Median(r.ratio), lo, hi,
                          100 * r.binary, 100 * r.wide);
  }
}

}  // namespace

int RunBuildTime(const std::vector<std::string>& dirs, const std::string& out, int repeats, int res, const std::string& command) {
  std::vector<BuildRow> rows;
  repeats = std::max(1, repeats);
  for (const std::string& d : dirs) {
    RunSceneBuild(d, repeats, res, &rows);
    WriteBuild(out, rows, repeats, res, command);
  }
  std::printf("%s\n", (fs::path(out) / "build_time.md").string().c_str());
  return 0;
}

}  // namespace srdh::bench
