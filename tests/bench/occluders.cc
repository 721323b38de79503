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
  bool occluders, restrict_silent;
};
const Variant kVariants[] = {{"planes (default)", false, false}, {"occluders", true, false}, {"occluders, restrict", true, true}};
constexpr int kVariantCount = sizeof(kVariants) / sizeof(kVariants[0]);

struct VariantRow {
  std::vector<double> binary, wide, ratio;  ///< per held-out set: against the best fixed SAH order; per repeat: x SAH
  double leaves = 0, sah_leaves = 0, triangles = 0, sah_triangles = 0;  ///< per ray, mean over the sets
  uint64_t occluder_nodes = 0, occluder_triangles = 0, wrong = 0;
  double train_binary = 0, train_wide = 0;
};

/// How concentrated the occlusion is: the share of the training rays and of the view's held-out
/// set (seed 2) stopped by the heaviest occluders of the training rays (greedy: the one stopping
/// most rays not yet stopped, then the next), single triangles and the SAH tree's clusters (its
/// subtrees of at most 64 triangles); and by every triangle a training ray hits.
struct Coverage {
  double triangles_train[3] = {}, triangles_eval[3] = {};  ///< the 1, 8, 64 heaviest triangles
  double clusters_train[2] = {}, clusters_eval[2] = {};    ///< the 8, 32 heaviest clusters
  uint32_t cluster_triangles[2] = {};
  uint32_t hit = 0;  ///< triangles a training ray hits
  double hit_eval = 0, occluded_eval = 0;
};

struct SceneRow {
  std::string scene;
  size_t triangles = 0, rays = 0, sets = 0;
  VariantRow v[kVariantCount];
  Coverage coverage;
};

/// The units (triangles or clusters; unit[t] per scene triangle) in greedy order of the training
/// rays they stop, up to `k`.
std::vector<uint32_t> Heaviest(const std::vector<uint32_t>& unit, uint32_t units, const RayHits& hits, int k) {
  std::vector<std::vector<uint32_t>> rays_of(units);
  for (uint32_t r = 0; r < hits.RayCount(); ++r)
    for (uint32_t t : hits.Of(r))
      if (rays_of[unit[t]].empty() || rays_of[unit[t]].back() != r) rays_of[unit[t]].push_back(r);
  std::vector<uint8_t> stopped(hits.RayCount(), 0);
  std::vector<uint32_t> order;
  for (int i = 0; i < k; ++i) {
    uint32_t best = 0;
    size_t most = 0;
    for (uint32_t u = 0; u < units; ++u) {
      size_t fresh = 0;
      for (uint32_t r : rays_of[u]) fresh += !stopped[r];
      if (fresh > most) most = fresh, best = u;
    }
    if (most == 0) break;
    order.push_back(best);
    for (uint32_t r : rays_of[best]) stopped[r] = 1;
  }
  return order;
}

/// The share of rays with a hit in one of the first `k` of `units`.
double Stopped(const std::vector<uint32_t>& unit, uint32_t units, const std::vector<uint32_t>& order, size_t k, const RayHits& hits) {
  std::vector<uint8_t> in(units, 0);
  for (size_t i = 0; i < std::min(k, order.size()); ++i) in[order[i]] = 1;
  size_t n = 0;
  for (uint32_t r = 0; r < hits.RayCount(); ++r) {
    bool s = false;
    for (uint32_t t : hits.Of(r)) s = s || in[unit[t]];
    n += s;
  }
  return double(n) / std::max<size_t>(1, hits.RayCount());
}

Coverage MeasureCoverage(const Bvh& sah, uint32_t n, const RayHits& train, const RayHits& eval) {
  Coverage c;
  std::vector<uint32_t> tri(n), cluster(n);
  for (uint32_t t = 0; t < n; ++t) tri[t] = t;
  const std::vector<uint32_t> by_triangle = Heaviest(tri, n, train, 64);
  const size_t ks[3] = {1, 8, 64};
  for (int i = 0; i < 3; ++i) {
    c.triangles_train[i] = Stopped(tri, n, by_triangle, ks[i], train);
    c.triangles_eval[i] = Stopped(tri, n, by_triangle, ks[i], eval);
  }
  // Clusters: the maximal subtrees of at most 64 triangles, contiguous in leaf order.
  std::vector<uint32_t> count(sah.nodes.size()), first(sah.nodes.size()), size;
  for (size_t i = sah.nodes.size(); i-- > 0;) {
    const Node& nd = sah.nodes[i];
    first[i] = nd.IsLeaf() ? nd.offset : first[i + 1];
    count[i] = nd.IsLeaf() ? nd.count : count[i + 1] + count[nd.offset];
  }
  for (std::vector<uint32_t> stack = {0}; !stack.empty();) {
    const uint32_t i = stack.back();
    stack.pop_back();
    if (!sah.nodes[i].IsLeaf() && count[i] > 64) {
      stack.push_back(i + 1), stack.push_back(sah.nodes[i].offset);
      continue;
    }
    for (uint32_t k = first[i]; k < first[i] + count[i]; ++k) cluster[sah.triangles[k].SceneId()] = static_cast<uint32_t>(size.size());
    size.push_back(count[i]);
  }
  const uint32_t clusters = static_cast<uint32_t>(size.size());
  const std::vector<uint32_t> by_cluster = Heaviest(cluster, clusters, train, 32);
  const size_t kc[2] = {8, 32};
  for (int i = 0; i < 2; ++i) {
    c.clusters_train[i] = Stopped(cluster, clusters, by_cluster, kc[i], train);
    c.clusters_eval[i] = Stopped(cluster, clusters, by_cluster, kc[i], eval);
    for (size_t j = 0; j < std::min(kc[i], by_cluster.size()); ++j) c.cluster_triangles[i] += size[by_cluster[j]];
  }
  std::vector<uint32_t> every;
  std::vector<uint8_t> seen(n, 0);
  for (uint32_t t : train.triangles)
    if (!seen[t]) seen[t] = 1, every.push_back(t);
  c.hit = static_cast<uint32_t>(every.size());
  c.hit_eval = Stopped(tri, n, every, every.size(), eval);
  size_t occluded = 0;
  for (uint32_t r = 0; r < eval.RayCount(); ++r) occluded += !eval.Of(r).empty();
  c.occluded_eval = double(occluded) / std::max<size_t>(1, eval.RayCount());
  return c;
}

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
  row.coverage = MeasureCoverage(first, static_cast<uint32_t>(scene->TriangleCount()), *AllHitsEmbree(*embree, rays),
                                 *AllHitsEmbree(*embree, sets[0].second));
  const SahBaseline base(first);
  std::vector<Wide8Bvh> sah_wide;
  for (Kernel k : {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront})
    sah_wide.push_back(*CollapseBvh<8>(first, k));
  sah_wide.push_back(*CollapseBvh<8>(LargerAreaFirst(first), Kernel::kStored));
  for (int v = 0; v < kVariantCount; ++v) {
    VariantRow& r = row.v[v];
    r.occluder_nodes = built[v].stats.occluder_nodes;
    r.occluder_triangles = built[v].stats.occluder_triangles;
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
     << " with seed 2 and the moved cameras). `planes (default)`: the default rebuild, without the occluder split; `occluders`: "
     << "with it; `occluders, restrict`: with it and the silent subtrees restricted from the SAH tree. Binary steps and wide8 nodes per ray "
     << "(exact counts; the wide8 tree is the SRDH tree collapsed for its training rays) against the SAH tree's best fixed order "
     << "on each set (binary and wide8 each; the four kernels and larger-area-first), mean over the sets (worst in brackets); "
     << "`train`: the same on the training rays. Leaf packs and triangle tests per ray, mean over the sets, with the best SAH "
     << "order's after the slash. `wrong`: answers (binary and wide8) that differ from the SAH tree's. `x SAH`: median over "
     << repeats << " interleaved runs of the whole rebuild (all hits, fallback order, SRDH build with rotations and orders, "
     << "wide8 collapse) over that run's SAH build.\n\n"
     << "| scene | triangles | rays | variant | occluder leaves (triangles) | binary steps | wide8 nodes | train: binary / wide8 | "
        "wide8 leaf packs | binary triangle tests | wrong | x SAH |\n|---|---:|---:|---|---:|---:|---:|---|---:|---:|---:|---:|\n";
  for (const SceneRow& s : rows)
    for (int v = 0; v < kVariantCount; ++v) {
      const VariantRow& r = s.v[v];
      md << absl::StrFormat("| %s | %zu | %zu | %s | %llu (%llu) | %+.1f%% (%+.1f%%) | %+.1f%% (%+.1f%%) | %+.1f%% / %+.1f%% | %.2f / %.2f | %.1f / %.1f | %llu | %.2f |\n",
                            s.scene, s.triangles, s.rays, kVariants[v].name, (unsigned long long)r.occluder_nodes,
                            (unsigned long long)r.occluder_triangles, 100 * Mean(r.binary), 100 * Worst(r.binary), 100 * Mean(r.wide),
                            100 * Worst(r.wide), 100 * r.train_binary, 100 * r.train_wide, r.leaves, r.sah_leaves, r.triangles,
                            r.sah_triangles, (unsigned long long)r.wrong, Median(r.ratio));
    }
  md << "\n### How concentrated the occlusion is\n\n"
        "Of the training rays (train) and of the view's held-out set, seed 2 (unseen): the share stopped by the heaviest "
        "occluders of the training rays, chosen greedily (the one stopping most rays not yet stopped, then the next): single "
        "triangles, and the SAH tree's clusters (its subtrees of at most 64 triangles; their triangles in brackets); and by "
        "every triangle a training ray hits.\n\n"
        "| scene | 1 triangle: train / unseen | 8 triangles | 64 triangles | 8 clusters | 32 clusters | every hit triangle: unseen | "
        "occluded (unseen) |\n|---|---|---|---|---|---|---|---:|\n";
  for (const SceneRow& s : rows) {
    const Coverage& c = s.coverage;
    md << absl::StrFormat("| %s | %.1f%% / %.1f%% | %.1f%% / %.1f%% | %.1f%% / %.1f%% | %.1f%% / %.1f%% (%u) | %.1f%% / %.1f%% (%u) | %.1f%% (%u) | %.1f%% |\n",
                          s.scene, 100 * c.triangles_train[0], 100 * c.triangles_eval[0], 100 * c.triangles_train[1],
                          100 * c.triangles_eval[1], 100 * c.triangles_train[2], 100 * c.triangles_eval[2], 100 * c.clusters_train[0],
                          100 * c.clusters_eval[0], c.cluster_triangles[0], 100 * c.clusters_train[1], 100 * c.clusters_eval[1],
                          c.cluster_triangles[1], 100 * c.hit_eval, c.hit, 100 * c.occluded_eval);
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
