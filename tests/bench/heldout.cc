// srdh-experiment --held-out: trees trained on one ray set and judged on rays they never saw.
// Training: a 16x16 pre-render of the scene's view (light-sample seed 7). Evaluation: the same
// view at --res with another seed, and moved cameras (translated by a few percent of the scene's
// diagonal and turned by a few degrees). Staleness: a camera path of 10 views moving steadily
// away from the training view. Every figure is an exact count of traversal steps per ray.
#include "heldout.h"
#if SRDH_EXPERIMENTS
#include "octant_orders.h"  // an experiment, built with -DSRDH_EXPERIMENTS=ON only
#endif

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <string_view>

#include "absl/strings/str_format.h"
#include "core/bvh/oracle.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/srdh/refine.h"
#include "core/srdh/srdh_builder.h"
#include "core/embree/embree_scene.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"

namespace srdh::bench {

/// The value of `s`, or (when it failed) a message naming `what` and exit status 1: a benchmark
/// has nothing to report without it.
template <class T>
T Must(absl::StatusOr<T> s, std::string_view what) {
  if (!s.ok()) {
    std::fprintf(stderr, "srdh-experiment: %s failed: %s\n", std::string(what).c_str(), std::string(s.status().message()).c_str());
    std::exit(1);
  }
  return *std::move(s);
}

namespace {

namespace fs = std::filesystem;

/// The view with its camera moved sideways by `shift` (a fraction of `diagonal`, along the
/// image's right; negative: left), forward by `forward`, and turned by `yaw_deg` about `up`.
View MovedView(const View& base, float diagonal, float shift, float forward, float yaw_deg) {
  View v = base;
  Camera& c = v.camera;
  Vec3 dir = Normalize(c.target - c.eye), up = Normalize(c.up);
  Vec3 right = Normalize(Cross(dir, up));
  Vec3 ahead = Normalize(Cross(up, right));
  Vec3 offset = diagonal * (shift * right + forward * ahead);
  float dist = Length(c.target - c.eye), a = yaw_deg * 3.14159265f / 180;
  Vec3 turned = std::cos(a) * dir + std::sin(a) * right;
  c.eye = c.eye + offset;
  c.target = c.eye + dist * Normalize(turned);
  return v;
}

/// 1 when the camera can move by (shift, forward) of the diagonal without passing through a
/// surface; otherwise the largest of 1/2, 1/4, 1/8 that can (keeping 10% clear of the wall);
/// 0 when none can.
float InsideScale(const EmbreeScene& embree, const View& view, float diagonal, float shift, float forward) {
  for (float scale : {1.0f, 0.5f, 0.25f, 0.125f}) {
    Vec3 eye = view.camera.eye, to = MovedView(view, diagonal, scale * shift, scale * forward, 0).camera.eye;
    float len = Length(to - eye);
    if (len == 0) return scale;
    Ray r{eye, 0, (to - eye) * (1 / len), 1.1f * len};
    if (!embree.Occluded1(r)) return scale;
  }
  return 0;
}

struct Tree {
  std::string name;
  Bvh bvh;
  Kernel kernel = Kernel::kStored;
  double build_ms = 0;
};

double StepsPerRay(const Bvh& bvh, Kernel kernel, const Scene& scene, const std::vector<Ray>& rays) {
  if (rays.empty()) return 0;
  std::vector<uint8_t> occ(rays.size());
  return double(TraceOccluded(bvh, scene, rays, {.kernel = kernel}, occ.data()).counters.traversal_steps) / rays.size();
}

double StepsPerRay(const Tree& t, const Scene& scene, const std::vector<Ray>& rays) { return StepsPerRay(t.bvh, t.kernel, scene, rays); }

const Kernel kFixed[] = {Kernel::kLeftFirst, Kernel::kRightFirst, Kernel::kFrontToBack, Kernel::kBackToFront};

struct SetResult {
  std::string name;
  size_t rays = 0;
  double occluded = 0;
  double best_fixed = 0;  ///< the best fixed order on this very set (the strongest baseline)
  std::string best_fixed_name;
  double oracle = 0;  ///< the oracle order on the SAH tree (first set only; 0 elsewhere)
  std::map<std::string, double> steps;  ///< tree name -> steps per ray
};

struct SceneHeldOut {
  std::string name;
  size_t triangles = 0, train_rays = 0;
  double sah_ms = 0;
  std::vector<std::string> trees;
  std::map<std::string, double> train_steps, build_ms;
  std::vector<SetResult> sets;    ///< A (other seed), moved views
  std::vector<SetResult> path;    ///< staleness: distance index 0..10
  std::vector<float> path_distance;  ///< fraction of the diagonal
  std::string path_direction;
};

SetResult Evaluate(const std::string& name, const std::vector<Tree>& trees, const Scene& scene, const Bvh& sah,
                   const std::vector<Ray>& rays, const Bvh& larger) {
  SetResult s;
  s.name = name;
  s.rays = rays.size();
  std::vector<uint8_t> occ(rays.size());
  s.best_fixed = 1e30;
  for (Kernel k : kFixed) {
    TraceStats st = TraceOccluded(sah, scene, rays, {.kernel = k}, occ.data());
    s.occluded = double(st.occluded) / std::max<size_t>(1, rays.size());
    double v = double(st.counters.traversal_steps) / std::max<size_t>(1, rays.size());
    if (v < s.best_fixed) s.best_fixed = v, s.best_fixed_name = std::string(KernelName(k));
  }
  double la = StepsPerRay(larger, Kernel::kStored, scene, rays);
  if (la < s.best_fixed) s.best_fixed = la, s.best_fixed_name = "larger-area-first";
  for (const Tree& t : trees) s.steps[t.name] = StepsPerRay(t, scene, rays);
  return s;
}

void Note(const std::string& s) { std::fprintf(stderr, "srdh-experiment --held-out: %s\n", s.c_str()); }

bool RunScene(const std::string& dir, int res, SceneHeldOut* out) {
  out->name = fs::path(dir).filename().string();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) {
    std::fprintf(stderr, "%s: %s\n", out->name.c_str(), std::string((scene.ok() ? view.status() : scene.status()).message()).c_str());
    return false;
  }
  out->triangles = scene->TriangleCount();
  Note(out->name + ": SAH tree, training rays");
  Bvh sah = Must(BuildSahBvh(*scene, {}, &out->sah_ms), "the SAH build");
  Bvh larger = LargerAreaFirst(sah);
  float diagonal = scene->ComputeBounds().Diagonal();
  auto embree = Must(EmbreeScene::Create(*scene, {.robust = true, .context_filter = true}), "the Embree scene");

  RaySet train;
  train.rays = Must(GenerateShadowRays(*scene, sah, *view, {.resolution = 16, .seed = 7}), "the shadow rays").rays;
  train.hits = Must(AllHitsEmbree(*embree, train.rays), "the training rays' hits (Embree)");
  out->train_rays = train.rays.size();
  Kernel train_best = BestSahKernel(sah, *scene, train.rays);

  std::vector<Tree> trees;
  trees.push_back({"sah-train-order", sah, train_best, 0});
  auto build = [&](const std::string& name, SrdhBuildOptions o) {
    SrdhBuildStats st;
    trees.push_back({name, Must(BuildSrdhBvh(*scene, train, o, &st), "the SRDH build"), Kernel::kStored, st.build_ms});
  };
  SrdhBuildOptions paper = PaperBuildOptions();
  paper.fallback_kernel = train_best;
  build("srdh-paper", paper);
  SrdhBuildOptions dflt;
  ChooseFallbackOrder(sah, *scene, train.rays, &dflt);
  SrdhBuildOptions orders_only = dflt;
  orders_only.rotate = false;
  orders_only.min_rays = 16, orders_only.prior_rays = 0;
  build("srdh-orders-refined", orders_only);
  SrdhBuildOptions rotated = dflt;
  rotated.min_rays = 16, rotated.prior_rays = 0;
  build("srdh-rotated", rotated);
  build("srdh", dflt);
  SrdhBuildOptions four = dflt;
  four.kernels = SrdhBuildOptions::KernelSet::kAll;
  build("srdh-4-kernels", four);
  {
    // The same builder on every ray of the view at --res: the all-rays tree a 16x16 pre-render
    // is measured against. Still held out: the evaluation sets use other seeds.
    SrdhBuildStats st;
    trees.push_back({"srdh-all-rays", AllRaysTree(*scene, sah, *view, res, &st), Kernel::kStored, st.build_ms});
    Note(absl::StrFormat("%s: all-rays tree: %.0f ms, %.0f of them rotations and orders", out->name, st.build_ms, st.refine_ms));
  }
  {
    auto t0 = std::chrono::steady_clock::now();
    Tree t{"sah+rotate+refine", dflt.fallback_larger_area_first ? larger : sah, Kernel::kStored, 0};
    if (!dflt.fallback_larger_area_first) StoreOrder(t.bvh, dflt.fallback_kernel);
    RotateByExactCost(t.bvh, *scene, train.rays).IgnoreError();
    RefineOrders(t.bvh, *scene, train.rays).IgnoreError();
    t.build_ms = MsSince(t0);
    trees.push_back(std::move(t));
  }
  for (const Tree& t : trees) {
    out->trees.push_back(t.name);
    out->train_steps[t.name] = StepsPerRay(t, *scene, train.rays);
    out->build_ms[t.name] = t.build_ms;
  }
  out->train_steps["best-fixed"] = 1e30;
  for (Kernel k : kFixed) out->train_steps["best-fixed"] = std::min(out->train_steps["best-fixed"], StepsPerRay(sah, k, *scene, train.rays));

  Note(out->name + ": evaluation sets");
  {
    std::vector<Ray> same = Must(GenerateShadowRays(*scene, sah, *view, {.resolution = res, .seed = 2}), "the shadow rays").rays;
    out->sets.push_back(Evaluate("same view, seed 2", trees, *scene, sah, same, larger));
    out->sets.back().oracle = double(OracleSteps(sah, *scene, same)) / std::max<size_t>(1, same.size());
  }
  struct Move { const char* name; float shift, forward, yaw; };
  const Move moves[] = {{"moved right 3%, 3 deg", 0.03f, 0, 3}, {"moved left 3%, -3 deg", -0.03f, 0, -3},
                        {"moved forward 3%, 5 deg", 0, 0.03f, 5}};
  uint64_t seed = 3;
  for (const Move& m : moves) {
    float scale = InsideScale(*embree, *view, diagonal, m.shift, m.forward);
    if (scale == 0) {
      Note(absl::StrFormat("%s: %s: every such move passes through geometry; skipped", out->name, m.name));
      continue;
    }
    std::string name = scale == 1 ? std::string(m.name) : absl::StrFormat("%s (x%.2f: a wall was nearer)", m.name, scale);
    out->sets.push_back(Evaluate(name, trees, *scene, sah,
                                 Must(GenerateShadowRays(*scene, sah, MovedView(*view, diagonal, scale * m.shift, scale * m.forward, m.yaw),
                                                    {.resolution = res, .seed = seed++}), "the shadow rays").rays,
                                 larger));
  }
  Note(out->name + ": staleness path");
  // The path: sideways (right, else left), else forward, whichever is clear for the farthest.
  float best_scale = 0, sx = 0, sz = 0;
  for (auto [x, z] : {std::pair{0.10f, 0.0f}, std::pair{-0.10f, 0.0f}, std::pair{0.0f, 0.10f}}) {
    float scale = InsideScale(*embree, *view, diagonal, x, z);
    if (scale > best_scale) best_scale = scale, sx = x, sz = z;
  }
  out->path_direction = sx > 0 ? "right" : sx < 0 ? "left" : "forward";
  for (int i = 0; i <= 10; ++i) {
    float f = 0.1f * i * best_scale;  // of the clear distance
    float d = f * std::max(std::fabs(sx), std::fabs(sz));
    View v = MovedView(*view, diagonal, f * sx, f * sz, 1.0f * i);
    out->path_distance.push_back(d);
    out->path.push_back(Evaluate(absl::StrFormat("%.0f%%", 100 * d), trees, *scene, sah,
                                 Must(GenerateShadowRays(*scene, sah, v, {.resolution = std::max(32, res / 2), .seed = 20 + uint64_t(i)}), "the shadow rays").rays,
                                 larger));
  }
  return true;
}

void Write(const std::string& out, const std::vector<SceneHeldOut>& results, const std::string& command) {
  std::ofstream md(fs::path(out) / "heldout.md");
  md << "Command: `" << command << "`\n\n";
  md << "Trees trained on a 16x16 pre-render (seed 7) of each scene's view; steps per ray (exact) on that training set and on\n"
        "sets they never saw. `best fixed` is the best fixed SAH order chosen on each set itself (the strongest baseline);\n"
        "`sah-train-order` is the fixed order a server would pick from the training rays. `srdh-paper`: the paper's greedy\n"
        "builder alone; `srdh-orders-refined`: plus every node's order chosen again by the exact training cost; then tree\n"
        "rotations by the exact cost first, then the orders (`srdh-rotated`: with the paper's hard threshold of 16 rays; `srdh`,\n"
        "the default: 12 rays, and at a node n rays reach their cost blended with the SAH's, weight n/(n+16)); `srdh-4-kernels`:\n"
        "the default built with all four kernels; `srdh-all-rays`: the default trained on every ray of the view at the\n"
        "evaluation resolution (seed 1), the tree a 16x16 pre-render is compared with; `sah+rotate+refine`: the SAH tree\n"
        "under the best fixed order, rotated and refined the same way.\n"
        "Percentages: against best fixed.\n\n";
  if (results.empty()) return;
  const std::vector<std::string>& trees = results[0].trees;
  md << "| scene | set | rays | occluded | best fixed |";
  for (const auto& t : trees) md << " " << t << " |";
  md << " oracle on SAH | srdh / oracle |\n|---|---|---:|---:|---:|";
  for (size_t i = 0; i < trees.size(); ++i) md << "---:|";
  md << "---:|---:|\n";
  for (const auto& r : results) {
    md << "| " << r.name << " | training (" << r.train_rays << " rays) | " << r.train_rays << " | | " << absl::StrFormat("%.2f", r.train_steps.at("best-fixed")) << " |";
    for (const auto& t : trees)
      md << absl::StrFormat(" %.2f (%+.1f%%) |", r.train_steps.at(t), 100 * (r.train_steps.at(t) / r.train_steps.at("best-fixed") - 1));
    md << " | |\n";
    for (const auto& s : r.sets) {
      md << absl::StrFormat("| %s | %s | %zu | %.1f%% | %.2f (%s) |", r.name, s.name, s.rays, 100 * s.occluded, s.best_fixed, s.best_fixed_name);
      for (const auto& t : trees) md << absl::StrFormat(" %.2f (%+.1f%%) |", s.steps.at(t), 100 * (s.steps.at(t) / s.best_fixed - 1));
      if (s.oracle > 0) md << absl::StrFormat(" %.2f | %.2fx |\n", s.oracle, s.steps.at("srdh") / s.oracle);
      else md << " | |\n";
    }
  }
  md << "\n### Build and refinement time (ms)\n\n| scene | triangles | SAH build |";
  for (const auto& t : trees) md << " " << t << " |";
  md << "\n|---|---:|---:|";
  for (size_t i = 0; i < trees.size(); ++i) md << "---:|";
  md << "\n";
  for (const auto& r : results) {
    md << absl::StrFormat("| %s | %zu | %.1f |", r.name, r.triangles, r.sah_ms);
    for (const auto& t : trees) md << absl::StrFormat(" %.1f |", r.build_ms.at(t));
    md << "\n";
  }
  std::ofstream csv(fs::path(out) / "heldout.csv");
  csv << "scene,set,rays,occluded,best_fixed,best_fixed_order";
  for (const auto& t : trees) csv << "," << t;
  csv << "\n";
  for (const auto& r : results) {
    csv << r.name << ",training," << r.train_rays << ",," << r.train_steps.at("best-fixed") << ",";
    for (const auto& t : trees) csv << "," << r.train_steps.at(t);
    csv << "\n";
    for (const auto& s : r.sets) {
      csv << r.name << ",\"" << s.name << "\"," << s.rays << "," << s.occluded << "," << s.best_fixed << "," << s.best_fixed_name;
      for (const auto& t : trees) csv << "," << s.steps.at(t);
      csv << "\n";
    }
  }
  std::ofstream path(fs::path(out) / "staleness.csv");
  path << "scene,distance,rays,best_fixed";
  for (const auto& t : trees) path << "," << t;
  path << "\n";
  for (const auto& r : results)
    for (size_t i = 0; i < r.path.size(); ++i) {
      path << r.name << "," << r.path_distance[i] << "," << r.path[i].rays << "," << r.path[i].best_fixed;
      for (const auto& t : trees) path << "," << r.path[i].steps.at(t);
      path << "\n";
    }
}


/// --held-out-wide: wide8 nodes per ray (the counted kernel) on the held-out sets, for the
/// SAH tree collapsed under each fixed order (the best on each set: the baseline), the SRDH
/// tree collapsed greedily (today) and for its training rays (CollapseBvhForRays, variants).
struct WideVariant {
  std::string name;
  CollapseForRaysOptions o;
};
const WideVariant kWideVariants[] = {{"rays", {}},
                                     {"rays-no-reorder", {.reorder = false}},
                                     {"rays-prior0", {.prior_rays = 0}},
                                     {"rays-min4", {.reorder_min_rays = 4}},
                                     {"rays-prior64", {.prior_rays = 64}}};

struct WideRow {
  std::string scene, set;
  size_t rays = 0;
  double sah_best = 0;
  std::string sah_best_name;
  std::map<std::string, double> nodes, leaves;  ///< per ray
};

double WideNodes(const Wide8Bvh& w, const Scene& scene, const std::vector<Ray>& rays, double* leaves = nullptr) {
  std::vector<uint8_t> occ(rays.size());
  WideCounters c;
  TraceOccluded(w, scene, rays, {.threads = 0}, occ.data(), &c);
  if (leaves) *leaves = double(c.leaves_visited) / std::max<size_t>(1, rays.size());
  return double(c.nodes_visited) / std::max<size_t>(1, rays.size());
}

/// How far child orders alone could take `w` on `rays`: an occluded ray needs only the wide
/// nodes down to its shallowest occluding leaf (each node of that path taking it first); an
/// unoccluded one visits every node it enters whatever the orders. Per ray, with the actual.
struct OrderBound {
  double actual = 0, bound = 0, occluded = 0, unoccluded_share = 0;
};

OrderBound WideOrderBound(const Wide8Bvh& w, const Scene& scene, const std::vector<Ray>& rays, const RayHits& hits) {
  std::vector<uint16_t> depth(scene.TriangleCount(), std::numeric_limits<uint16_t>::max());
  std::vector<std::pair<uint32_t, uint16_t>> stack = {{0, 1}};
  while (!stack.empty()) {
    auto [index, d] = stack.back();
    stack.pop_back();
    const WideNode<8>& n = w.nodes[index];
    for (int s = 0; s < n.count; ++s) {
      const uint32_t ref = n.child[s];
      if (!IsWideLeaf(ref)) {
        stack.push_back({ref, static_cast<uint16_t>(d + 1)});
        continue;
      }
      const TrianglePack* p = w.packs.data() + LeafFirstPack(ref);
      for (uint32_t k = 0, m = LeafPackCount(ref); k < m; ++k)
        for (int lane = 0; lane < 4; ++lane)
          if (const uint32_t id = p[k].id[lane]; id != kWideEmpty) {
            uint16_t& at = depth[id & ~LeafTriangle::kAlphaBit];
            at = std::min(at, d);
          }
    }
  }
  OrderBound b;
  double unoccluded = 0;
  for (size_t i = 0; i < rays.size(); ++i) {
    const double actual = double(WideCost(w, scene, std::span<const Ray>(&rays[i], 1)).nodes_visited);
    uint16_t best = std::numeric_limits<uint16_t>::max();
    for (uint32_t t : hits.Of(i)) best = std::min(best, depth[t]);
    b.actual += actual;
    if (best == std::numeric_limits<uint16_t>::max()) {
      b.bound += actual;
      unoccluded += actual;
    } else {
      b.bound += std::min<double>(actual, best);
      b.occluded += 1;
    }
  }
  const double n = std::max<size_t>(1, rays.size());
  b.unoccluded_share = b.actual > 0 ? unoccluded / b.actual : 0;
  b.actual /= n, b.bound /= n, b.occluded /= n;
  return b;
}

bool RunSceneWide(const std::string& dir, int res, std::vector<WideRow>* rows, std::string* notes, std::string* bounds) {
  const std::string name = fs::path(dir).filename().string();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) return false;
  Note(name + ": wide trees");
  Bvh sah = Must(BuildSahBvh(*scene, {}), "the SAH build");
  float diagonal = scene->ComputeBounds().Diagonal();
  auto embree = Must(EmbreeScene::Create(*scene, {.robust = true, .context_filter = true}), "the Embree scene");
  RaySet train;
  train.rays = Must(GenerateShadowRays(*scene, sah, *view, {.resolution = 16, .seed = 7}), "the shadow rays").rays;
  train.hits = Must(AllHitsEmbree(*embree, train.rays), "the training rays' hits (Embree)");
  SrdhBuildOptions dflt;
  ChooseFallbackOrder(sah, *scene, train.rays, &dflt);
  Bvh srdh = Must(BuildSrdhBvh(*scene, train, dflt), "the SRDH build");
  std::vector<std::pair<std::string, Wide8Bvh>> sah_trees;
  for (Kernel k : kFixed) sah_trees.push_back({std::string(KernelName(k)), Must(CollapseBvh<8>(sah, k), "the wide8 collapse")});
  sah_trees.push_back({"larger-area-first", Must(CollapseBvh<8>(LargerAreaFirst(sah), Kernel::kStored), "the wide8 collapse")});
  std::vector<std::pair<std::string, Wide8Bvh>> trees;
  trees.push_back({"srdh-greedy", Must(CollapseBvh<8>(srdh, Kernel::kStored), "the wide8 collapse")});
  for (const WideVariant& v : kWideVariants) {
    CollapseForRaysStats st;
    Wide8Bvh w = Must(CollapseBvhForRays<8>(srdh, Kernel::kStored, *scene, train.rays, v.o, &st), "the wide8 collapse for the rays");
    if (absl::Status ok = ValidateWide(w, srdh, *scene); !ok.ok()) Note(name + ": " + std::string(ok.message()));
    *notes += absl::StrFormat("| %s | %s | %zu | %.3f | %.3f | %.3f | %.3f | %s | %llu | %.1f | %.1f |\n", name, v.name, train.rays.size(),
                              double(st.greedy.nodes_visited) / train.rays.size(), double(st.treelets.nodes_visited) / train.rays.size(),
                              st.emit_ms, double(st.chosen.nodes_visited) / train.rays.size(),
                              st.kept_greedy ? "greedy" : "treelets", (unsigned long long)st.reordered, trees[0].second.build_ms, w.build_ms);
    trees.push_back({v.name, std::move(w)});
  }
  auto eval = [&](const std::string& set, const std::vector<Ray>& rays) {
    WideRow r;
    r.scene = name, r.set = set, r.rays = rays.size(), r.sah_best = 1e30;
    for (const auto& [k, w] : sah_trees)
      if (double v = WideNodes(w, *scene, rays); v < r.sah_best) r.sah_best = v, r.sah_best_name = k;
    for (const auto& [k, w] : trees) r.nodes[k] = WideNodes(w, *scene, rays, &r.leaves[k]);
    rows->push_back(std::move(r));
  };
  eval("training", train.rays);
  const std::vector<Ray> same_view = Must(GenerateShadowRays(*scene, sah, *view, {.resolution = res, .seed = 2}), "the shadow rays").rays;
  eval("same view, seed 2", same_view);
  {
    const RayHits hits = Must(AllHitsEmbree(*embree, same_view), "the training rays' hits (Embree)");
    const Wide8Bvh* best = nullptr;
    for (const auto& [k, w] : sah_trees)
      if (k == rows->back().sah_best_name) best = &w;
    const Wide8Bvh* mine = nullptr;
    for (const auto& [k, w] : trees)
      if (k == "rays") mine = &w;
    if (best && mine) {
      const OrderBound a = WideOrderBound(*best, *scene, same_view, hits), b = WideOrderBound(*mine, *scene, same_view, hits);
      *bounds += absl::StrFormat("| %s | %.1f%% | %.3f | %.3f | %.0f%% | %.3f | %.3f | %.0f%% | %+.1f%% | %+.1f%% |\n", name, 100 * a.occluded,
                                 a.actual, a.bound, 100 * a.unoccluded_share, b.actual, b.bound, 100 * b.unoccluded_share,
                                 100 * (b.actual / a.actual - 1), 100 * (b.bound / a.actual - 1));
    }
  }
  struct Move { const char* name; float shift, forward, yaw; };
  const Move moves[] = {{"moved right 3%, 3 deg", 0.03f, 0, 3}, {"moved left 3%, -3 deg", -0.03f, 0, -3},
                        {"moved forward 3%, 5 deg", 0, 0.03f, 5}};
  uint64_t seed = 3;
  for (const Move& m : moves) {
    float scale = InsideScale(*embree, *view, diagonal, m.shift, m.forward);
    if (scale == 0) continue;
    eval(scale == 1 ? std::string(m.name) : absl::StrFormat("%s (x%.2f)", m.name, scale),
         Must(GenerateShadowRays(*scene, sah, MovedView(*view, diagonal, scale * m.shift, scale * m.forward, m.yaw), {.resolution = res, .seed = seed++}), "the shadow rays").rays);
  }
  return true;
}

void WriteWide(const std::string& out, const std::vector<WideRow>& rows, const std::string& notes, const std::string& bounds,
               const std::string& command) {
  std::ofstream md(fs::path(out) / "heldout_wide.md");
  md << "Command: `" << command << "`\n\nWide8 nodes per ray (exact, the counted kernel); `sah best`: the SAH tree collapsed under\n"
        "each fixed order and larger-area-first, the best on each set itself. Percentages against it; leaves per ray in brackets.\n\n";
  std::vector<std::string> names = {"srdh-greedy"};
  for (const WideVariant& v : kWideVariants) names.push_back(v.name);
  md << "| scene | set | rays | sah best |";
  for (const auto& n : names) md << " " << n << " |";
  md << "\n|---|---|---:|---:|";
  for (size_t i = 0; i < names.size(); ++i) md << "---:|";
  md << "\n";
  std::ofstream csv(fs::path(out) / "heldout_wide.csv");
  csv << "scene,set,rays,sah_best,sah_best_order";
  for (const auto& n : names) csv << "," << n << "," << n << "_leaves";
  csv << "\n";
  for (const WideRow& r : rows) {
    md << absl::StrFormat("| %s | %s | %zu | %.3f (%s) |", r.scene, r.set, r.rays, r.sah_best, r.sah_best_name);
    csv << r.scene << ",\"" << r.set << "\"," << r.rays << "," << r.sah_best << "," << r.sah_best_name;
    for (const auto& n : names) {
      md << absl::StrFormat(" %.3f (%+.1f%%) [%.2f] |", r.nodes.at(n), 100 * (r.nodes.at(n) / r.sah_best - 1), r.leaves.at(n));
      csv << "," << r.nodes.at(n) << "," << r.leaves.at(n);
    }
    md << "\n";
    csv << "\n";
  }
  md << "\n### On the training rays (wide8 nodes per ray, exact: WideCost)\n\n"
        "| scene | variant | rays | greedy | treelets (orders kept) | emit ms | chosen | kept | octant orders changed | greedy ms | for-rays ms |\n"
        "|---|---|---:|---:|---:|---:|---:|---|---:|---:|---:|\n" << notes;
  md << "\n### How far child orders alone could go (same view, seed 2)\n\n"
        "Per ray, the fewest wide8 nodes any per-node child order could visit: an occluded ray the nodes down to its "
        "shallowest occluding leaf (every hit from Embree's all-hits pass), an unoccluded one every node it enters (orders "
        "cannot change that). `unoccl.`: the share of the visits made by rays nothing occludes. Last two columns: the SRDH "
        "tree collapsed for the rays against the SAH tree's best fixed order, as it is and at its order bound.\n\n"
        "| scene | occluded | SAH best: nodes | its order bound | unoccl. | SRDH for rays: nodes | its order bound | unoccl. | "
        "SRDH vs SAH | SRDH's bound vs SAH |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n" << bounds;
}

/// --sparse-rays: more signal from a 16x16 pre-render. Each training set is built into an SRDH
/// tree (the server's defaults) and its wide8 collapse for those rays; judged on the held-out
/// sets in binary steps (against the SAH tree's best fixed order) and wide8 nodes (against the
/// SAH wide8 tree's best fixed order), with the build's whole time against the SAH build's.
struct SparseVariant {
  std::string name;
  ShadowRayOptions o;
};
const SparseVariant kSparseVariants[] = {
    {"16x16", {.resolution = 16, .seed = 7}},
    {"16x16, 4 light samples", {.resolution = 16, .seed = 7, .light_samples = 4}},
    {"16x16 + bounce", {.resolution = 16, .seed = 7, .bounces = 1}},
    {"16x16, 4 samples + bounce", {.resolution = 16, .seed = 7, .light_samples = 4, .bounces = 1}},
    {"16x16, 16 samples + bounce", {.resolution = 16, .seed = 7, .light_samples = 16, .bounces = 1}},
    {"32x32 (4x the pixels)", {.resolution = 32, .seed = 7}},
    {"64x64 (16x the pixels)", {.resolution = 64, .seed = 7}},
    {"128x128 (64x)", {.resolution = 128, .seed = 7}},
};

struct SparseRow {
  std::string scene, variant;
  size_t triangles = 0, rays = 0;
  double build_ms = 0, sah_ms = 0;
  std::vector<double> binary, wide;  ///< per held-out set: fraction against the baseline (-0.2: 20% fewer)
  std::vector<double> phases;        ///< ms: all hits, fallback order, SRDH build, rotations + refinement, wide collapse
  std::vector<double> octant;        ///< binary, with per-octant orders refined on the training rays (octant_orders.h)
  std::vector<double> vs_all;        ///< binary steps per held-out set against the all-rays tree's (0.06: 6% more)
  double octant_ms = 0;
};

bool RunSceneSparse(const std::string& dir, int res, std::vector<SparseRow>* rows) {
  const std::string name = fs::path(dir).filename().string();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) return false;
  Note(name + ": sparse rays");
  double sah_ms = 0;
  BuildSahBvh(*scene, {}).IgnoreError();  // a warm-up: the process's first build also pays for its first page faults
  Bvh sah = Must(BuildSahBvh(*scene, {}, &sah_ms), "the SAH build");
  float diagonal = scene->ComputeBounds().Diagonal();
  auto embree = Must(EmbreeScene::Create(*scene, {.robust = true, .context_filter = true}), "the Embree scene");
  Bvh larger = LargerAreaFirst(sah);
  std::vector<std::vector<Ray>> sets = {Must(GenerateShadowRays(*scene, sah, *view, {.resolution = res, .seed = 2}), "the shadow rays").rays};
  struct Move { float shift, forward, yaw; };
  uint64_t seed = 3;
  for (Move m : {Move{0.03f, 0, 3}, Move{-0.03f, 0, -3}, Move{0, 0.03f, 5}})
    if (float scale = InsideScale(*embree, *view, diagonal, m.shift, m.forward); scale > 0)
      sets.push_back(Must(GenerateShadowRays(*scene, sah, MovedView(*view, diagonal, scale * m.shift, scale * m.forward, m.yaw),
                                        {.resolution = res, .seed = seed++}), "the shadow rays").rays);
  std::vector<double> best_binary, best_wide;
  const SahBaseline baseline(sah);
  for (const auto& rays : sets) {
    best_binary.push_back(baseline.BestSteps(*scene, rays));
    best_wide.push_back(baseline.BestWideNodes(*scene, rays));
  }
  // The all-rays tree the sparse sets are measured against (still held out: the evaluation
  // sets use other seeds).
  std::vector<double> all_steps;
  {
    Bvh all_tree = AllRaysTree(*scene, sah, *view, res);
    for (const auto& rays : sets) all_steps.push_back(StepsPerRay(all_tree, Kernel::kStored, *scene, rays));
  }
  for (const SparseVariant& v : kSparseVariants) {
    auto t0 = std::chrono::steady_clock::now();
    RaySet train;
    train.rays = Must(GenerateShadowRays(*scene, sah, *view, v.o), "the shadow rays").rays;
    auto t1 = std::chrono::steady_clock::now();
    train.hits = Must(AllHitsEmbree(*embree, train.rays), "the training rays' hits (Embree)");
    auto t2 = std::chrono::steady_clock::now();
    SrdhBuildOptions o;
    ChooseFallbackOrder(sah, *scene, train.rays, &o);
    auto t3 = std::chrono::steady_clock::now();
    SrdhBuildStats st;
    Bvh srdh = Must(BuildSrdhBvh(*scene, train, o, &st), "the SRDH build");
    auto t4 = std::chrono::steady_clock::now();
    Wide8Bvh wide = Must(CollapseBvhForRays<8>(srdh, Kernel::kStored, *scene, train.rays), "the wide8 collapse for the rays");
    SparseRow r{name, v.name, scene->TriangleCount(), train.rays.size(), MsSince(t0) - MsBetween(t0, t1), sah_ms, {}, {}};
    r.phases = {MsBetween(t1, t2), MsBetween(t2, t3), MsBetween(t3, t4) - st.refine_ms, st.refine_ms, MsBetween(t4, std::chrono::steady_clock::now())};
#if SRDH_EXPERIMENTS
    // Direction-aware binary orders (an experiment beside the tree: octant_orders.h).
    std::vector<uint8_t> masks = MasksOfStoredOrders(srdh);
    if (std::abs(OctantStepsPerRay(srdh, *scene, sets[0], masks) - StepsPerRay(srdh, Kernel::kStored, *scene, sets[0])) > 1e-9)
      Note(name + ": the stored orders' masks do not traverse as the stored orders");
    auto t5 = std::chrono::steady_clock::now();
    const int octant_min_rays = 16;  // of an octant at a node: below, too few to tell (4 and 64 measured within 0.5 points of it)
    RefineOctantOrders(srdh, *scene, train.rays, masks, octant_min_rays);
    r.octant_ms = MsSince(t5);
#endif
    for (size_t i = 0; i < sets.size(); ++i) {
      const double steps = StepsPerRay(srdh, Kernel::kStored, *scene, sets[i]);
      r.binary.push_back(steps / best_binary[i] - 1);
      r.vs_all.push_back(steps / all_steps[i] - 1);
#if SRDH_EXPERIMENTS
      r.octant.push_back(OctantStepsPerRay(srdh, *scene, sets[i], masks) / best_binary[i] - 1);
#endif
      r.wide.push_back(WideNodes(wide, *scene, sets[i]) / best_wide[i] - 1);
    }
    rows->push_back(std::move(r));
  }
  return true;
}

void WriteSparse(const std::string& out, const std::vector<SparseRow>& rows, const std::string& command) {
  std::ofstream md(fs::path(out) / "sparse_rays.md");
  md << "Command: `" << command << "`\n\n"
        "Training sets from the scene's view (light-sample seed 7); evaluation on the held-out sets (the same view at --res "
        "with seed 2, and the moved cameras). binary: SRDH steps per ray against the SAH tree's best fixed order on each "
        "set; wide8: the SRDH tree collapsed for its training rays, wide8 nodes per ray against the SAH wide8 tree's best "
        "fixed order on each set; mean over the sets (worst in brackets). build: the training rays' all-hits, the fallback "
        "order, the SRDH build with rotations and refinement, and the wide collapse, against the SAH build.\n\n"
        "Phases of the build, ms: all hits (Embree), the fallback order, the SRDH build, its rotations and refinement, the "
        "wide collapse for the rays (the pre-render itself is not counted).\n\n"
        "`binary, octant orders`: the same SRDH tree with each node's child order chosen per direction octant by the exact "
        "steps of the training rays (an experiment kept beside the tree, tests/bench/octant_orders.h; `ms`: that refinement's "
        "time; `-` when srdh-experiment is built without -DSRDH_EXPERIMENTS=ON).\n\n"
        "`vs all rays`: binary steps against the SRDH tree built from every ray of the view at --res (seed 1), mean over "
        "the held-out sets (worst in brackets).\n\n"
        "| scene | training | rays | binary steps | vs all rays | binary, octant orders | wide8 nodes | build ms | x SAH build | phases ms | octant ms |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|\n";
  std::ofstream csv(fs::path(out) / "sparse_rays.csv");
  csv << "scene,training,triangles,rays,binary_mean,binary_worst,vs_all_mean,vs_all_worst,octant_mean,octant_worst,wide_mean,wide_worst,build_ms,sah_ms,octant_ms\n";
  for (const SparseRow& r : rows) {
    auto mean = [](const std::vector<double>& v) { double s = 0; for (double x : v) s += x; return v.empty() ? 0 : s / v.size(); };
    auto worst = [](const std::vector<double>& v) { return v.empty() ? 0 : *std::max_element(v.begin(), v.end()); };
    const bool octant = !r.octant.empty();  // measured only in a build with the experiments
    const std::string octant_md = octant ? absl::StrFormat("%+.1f%% (%+.1f%%)", 100 * mean(r.octant), 100 * worst(r.octant)) : "-";
    const std::string octant_ms_md = octant ? absl::StrFormat("%.0f", r.octant_ms) : "-";
    md << absl::StrFormat("| %s | %s | %zu | %+.1f%% (%+.1f%%) | %+.1f%% (%+.1f%%) | %s | %+.1f%% (%+.1f%%) | %.0f | %.2f | %.0f / %.0f / %.0f / %.0f / %.0f | %s |\n",
                          r.scene, r.variant, r.rays, 100 * mean(r.binary), 100 * worst(r.binary), 100 * mean(r.vs_all), 100 * worst(r.vs_all),
                          octant_md,
                          100 * mean(r.wide), 100 * worst(r.wide), r.build_ms, r.build_ms / std::max(1e-9, r.sah_ms), r.phases[0], r.phases[1],
                          r.phases[2], r.phases[3], r.phases[4], octant_ms_md);
    csv << r.scene << ",\"" << r.variant << "\"," << r.triangles << "," << r.rays << "," << mean(r.binary) << "," << worst(r.binary) << ","
        << mean(r.vs_all) << "," << worst(r.vs_all) << ",";
    if (octant) csv << mean(r.octant) << "," << worst(r.octant);
    else csv << ",";  // empty fields: not measured
    csv << "," << mean(r.wide) << "," << worst(r.wide) << "," << r.build_ms << "," << r.sah_ms << ",";
    if (octant) csv << r.octant_ms;
    csv << "\n";
  }
}

/// --wide-cost-fit: does the wide cost (nodes and leaf packs a ray visits, the counted kernel's
/// exact counts) predict the time per ray? Per scene, the SAH tree under every fixed order and
/// the SRDH tree collapsed greedily and for its 16x16 rays, all wide8, on the held-out view set;
/// one least-squares fit across every scene: ns/ray = a * nodes + b * leaves + c.
struct CostPoint {
  std::string scene, tree;
  double nodes = 0, leaves = 0, ns = 0;
};

double MedianNsPerRay(const Wide8Bvh& w, const Scene& scene, const std::vector<Ray>& rays, int repeats) {
  std::vector<uint8_t> occ(rays.size());
  std::vector<double> ns;
  for (int i = 0; i < repeats; ++i)
    ns.push_back(1e9 * TraceOccluded(w, scene, rays, {.threads = 1}, occ.data()).seconds / std::max<size_t>(1, rays.size()));
  std::sort(ns.begin(), ns.end());
  return ns[ns.size() / 2];
}

void CostPoints(const std::string& dir, int res, int repeats, std::vector<CostPoint>* out) {
  const std::string name = fs::path(dir).filename().string();
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) return;
  Note(name + ": wide cost against time");
  Bvh sah = Must(BuildSahBvh(*scene, {}), "the SAH build");
  auto embree = Must(EmbreeScene::Create(*scene, {.robust = true, .context_filter = true}), "the Embree scene");
  RaySet train;
  train.rays = Must(GenerateShadowRays(*scene, sah, *view, {.resolution = 16, .seed = 7}), "the shadow rays").rays;
  train.hits = Must(AllHitsEmbree(*embree, train.rays), "the training rays' hits (Embree)");
  SrdhBuildOptions o;
  ChooseFallbackOrder(sah, *scene, train.rays, &o);
  Bvh srdh = Must(BuildSrdhBvh(*scene, train, o), "the SRDH build");
  std::vector<std::pair<std::string, Wide8Bvh>> trees;
  for (Kernel k : kFixed) trees.push_back({"sah " + std::string(KernelName(k)), Must(CollapseBvh<8>(sah, k), "the wide8 collapse")});
  trees.push_back({"sah larger-area-first", Must(CollapseBvh<8>(LargerAreaFirst(sah), Kernel::kStored), "the wide8 collapse")});
  trees.push_back({"srdh greedy", Must(CollapseBvh<8>(srdh, Kernel::kStored), "the wide8 collapse")});
  trees.push_back({"srdh for rays", Must(CollapseBvhForRays<8>(srdh, Kernel::kStored, *scene, train.rays), "the wide8 collapse for the rays")});
  std::vector<Ray> rays = Must(GenerateShadowRays(*scene, sah, *view, {.resolution = res, .seed = 2}), "the shadow rays").rays;
  for (const auto& [tree, w] : trees) {
    WideCounters c = WideCost(w, *scene, rays);
    double n = std::max<size_t>(1, rays.size());
    out->push_back({name, tree, c.nodes_visited / n, c.leaves_visited / n, MedianNsPerRay(w, *scene, rays, repeats)});
  }
}

/// Least squares for ns = a * nodes + b * leaves + c (normal equations, 3x3).
std::array<double, 3> FitCost(const std::vector<CostPoint>& p) {
  double m[3][4] = {};
  for (const CostPoint& q : p) {
    const double x[3] = {q.nodes, q.leaves, 1};
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) m[i][j] += x[i] * x[j];
      m[i][3] += x[i] * q.ns;
    }
  }
  for (int i = 0; i < 3; ++i) {  // Gauss-Jordan with partial pivoting
    int piv = i;
    for (int r = i + 1; r < 3; ++r) if (std::fabs(m[r][i]) > std::fabs(m[piv][i])) piv = r;
    for (int c = 0; c < 4; ++c) std::swap(m[i][c], m[piv][c]);
    if (m[i][i] == 0) return {0, 0, 0};
    for (int r = 0; r < 3; ++r) {
      if (r == i) continue;
      double f = m[r][i] / m[i][i];
      for (int c = i; c < 4; ++c) m[r][c] -= f * m[i][c];
    }
  }
  return {m[0][3] / m[0][0], m[1][3] / m[1][1], m[2][3] / m[2][2]};
}

void WriteCostFit(const std::string& out, const std::vector<CostPoint>& p, int res, int repeats, const std::string& command) {
  std::array<double, 3> f = FitCost(p);
  double mean = 0, ss_tot = 0, ss_res = 0;
  for (const CostPoint& q : p) mean += q.ns / p.size();
  std::vector<double> rel;
  for (const CostPoint& q : p) {
    double pred = f[0] * q.nodes + f[1] * q.leaves + f[2];
    ss_tot += (q.ns - mean) * (q.ns - mean);
    ss_res += (q.ns - pred) * (q.ns - pred);
    rel.push_back(std::fabs(pred / q.ns - 1));
  }
  std::vector<double> sorted = rel;
  std::sort(sorted.begin(), sorted.end());
  // Per scene: is the tree the model calls cheapest the fastest measured, and how far is it?
  std::map<std::string, std::vector<const CostPoint*>> by;
  for (const CostPoint& q : p) by[q.scene].push_back(&q);
  int agree = 0;
  std::ofstream md(fs::path(out) / "wide_cost_fit.md");
  md << "Command: `" << command << "`\n\nWide8 trees (the SAH tree under each fixed order and larger-area-first, the SRDH tree from a 16x16 "
     << "pre-render collapsed greedily and for its rays) on the view's shadow rays at " << res << "x" << res << " (seed 2, which the trees "
     << "never saw); nodes and leaves per ray are the counted kernel's exact counts, ns per ray the single-ray wide kernel on one thread "
     << "(median of " << repeats << "). One fit across every scene: ns/ray = a * nodes + b * leaves + c.\n\n"
     << absl::StrFormat("**a = %.2f ns per node, b = %.2f ns per leaf pack, c = %.1f ns per ray; R^2 = %.3f over %zu trees; |error| median "
                        "%.1f%%, 90th percentile %.1f%%, max %.1f%%.**\n\n",
                        f[0], f[1], f[2], ss_tot > 0 ? 1 - ss_res / ss_tot : 0, p.size(), 100 * sorted[sorted.size() / 2],
                        100 * sorted[sorted.size() * 9 / 10], 100 * sorted.back())
     << "| scene | tree | nodes/ray | leaves/ray | ns/ray | predicted | error |\n|---|---|---:|---:|---:|---:|---:|\n";
  for (size_t i = 0; i < p.size(); ++i) {
    const CostPoint& q = p[i];
    double pred = f[0] * q.nodes + f[1] * q.leaves + f[2];
    md << absl::StrFormat("| %s | %s | %.3f | %.3f | %.1f | %.1f | %+.1f%% |\n", q.scene, q.tree, q.nodes, q.leaves, q.ns, pred, 100 * (pred / q.ns - 1));
  }
  md << "\n| scene | cheapest by the model | fastest measured | the model's pick, ns/ray over the fastest |\n|---|---|---|---:|\n";
  for (const auto& [scene, qs] : by) {
    const CostPoint *model = qs[0], *fast = qs[0];
    for (const CostPoint* q : qs) {
      if (f[0] * q->nodes + f[1] * q->leaves < f[0] * model->nodes + f[1] * model->leaves) model = q;
      if (q->ns < fast->ns) fast = q;
    }
    agree += model == fast;
    md << absl::StrFormat("| %s | %s | %s | %.3f |\n", scene, model->tree, fast->tree, model->ns / fast->ns);
  }
  md << absl::StrFormat("\nThe model's cheapest tree is the fastest measured on %d of %zu scenes.\n", agree, by.size());
}
}  // namespace

SahBaseline::SahBaseline(const Bvh& sah) : sah_(sah), larger_(LargerAreaFirst(sah)) {
  for (Kernel k : kFixed) wides_.push_back(Must(CollapseBvh<8>(sah, k), "the wide8 collapse"));
  wides_.push_back(Must(CollapseBvh<8>(larger_, Kernel::kStored), "the wide8 collapse"));
}

double SahBaseline::BestSteps(const Scene& scene, const std::vector<Ray>& rays) const {
  double best = StepsPerRay(larger_, Kernel::kStored, scene, rays);
  for (Kernel k : kFixed) best = std::min(best, StepsPerRay(sah_, k, scene, rays));
  return best;
}

double SahBaseline::BestWideNodes(const Scene& scene, const std::vector<Ray>& rays) const {
  double best = std::numeric_limits<double>::infinity();
  for (const Wide8Bvh& w : wides_) best = std::min(best, WideNodes(w, scene, rays));
  return best;
}

std::vector<std::pair<std::string, std::vector<Ray>>> HeldOutSets(const Scene& scene, const Bvh& sah, const View& view, int res) {
  auto embree = Must(EmbreeScene::Create(scene, {.robust = true}), "the Embree scene");
  const float diagonal = scene.ComputeBounds().Diagonal();
  std::vector<std::pair<std::string, std::vector<Ray>>> sets;
  sets.push_back({"same view, seed 2", Must(GenerateShadowRays(scene, sah, view, {.resolution = res, .seed = 2}), "the shadow rays").rays});
  struct Move { const char* name; float shift, forward, yaw; };
  uint64_t seed = 3;
  for (Move m : {Move{"moved right 3%, 3 deg", 0.03f, 0, 3}, Move{"moved left 3%, -3 deg", -0.03f, 0, -3}, Move{"moved forward 3%, 5 deg", 0, 0.03f, 5}})
    if (float scale = InsideScale(*embree, view, diagonal, m.shift, m.forward); scale > 0)
      sets.push_back({scale == 1 ? std::string(m.name) : absl::StrFormat("%s (x%.2f)", m.name, scale),
                      Must(GenerateShadowRays(scene, sah, MovedView(view, diagonal, scale * m.shift, scale * m.forward, m.yaw),
                                              {.resolution = res, .seed = seed++}), "the shadow rays").rays});
  return sets;
}

Bvh AllRaysTree(const Scene& scene, const Bvh& sah, const View& view, int res, SrdhBuildStats* stats) {
  auto embree = Must(EmbreeScene::Create(scene, {.robust = true, .context_filter = true}), "the Embree scene");
  RaySet all;
  all.rays = Must(GenerateShadowRays(scene, sah, view, {.resolution = res, .seed = 1}), "the shadow rays").rays;
  all.hits = Must(AllHitsEmbree(*embree, all.rays), "the training rays' hits (Embree)");
  SrdhBuildOptions o;
  ChooseFallbackOrder(sah, scene, all.rays, &o);
  return Must(BuildSrdhBvh(scene, all, o, stats), "the SRDH build");
}

int RunHeldOut(const std::vector<std::string>& dirs, const std::string& out, int res, const std::string& command) {
  std::vector<SceneHeldOut> results;
  for (const std::string& d : dirs) {
    SceneHeldOut r;
    if (RunScene(d, res, &r)) results.push_back(std::move(r));
    Write(out, results, command);
  }
  std::printf("%s\n", (fs::path(out) / "heldout.md").string().c_str());
  return 0;
}

int RunHeldOutWide(const std::vector<std::string>& dirs, const std::string& out, int res, const std::string& command) {
  std::vector<WideRow> rows;
  std::string notes, bounds;
  for (const std::string& d : dirs) {
    RunSceneWide(d, res, &rows, &notes, &bounds);
    WriteWide(out, rows, notes, bounds, command);
  }
  std::printf("%s\n", (fs::path(out) / "heldout_wide.md").string().c_str());
  return 0;
}

}  // namespace srdh::bench

namespace srdh::bench {

int RunSparseRays(const std::vector<std::string>& dirs, const std::string& out, int res, const std::string& command) {
  std::vector<SparseRow> rows;
  for (const std::string& d : dirs) {
    RunSceneSparse(d, res, &rows);
    WriteSparse(out, rows, command);
  }
  std::printf("%s\n", (fs::path(out) / "sparse_rays.md").string().c_str());
  return 0;
}

}  // namespace srdh::bench

namespace srdh::bench {

int RunWideCostFit(const std::vector<std::string>& dirs, const std::string& out, int res, const std::string& command) {
  std::vector<CostPoint> points;
  for (const std::string& d : dirs) {
    CostPoints(d, res, 5, &points);
    WriteCostFit(out, points, res, 5, command);
  }
  std::printf("%s\n", (fs::path(out) / "wide_cost_fit.md").string().c_str());
  return 0;
}

}  // namespace srdh::bench
