// srdh-experiment --occluders: the SRDH tree with and without the occluder split
// (SrdhBuildOptions::occluders, core/srdh/occluders.h), trained on the view's 16x16 pre-render
// (seed 7) and judged on the held-out sets (HeldOutSets): binary steps, wide8 nodes and leaf
// packs per ray against the SAH tree's best fixed order on each set, the answers against the
// SAH tree's, and the whole rebuild's time against the SAH build in interleaved runs.
#include "heldout.h"

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <limits>

#include "absl/strings/str_format.h"
#include "bench_util.h"
#include "core/bvh/oracle.h"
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

struct Variant {
  const char* name;
  bool occluders, subtree, restrict_silent;
};
const Variant kVariants[] = {{"planes", false, false, false},
                             {"occluder leaves", true, false, false},
                             {"occluders", true, true, false},
                             {"occluders, restrict", true, true, true}};
constexpr int kVariantCount = sizeof(kVariants) / sizeof(kVariants[0]);

struct VariantRow {
  std::vector<double> binary, wide, ratio;  ///< per held-out set: against the best fixed SAH order; per repeat: x SAH
  double leaves = 0, sah_leaves = 0, triangles = 0, sah_triangles = 0;  ///< per ray, mean over the sets
  uint64_t occluder_nodes = 0, occluder_triangles = 0, subtree = 0, cluster = 0, wrong = 0;
  double train_binary = 0, train_wide = 0;
};

struct SceneRow {
  std::string scene;
  size_t triangles = 0, rays = 0, sets = 0;
  VariantRow v[kVariantCount];
};

/// The SAH wide8 tree under its best fixed order on `rays`: nodes, leaf packs per ray.
std::pair<double, double> BestSahWide(const std::vector<Wide8Bvh>& sah, const Scene& scene, const std::vector<Ray>& rays) {
  std::pair<double, double> best{std::numeric_limits<double>::infinity(), 0};
  const double n = std::max<size_t>(1, rays.size());
  for (const Wide8Bvh& w : sah) {
    WideCounters c = WideCost(w, scene, rays);
    if (c.nodes_visited / n < best.first) best = {c.nodes_visited / n, c.leaves_visited / n};
  }
  return best;
}

/// The best fixed binary SAH order's triangle tests per ray on `rays`.
double BestSahTriangles(const Bvh& sah, const Scene& scene, const std::vector<Ray>& rays) {
  std::vector<uint8_t> occ(rays.size());
  uint64_t steps = std::numeric_limits<uint64_t>::max(), triangles = 0;
  for (Kernel k : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront}) {
    TraversalCounters c = TraceOccluded(sah, scene, rays, {.kernel = k}, occ.data()).counters;
    if (c.traversal_steps < steps) steps = c.traversal_steps, triangles = c.triangles_tested;
  }
  return double(triangles) / std::max<size_t>(1, rays.size());
}

struct Built {
  Bvh bvh;
  Wide8Bvh wide;
  SrdhBuildStats stats;
};

/// The rebuild a server runs: all hits, the fallback order, the SRDH build (rotations and
/// orders included), the wide8 collapse for the rays; its time in ms.
double Rebuild(const Scene& scene, const EmbreeScene& embree, const Bvh& sah, const std::vector<Ray>& rays, const Variant& v, Built* out) {
  auto t0 = std::chrono::steady_clock::now();
  RaySet train;
  train.rays = rays;
  train.hits = *AllHitsEmbree(embree, train.rays);
  SrdhBuildOptions o;
  ChooseFallbackOrder(sah, scene, train.rays, &o);
  o.occluders = v.occluders;
  if (!v.subtree) o.cluster_tree = nullptr;
  if (v.restrict_silent) o.sah_tree = &sah;
  out->bvh = *BuildSrdhBvh(scene, train, o, &out->stats);
  out->wide = *CollapseBvhForRays<8>(out->bvh, Kernel::kStored, scene, train.rays);
  return MsSince(t0);
}

void Judge(const Scene& scene, const Bvh& sah, const Built& b, const std::vector<Ray>& rays, const SahBaseline& base,
           const std::vector<Wide8Bvh>& sah_wide, VariantRow* row, size_t sets) {
  const double n = std::max<size_t>(1, rays.size());
  std::vector<uint8_t> ref(rays.size()), occ(rays.size()), wocc(rays.size());
  TraceOccluded(sah, scene, rays, {.kernel = Kernel::kFrontToBack}, ref.data());
  TraversalCounters c = TraceOccluded(b.bvh, scene, rays, {.kernel = Kernel::kStored}, occ.data()).counters;
  WideCounters w;
  TraceOccluded(b.wide, scene, rays, {.threads = 0}, wocc.data(), &w);
  for (size_t i = 0; i < rays.size(); ++i) row->wrong += (occ[i] != ref[i]) + (wocc[i] != ref[i]);
  row->binary.push_back(c.traversal_steps / n / base.BestSteps(scene, rays) - 1);
  const auto [best_nodes, best_leaves] = BestSahWide(sah_wide, scene, rays);
  row->wide.push_back(w.nodes_visited / n / best_nodes - 1);
  row->leaves += w.leaves_visited / n / sets;
  row->sah_leaves += best_leaves / sets;
  row->triangles += c.triangles_tested / n / sets;
  row->sah_triangles += BestSahTriangles(sah, scene, rays) / sets;
}

bool RunSceneOccluders(const std::string& dir, int repeats, int res, std::vector<SceneRow>* rows) {
  const std::string name = fs::path(dir).filename().string();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) return false;
  std::fprintf(stderr, "srdh-experiment --occluders: %s\n", name.c_str());
  auto embree = *EmbreeScene::Create(*scene, {.robust = true, .context_filter = true});
  Bvh first = *BuildSahBvh(*scene, {});  // a warm-up: the first build also pays for the process's first page faults
  const std::vector<Ray> rays = GenerateShadowRays(*scene, first, *view, {.resolution = 16, .seed = 7})->rays;
  SceneRow row{name, scene->TriangleCount(), rays.size()};
  Built built[kVariantCount];
  for (int i = 0; i < repeats; ++i) {
    double sah_ms = 0;
    Bvh sah = *BuildSahBvh(*scene, {}, &sah_ms);
    for (int v = 0; v < kVariantCount; ++v) row.v[v].ratio.push_back(Rebuild(*scene, *embree, sah, rays, kVariants[v], &built[v]) / sah_ms);
  }
  const auto sets = HeldOutSets(*scene, first, *view, res);
  row.sets = sets.size();
  const SahBaseline base(first);
  std::vector<Wide8Bvh> sah_wide;
  for (Kernel k : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront})
    sah_wide.push_back(*CollapseBvh<8>(first, k));
  sah_wide.push_back(*CollapseBvh<8>(LargerAreaFirst(first), Kernel::kStored));
  for (int v = 0; v < kVariantCount; ++v) {
    VariantRow& r = row.v[v];
    r.occluder_nodes = built[v].stats.occluder_nodes;
    r.occluder_triangles = built[v].stats.occluder_triangles;
    r.subtree = built[v].stats.occluder_subtree_triangles;
    r.cluster = built[v].stats.occluder_cluster;
    for (const auto& [set, eval] : sets) Judge(*scene, first, built[v], eval, base, sah_wide, &r, sets.size());
    const double n = std::max<size_t>(1, rays.size());
    std::vector<uint8_t> occ(rays.size());
    r.train_binary = TraceOccluded(built[v].bvh, *scene, rays, {.kernel = Kernel::kStored}, occ.data()).counters.traversal_steps / n /
                         base.BestSteps(*scene, rays) - 1;
    r.train_wide = WideCost(built[v].wide, *scene, rays).nodes_visited / n / BestSahWide(sah_wide, *scene, rays).first - 1;
  }
  rows->push_back(std::move(row));
  return true;
}

double Mean(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x;
  return v.empty() ? 0 : s / v.size();
}
double Worst(const std::vector<double>& v) { return v.empty() ? 0 : *std::max_element(v.begin(), v.end()); }

void WriteOccluders(const std::string& out, const std::vector<SceneRow>& rows, int repeats, int res, const std::string& command) {
  std::ofstream md(fs::path(out) / "occluders.md");
  md << "Command: `" << command << "`\n\n"
     << "Trained on each scene's 16x16 pre-render (seed 7); judged on the held-out sets (the view at " << res << "x" << res
     << " with seed 2 and the moved cameras). `planes`: the default rebuild without the occluder split; `occluder leaves`: with the occluder leaves alone; `occluders`: with the root's occluder subtree too (the default); "
     << "`occluders, restrict`: with it and the silent subtrees restricted from the SAH tree. Binary steps and wide8 nodes per ray "
     << "(exact counts; the wide8 tree is the SRDH tree collapsed for its training rays) against the SAH tree's best fixed order "
     << "on each set (binary and wide8 each; the four kernels and larger-area-first), mean over the sets (worst in brackets); "
     << "`train`: the same on the training rays. Leaf packs and triangle tests per ray, mean over the sets, with the best SAH "
     << "order's after the slash. `wrong`: answers (binary and wide8) that differ from the SAH tree's. `x SAH`: median over "
     << repeats << " interleaved runs of the whole rebuild (all hits, fallback order, SRDH build with rotations and orders, "
     << "wide8 collapse) over that run's SAH build.\n\n"
     << "| scene | triangles | rays | variant | occluder subtree (cluster) | occluder leaves (triangles) | binary steps | wide8 nodes | train: binary / wide8 | "
        "wide8 leaf packs | binary triangle tests | wrong | x SAH |\n|---|---:|---:|---|---:|---:|---:|---:|---|---:|---:|---:|---:|\n";
  for (const SceneRow& s : rows)
    for (int v = 0; v < kVariantCount; ++v) {
      const VariantRow& r = s.v[v];
      md << absl::StrFormat("| %s | %zu | %zu | %s | %llu (%llu) | %llu (%llu) | %+.1f%% (%+.1f%%) | %+.1f%% (%+.1f%%) | %+.1f%% / %+.1f%% | %.2f / %.2f | %.1f / %.1f | %llu | %.2f |\n",
                            s.scene, s.triangles, s.rays, kVariants[v].name, (unsigned long long)r.subtree, (unsigned long long)r.cluster,
                            (unsigned long long)r.occluder_nodes,
                            (unsigned long long)r.occluder_triangles, 100 * Mean(r.binary), 100 * Worst(r.binary), 100 * Mean(r.wide),
                            100 * Worst(r.wide), 100 * r.train_binary, 100 * r.train_wide, r.leaves, r.sah_leaves, r.triangles,
                            r.sah_triangles, (unsigned long long)r.wrong, Median(r.ratio));
    }
}

}  // namespace

int RunOccluders(const std::vector<std::string>& dirs, const std::string& out, int repeats, int res, const std::string& command) {
  std::vector<SceneRow> rows;
  repeats = std::max(1, repeats);
  for (const std::string& d : dirs) {
    RunSceneOccluders(d, repeats, res, &rows);
    WriteOccluders(out, rows, repeats, res, command);
  }
  std::printf("%s\n", (fs::path(out) / "occluders.md").string().c_str());
  return 0;
}

}  // namespace srdh::bench
