// srdh-experiment: the paper's experiment (Feltman et al., HPG 2012) on real scenes.
// For each scene: traversal steps per shadow ray for the SAH tree under every fixed order,
// the oracle bound on that tree, the SRDH tree trained on all evaluated rays and on
// pre-render ray sets of 8^2 .. 128^2 pixels; build times, memory, and single-core rays/s
// against Embree. Writes results.md, results.csv, curve.csv and per-pixel step maps.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "absl/strings/str_format.h"
#include "core/bvh/oracle.h"
#include "core/bvh/sah_builder.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"
#include "bench_util.h"
#include "heldout.h"

namespace {

using namespace srdh;
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

using bench::Median;

const int kPreRenders[] = {8, 16, 32, 64, 128};

struct CurvePoint {
  int res;
  size_t rays;
  double steps, all_hits_ms, srdh_ms;
};

struct SceneResult {
  std::string name;
  size_t triangles = 0, rays = 0;
  int res = 0;
  double occluded = 0;
  std::map<std::string, double> steps;  // method -> steps per ray
  double sah_ms = 0, all_hits_ms = 0, all_hits_ours_ms = 0, srdh_ms = 0, srdh_area_ms = 0;
  size_t sah_bytes = 0, srdh_bytes = 0, hits = 0;
  double rays_s_sah = 0, rays_s_srdh = 0, rays_s_embree1 = 0, rays_s_embree1m = 0;
  std::string best_sah;
  std::vector<CurvePoint> curve;

  double BestSah() const { return steps.at(best_sah); }
};

class Experiment {
 public:
  Experiment(std::string out, int res, int repeats) : out_(std::move(out)), res_(res), repeats_(repeats) {}

  bool Run(const std::string& dir, bool heatmap, SceneResult* r) {
    r->name = fs::path(dir).filename().string();
    Note(r->name + ": loading");
    absl::StatusOr<Scene> scene = LoadScene(dir);
    absl::StatusOr<View> view = LoadView(dir + "/view.json");
    if (!scene.ok() || !view.ok()) {
      std::fprintf(stderr, "%s: %s\n", r->name.c_str(), std::string((scene.ok() ? view.status() : scene.status()).message()).c_str());
      return false;
    }
    r->triangles = scene->TriangleCount();
    std::vector<double> sah_ms;
    Bvh sah;
    for (int i = 0; i < repeats_; ++i) {
      double ms;
      sah = *BuildSahBvh(*scene, {}, &ms);
      sah_ms.push_back(ms);
    }
    r->sah_ms = Median(sah_ms);
    r->sah_bytes = sah.MemoryBytes();
    auto embree = *EmbreeScene::Create(*scene, {.robust = true, .context_filter = true});
    Note(absl::StrFormat("%s: %dx%d view rays", r->name, res_, res_));
    ShadowRaySet eval = *GenerateShadowRays(*scene, sah, *view, {.resolution = res_});
    r->res = res_;
    r->rays = eval.rays.size();
    std::vector<uint8_t> occ(eval.rays.size());
    std::vector<uint32_t> sah_steps(eval.rays.size()), srdh_steps(eval.rays.size());

    // The SAH tree under every fixed order, and the oracle on it.
    const std::pair<const char*, Kernel> orders[] = {
        {"random", Kernel::kRandom}, {"front-to-back", Kernel::kFrontToBack}, {"back-to-front", Kernel::kBackToFront},
        {"left-first", Kernel::kLeftFirst}, {"right-first", Kernel::kRightFirst}};
    for (const auto& [name, k] : orders) {
      TraceStats s = TraceOccluded(sah, *scene, eval.rays, {.kernel = k}, occ.data());
      r->steps[name] = double(s.counters.traversal_steps) / s.rays;
      r->occluded = double(s.occluded) / s.rays;
    }
    Bvh larger = LargerAreaFirst(sah);
    r->steps["larger-area-first"] =
        double(TraceOccluded(larger, *scene, eval.rays, {.kernel = Kernel::kStored}, occ.data()).counters.traversal_steps) / r->rays;
    r->best_sah = "front-to-back";
    for (const char* m : {"random", "front-to-back", "back-to-front", "left-first", "right-first", "larger-area-first"})
      if (r->steps[m] < r->steps[r->best_sah]) r->best_sah = m;
    Note(r->name + ": oracle");
    r->steps["oracle"] = double(OracleSteps(sah, *scene, eval.rays)) / r->rays;

    // SRDH trained on everything it is evaluated on (the paper's best case).
    Note(r->name + ": all-hits and SRDH on all rays");
    auto t0 = Clock::now();
    RaySet all;
    all.rays = eval.rays;
    all.hits = *AllHits(sah, *scene, all.rays);
    r->all_hits_ours_ms = MsSince(t0);
    t0 = Clock::now();
    all.hits = *AllHitsEmbree(*embree, all.rays);
    r->all_hits_ms = MsSince(t0);
    r->hits = all.hits.triangles.size();
    SrdhBuildOptions bo = PaperBuildOptions();  // the paper's experiment; heldout.cc has the defaults
    bo.fallback_kernel = BestSahKernel(sah, *scene, all.rays);
    SrdhBuildStats st;
    Bvh srdh = *BuildSrdhBvh(*scene, all, bo, &st);
    r->srdh_ms = st.build_ms;
    r->srdh_bytes = srdh.MemoryBytes();
    r->steps["srdh-all"] = double(TraceOccluded(srdh, *scene, eval.rays, {.kernel = Kernel::kStored}, occ.data(),
                                                srdh_steps.data()).counters.traversal_steps) / r->rays;
    SrdhBuildOptions all_kernels = bo;
    all_kernels.kernels = SrdhBuildOptions::KernelSet::kAll;
    Bvh srdh4 = *BuildSrdhBvh(*scene, all, all_kernels);
    r->steps["srdh-all-4-kernels"] =
        double(TraceOccluded(srdh4, *scene, eval.rays, {.kernel = Kernel::kStored}, occ.data()).counters.traversal_steps) / r->rays;
    all = RaySet();  // free the hits before the next builds

    // Pre-render ray sets: the speed-for-accuracy curve.
    for (int pre : kPreRenders) {
      Note(absl::StrFormat("%s: SRDH from a %dx%d pre-render", r->name, pre, pre));
      RaySet set;
      set.rays = GenerateShadowRays(*scene, sah, *view, {.resolution = pre, .seed = 7})->rays;
      auto t = Clock::now();
      set.hits = *AllHitsEmbree(*embree, set.rays);
      double hits_ms = MsSince(t);
      SrdhBuildOptions po = PaperBuildOptions();
      po.fallback_kernel = BestSahKernel(sah, *scene, set.rays);
      SrdhBuildStats ps;
      Bvh tree = *BuildSrdhBvh(*scene, set, po, &ps);
      double steps = double(TraceOccluded(tree, *scene, eval.rays, {.kernel = Kernel::kStored}, occ.data()).counters.traversal_steps) / r->rays;
      r->curve.push_back({pre, set.rays.size(), steps, hits_ms, ps.build_ms});
      r->steps[absl::StrFormat("srdh-%d", pre)] = steps;
      if (pre == 16) {
        po.miss_weight = SrdhBuildOptions::MissWeight::kAreaRatio;
        Bvh area = *BuildSrdhBvh(*scene, set, po, &ps);
        r->srdh_area_ms = ps.build_ms;
        r->steps["srdh-16-area"] = double(TraceOccluded(area, *scene, eval.rays, {.kernel = Kernel::kStored}, occ.data()).counters.traversal_steps) / r->rays;
      }
    }

    // Wall-clock rays/s on one core, the same rays for every tree, medians.
    Note(r->name + ": timing");
    Kernel best_kernel = r->best_sah == "back-to-front" ? Kernel::kBackToFront
                         : r->best_sah == "left-first"  ? Kernel::kLeftFirst
                         : r->best_sah == "right-first" ? Kernel::kRightFirst
                                                        : Kernel::kFrontToBack;
    const Bvh& best_tree = r->best_sah == "larger-area-first" ? larger : sah;
    if (r->best_sah == "larger-area-first") best_kernel = Kernel::kStored;
    std::vector<double> a, b, c, d;
    for (int i = 0; i < repeats_; ++i) {
      a.push_back(r->rays / TraceOccluded(best_tree, *scene, eval.rays, {.kernel = best_kernel, .threads = 1}, occ.data()).seconds);
      b.push_back(r->rays / TraceOccluded(srdh, *scene, eval.rays, {.kernel = Kernel::kStored, .threads = 1}, occ.data()).seconds);
      c.push_back(r->rays / TraceOccludedEmbree(*embree, eval.rays, EmbreeVariant::kOccluded1, 1, occ.data()).seconds);
      d.push_back(r->rays / TraceOccludedEmbree(*embree, eval.rays, EmbreeVariant::kOccluded1M, 1, occ.data()).seconds);
    }
    r->rays_s_sah = Median(a), r->rays_s_srdh = Median(b), r->rays_s_embree1 = Median(c), r->rays_s_embree1m = Median(d);

    if (heatmap) {
      TraceOccluded(best_tree, *scene, eval.rays, {.kernel = best_kernel}, occ.data(), sah_steps.data());
      WriteStepMap(r->name + "_sah.dat", eval, sah_steps);
      WriteStepMap(r->name + "_srdh.dat", eval, srdh_steps);
    }
    return true;
  }

  /// Mean steps per shadow ray of each pixel, as a gnuplot matrix (row 0 = top of the image).
  void WriteStepMap(const std::string& file, const ShadowRaySet& set, const std::vector<uint32_t>& steps) const {
    int res = set.resolution;
    std::vector<double> sum(size_t(res) * res, 0);
    std::vector<int> n(size_t(res) * res, 0);
    for (size_t i = 0; i < set.rays.size(); ++i) sum[set.pixel_of_ray[i]] += steps[i], ++n[set.pixel_of_ray[i]];
    std::ofstream f(fs::path(out_) / file);
    for (int y = 0; y < res; ++y) {
      for (int x = 0; x < res; ++x) {
        size_t p = size_t(y) * res + x;
        f << (n[p] ? sum[p] / n[p] : 0.0) << (x + 1 < res ? ' ' : '\n');
      }
    }
  }

  static void Note(const std::string& s) { std::fprintf(stderr, "srdh-experiment: %s\n", s.c_str()); }

 private:
  std::string out_;
  int res_, repeats_;
};

const char* kMethods[] = {"random", "front-to-back", "back-to-front", "left-first", "right-first",
                          "larger-area-first", "srdh-all", "srdh-16", "oracle"};

void WriteReports(const std::string& out, const std::vector<SceneResult>& results, const std::string& command) {
  std::ofstream md(fs::path(out) / "results.md");
  md << "Command: `" << command << "`\n\n";
  md << "### Traversal steps per shadow ray (exact counts)\n\n";
  md << "| scene | res | rays | occluded | SAH random | SAH front-to-back | SAH back-to-front | SAH left-first | SAH right-first | SAH larger-area-first | best SAH | SRDH (all rays) | vs best SAH | SRDH (16x16) | vs best SAH | oracle on SAH |\n";
  md << "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|\n";
  for (const auto& r : results) {
    double best = r.BestSah();
    md << absl::StrFormat("| %s | %d | %zu | %.1f%% | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %s | %.2f | %+.1f%% | %.2f | %+.1f%% | %.2f |\n",
                          r.name, r.res, r.rays, 100 * r.occluded, r.steps.at("random"), r.steps.at("front-to-back"),
                          r.steps.at("back-to-front"), r.steps.at("left-first"), r.steps.at("right-first"),
                          r.steps.at("larger-area-first"), r.best_sah, r.steps.at("srdh-all"),
                          100 * (r.steps.at("srdh-all") / best - 1), r.steps.at("srdh-16"),
                          100 * (r.steps.at("srdh-16") / best - 1), r.steps.at("oracle"));
  }
  md << "\n### Ray-set size: SRDH steps per ray from pre-render ray sets (evaluated on the full-resolution rays)\n\n";
  md << "| scene | 8x8 | 16x16 | 32x32 | 64x64 | 128x128 | all | 16x16 vs all | 16x16, area-ratio miss weight | all, 4 kernels |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
  for (const auto& r : results) {
    md << "| " << r.name;
    for (const auto& p : r.curve) md << absl::StrFormat(" | %.2f", p.steps);
    md << absl::StrFormat(" | %.2f | %+.1f%% | %.2f | %.2f |\n", r.steps.at("srdh-all"),
                          100 * (r.steps.at("srdh-16") / r.steps.at("srdh-all") - 1), r.steps.at("srdh-16-area"),
                          r.steps.at("srdh-all-4-kernels"));
  }
  md << "\n### Build time (ms, median for the SAH) and memory\n\n";
  md << "| scene | triangles | SAH build | all-hits (Embree) | all-hits (ours) | SRDH build (all rays) | SRDH / SAH | all preprocessing / SAH | SRDH build (16x16) | SRDH 16x16 / SAH | 16x16 area-ratio build | hits | SAH tree MiB | SRDH tree MiB |\n";
  md << "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
  for (const auto& r : results) {
    const CurvePoint& p16 = r.curve[1];
    md << absl::StrFormat("| %s | %zu | %.1f | %.1f | %.1f | %.1f | %.2fx | %.2fx | %.1f | %.2fx | %.1f | %zu | %.1f | %.1f |\n", r.name,
                          r.triangles, r.sah_ms, r.all_hits_ms, r.all_hits_ours_ms, r.srdh_ms, r.srdh_ms / r.sah_ms,
                          (r.sah_ms + r.all_hits_ms + r.srdh_ms) / r.sah_ms, p16.srdh_ms, p16.srdh_ms / r.sah_ms,
                          r.srdh_area_ms, r.hits, r.sah_bytes / 1048576.0, r.srdh_bytes / 1048576.0);
  }
  md << "\n### Wall-clock, one core, the same rays (M rays/s, medians)\n\n";
  md << "| scene | SAH, best order | SRDH (all rays) | Embree rtcOccluded1 | Embree rtcOccluded1M | SRDH / SAH | SRDH / rtcOccluded1 | SRDH / rtcOccluded1M |\n|---|---:|---:|---:|---:|---:|---:|---:|\n";
  for (const auto& r : results)
    md << absl::StrFormat("| %s | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f |\n", r.name, r.rays_s_sah / 1e6, r.rays_s_srdh / 1e6,
                          r.rays_s_embree1 / 1e6, r.rays_s_embree1m / 1e6, r.rays_s_srdh / r.rays_s_sah,
                          r.rays_s_srdh / r.rays_s_embree1, r.rays_s_srdh / r.rays_s_embree1m);

  std::ofstream csv(fs::path(out) / "results.csv");
  csv << "scene,res,rays,occluded";
  for (const char* m : kMethods) csv << ",steps_" << m;
  csv << ",best_sah,sah_build_ms,all_hits_ms,srdh_build_ms,sah_bytes,srdh_bytes,mrays_s_sah,mrays_s_srdh,mrays_s_embree1,mrays_s_embree1m\n";
  for (const auto& r : results) {
    csv << r.name << ',' << r.res << ',' << r.rays << ',' << r.occluded;
    for (const char* m : kMethods) csv << ',' << r.steps.at(m);
    csv << ',' << r.best_sah << ',' << r.sah_ms << ',' << r.all_hits_ms << ',' << r.srdh_ms << ',' << r.sah_bytes << ','
        << r.srdh_bytes << ',' << r.rays_s_sah / 1e6 << ',' << r.rays_s_srdh / 1e6 << ',' << r.rays_s_embree1 / 1e6 << ','
        << r.rays_s_embree1m / 1e6 << '\n';
  }
  // For the bar chart: one row per scene, best SAH, SRDH (16x16), SRDH (all), oracle.
  std::ofstream bars(fs::path(out) / "bars.dat");
  bars << "scene best_sah srdh_16 srdh_all oracle\n";
  for (const auto& r : results)
    bars << r.name << ' ' << r.BestSah() << ' ' << r.steps.at("srdh-16") << ' ' << r.steps.at("srdh-all") << ' '
         << r.steps.at("oracle") << '\n';
  std::ofstream curve(fs::path(out) / "curve.csv");
  curve << "scene,train_res,train_rays,steps_per_ray,reduction_vs_best_sah,all_hits_ms,srdh_build_ms,build_over_sah\n";
  for (const auto& r : results) {
    for (const auto& p : r.curve)
      curve << r.name << ',' << p.res << ',' << p.rays << ',' << p.steps << ',' << 1 - p.steps / r.BestSah() << ','
            << p.all_hits_ms << ',' << p.srdh_ms << ',' << p.srdh_ms / r.sah_ms << '\n';
    curve << r.name << ",all," << r.rays << ',' << r.steps.at("srdh-all") << ',' << 1 - r.steps.at("srdh-all") / r.BestSah()
          << ',' << r.all_hits_ms << ',' << r.srdh_ms << ',' << r.srdh_ms / r.sah_ms << '\n';
  }
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-experiment: the SRDH paper's experiment over scene directories (each with view.json):\n"
               "steps per shadow ray for the SAH tree under every fixed order, the oracle, and SRDH trees\n"
               "trained on all rays and on 8^2..128^2 pre-renders; build times, memory, rays/s vs Embree.\n"
               "Writes results.md, results.csv, curve.csv, bars.dat and <scene>_{sah,srdh}.dat into --out."};
  std::vector<std::string> scene_roots;
  std::vector<std::string> heatmaps = {"bedroom", "sponza-dabrovic"};
  std::string out = "experiment-out", only;
  int res = 1024, repeats = 3;
  app.add_option("--scenes", scene_roots, "directories of scene directories (several allowed)")->required();
  app.add_option("--out", out, "output directory")->capture_default_str();
  app.add_option("--only", only, "one scene directory name");
  app.add_option("--res", res, "evaluation resolution (the paper: 1024)")->capture_default_str();
  app.add_option("--repeats", repeats, "timed runs per figure (medians)")->capture_default_str();
  app.add_option("--heatmaps", heatmaps, "scenes to write per-pixel step maps for");
  bool held_out = false;
  app.add_flag("--held-out", held_out,
               "instead: train on a 16x16 pre-render and evaluate on rays the trees never saw (other seeds, moved "
               "cameras, a camera path); writes heldout.md, heldout.csv and staleness.csv (use --res 256)");
  bool held_out_wide = false;
  app.add_flag("--held-out-wide", held_out_wide,
               "instead: the held-out sets on wide8 trees, the greedy collapse against the one for the training rays "
               "(heldout_wide.md, heldout_wide.csv)");
  bool sparse_rays = false;
  app.add_flag("--sparse-rays", sparse_rays,
               "instead: training sets denser than one shadow ray per light from a 16x16 pre-render (4 light samples, "
               "a second bounce, both; and 32x32), judged on the held-out sets in binary steps and wide8 nodes, with "
               "build times (sparse_rays.md, sparse_rays.csv)");
  bool wide_cost_fit = false;
  app.add_flag("--wide-cost-fit", wide_cost_fit,
               "instead: how well the wide cost (exact wide8 nodes and leaf packs per ray) predicts the single-ray wide kernel's "
               "time per ray, one fit across every scene (wide_cost_fit.md; use --res 256)");
  bool build_time = false;
  app.add_flag("--build-time", build_time,
               "instead: a rebuild's phases from a 16x16 pre-render (all-hits, fallback order, SRDH build, rotations "
               "and refinement, the wide8 collapse for the rays) against the SAH build, --repeats interleaved runs, "
               "medians, with the silent subtrees built afresh and restricted from the SAH tree, and what each tree costs "
               "on the view's rays at --res (build_time.md; use --res 256)");
  bool occluders = false;
  app.add_flag("--occluders", occluders,
               "instead: the default rebuild with and without the occluder split (and with it and restricted silent "
               "subtrees), judged on the held-out sets in binary steps, wide8 nodes and leaf packs, answers checked, "
               "rebuild time against the SAH build over --repeats interleaved runs (occluders.md; use --res 256)");
  CLI11_PARSE(app, argc, argv);
  std::string command;
  for (int i = 0; i < argc; ++i) command += (i ? " " : "") + std::string(i ? argv[i] : "srdh-experiment");
  fs::create_directories(out);
  std::vector<std::string> dirs;
  for (const std::string& root : scene_roots)
    for (const auto& e : fs::directory_iterator(root))
      if (e.is_directory() && fs::exists(e.path() / "view.json") && (only.empty() || e.path().filename() == only))
        dirs.push_back(e.path().string());
  std::sort(dirs.begin(), dirs.end(), [](const std::string& a, const std::string& b) {
    return fs::path(a).filename() < fs::path(b).filename();
  });
  if (held_out) return srdh::bench::RunHeldOut(dirs, out, res, command);
  if (held_out_wide) return srdh::bench::RunHeldOutWide(dirs, out, res, command);
  if (sparse_rays) return srdh::bench::RunSparseRays(dirs, out, res, command);
  if (build_time) return srdh::bench::RunBuildTime(dirs, out, repeats, res, command);
  if (occluders) return srdh::bench::RunOccluders(dirs, out, repeats, res, command);
  if (wide_cost_fit) return srdh::bench::RunWideCostFit(dirs, out, res, command);
  Experiment experiment(out, res, repeats);
  std::vector<SceneResult> results;
  for (const std::string& d : dirs) {
    SceneResult r;
    std::string name = fs::path(d).filename().string();
    bool heat = std::find(heatmaps.begin(), heatmaps.end(), name) != heatmaps.end();
    if (experiment.Run(d, heat, &r)) results.push_back(std::move(r));
    WriteReports(out, results, command);  // after every scene, so a long run shows progress
  }
  std::printf("%s\n", (fs::path(out) / "results.md").string().c_str());
  return 0;
}
