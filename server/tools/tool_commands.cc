#include "tools/tool_commands.h"

#include <cstdio>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <chrono>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/bvh/sah_builder.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "core/simd/simd.h"
#include "core/util/timer.h"

namespace srdh::tool {
namespace {

using nlohmann::json;

/// Progress lines go to stderr so that stdout stays machine-readable.
void Note(const CommonOptions& c, const std::string& line) {
  if (!c.quiet) std::fprintf(stderr, "srdh-tool: %s\n", line.c_str());
}

struct Loaded {
  Scene scene;
  Bvh bvh;
  double load_ms = 0, build_ms = 0;
};

/// With `frame`, the scene is moved into the frame it needs (core/scene/frame.h), as the
/// server does; rays traced against it must then be moved too (SceneFrame::ToLocal).
absl::StatusOr<Loaded> LoadAndBuild(const CommonOptions& c, const std::string& path, bool frame = false) {
  Loaded out;
  auto t0 = std::chrono::steady_clock::now();
  Note(c, absl::StrCat("loading ", path));
  absl::StatusOr<Scene> scene = LoadScene(path);
  if (!scene.ok()) return scene.status();
  out.scene = std::move(*scene);
  if (frame) ApplySceneFrame(out.scene);
  out.load_ms = MsSince(t0);
  for (const std::string& w : out.scene.warnings) Note(c, absl::StrCat("warning: ", w));
  Note(c, absl::StrFormat("%zu triangles in %.0f ms; building the SAH tree", out.scene.TriangleCount(), out.load_ms));
  SahBuildOptions bo;
  bo.spatial_splits = c.spatial_splits;
  absl::StatusOr<Bvh> bvh = BuildSahBvh(out.scene, bo, &out.build_ms);
  if (!bvh.ok()) return bvh.status();
  out.bvh = std::move(*bvh);
  return out;
}

absl::Status WriteJson(const std::string& path, const json& j) {
  std::string text = j.dump(2) + "\n";
  if (path == "-") {
    std::fwrite(text.data(), 1, text.size(), stdout);
    return absl::OkStatus();
  }
  return WriteFileAtomically(path, {reinterpret_cast<const uint8_t*>(text.data()), text.size()});
}

struct SrdhTree {
  Bvh bvh;
  std::vector<Ray> train;  ///< in the scene's frame: what the wide collapse is chosen for
};

/// Stages 2 and 3 on the loaded scene's SAH tree; records their times and figures in `j`.
absl::StatusOr<SrdhTree> BuildSrdhFromRays(const CommonOptions& c, const TraceCmdOptions& o, const Loaded& l,
                                           std::vector<Ray> train, json* j) {
  RaySet set;
  set.rays = std::move(train);
  Note(c, absl::StrFormat("all-hits pass over %zu training rays (%s)", set.rays.size(), o.all_hits));
  auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<RayHits> hits;
  if (o.all_hits == "embree") {
    auto embree = EmbreeScene::Create(l.scene, {.robust = true, .context_filter = true});
    if (!embree.ok()) return embree.status();
    t0 = std::chrono::steady_clock::now();
    hits = AllHitsEmbree(**embree, set.rays, {.threads = c.threads});
  } else {
    hits = AllHits(l.bvh, l.scene, set.rays, {.threads = c.threads});
  }
  if (!hits.ok()) return hits.status();
  double all_hits_ms = MsSince(t0);
  set.hits = std::move(*hits);
  SrdhBuildOptions bo;
  bo.bins = o.srdh_bins;
  bo.kernels = o.srdh_kernels == "front-back" ? SrdhBuildOptions::KernelSet::kFrontBack
               : o.srdh_kernels == "all"      ? SrdhBuildOptions::KernelSet::kAll
                                              : SrdhBuildOptions::KernelSet::kLeftRight;
  bo.miss_weight = o.srdh_miss == "area" ? SrdhBuildOptions::MissWeight::kAreaRatio
                                         : SrdhBuildOptions::MissWeight::kExact;
  bo.min_rays = o.srdh_min_rays;
  bo.prior_rays = o.srdh_prior_rays;
  bo.subtree_cost = o.srdh_subtree == "count" ? SrdhBuildOptions::SubtreeCost::kTriangleCount
                                              : SrdhBuildOptions::SubtreeCost::kHitAware;
  bo.threads = c.threads;
  bo.refine = o.srdh_refine;
  bo.occluders = o.srdh_occluders;
  bo.rotate = o.srdh_rotate_passes > 0;
  bo.rotate_passes = o.srdh_rotate_passes;
  ChooseFallbackOrder(l.bvh, l.scene, set.rays, &bo, c.threads);
  if (o.srdh_silent == "restrict") bo.sah_tree = &l.bvh;
  Note(c, absl::StrFormat("%zu hits in %.0f ms; building the SRDH tree", set.hits.triangles.size(), all_hits_ms));
  SrdhBuildStats st;
  absl::StatusOr<Bvh> bvh = BuildSrdhBvh(l.scene, set, bo, &st);
  if (!bvh.ok()) return bvh.status();
  (*j)["build_ms"] = {{"sah", l.build_ms}, {"all_hits", all_hits_ms}, {"srdh", st.build_ms}};
  // What was done: restrict falls back to fresh builds where the SAH tree cannot be restricted
  // (built with spatial splits, it references some triangles twice).
  if (o.srdh_silent == "restrict" && st.restricted_subtrees == 0 && st.sah_fallback_nodes > 0)
    Note(c, "the SAH tree references some triangles twice (spatial splits) and cannot be restricted: silent subtrees built afresh");
  (*j)["srdh_silent"] = st.restricted_subtrees > 0 ? "restrict" : "fresh";
  (*j)["srdh_restricted_subtrees"] = st.restricted_subtrees;
  (*j)["training_rays"] = set.rays.size();
  (*j)["training_hits"] = set.hits.triangles.size();
  (*j)["srdh"] = {{"nodes", bvh->nodes.size()}, {"depth", bvh->depth}, {"bytes", bvh->MemoryBytes()},
                  {"sah_fallback_nodes", st.sah_fallback_nodes}, {"bins", bo.bins},
                  {"occluders", {{"on", bo.occluders}, {"nodes", st.occluder_nodes}, {"triangles", st.occluder_triangles}}},
                  {"fallback_kernel", bo.fallback_larger_area_first ? std::string("larger-area-first") : std::string(KernelName(bo.fallback_kernel))},
                  {"refine", {{"orders", bo.refine}, {"rotate_passes", bo.rotate ? bo.rotate_passes : 0}, {"rotations", st.rotations},
                              {"ms", st.refine_ms}, {"training_steps_built", st.steps_built},
                              {"training_steps_refined", st.steps_refined}}},
                  {"kernels", o.srdh_kernels}, {"miss_weight", o.srdh_miss}, {"subtree_cost", o.srdh_subtree},
                  {"stored_kernels", {{"left", st.kernel_count[0]}, {"right", st.kernel_count[1]},
                                      {"front-to-back", st.kernel_count[2]}, {"back-to-front", st.kernel_count[3]}}}};
  return SrdhTree{std::move(*bvh), std::move(set.rays)};
}

/// Traces `rays` on `bvh` (binary under `kernel`) or its wide collapse, one ray at a time or
/// as octant streams, as --layout asks, and records the work in `j`: the binary traversal's
/// steps, the wide counted variant's, and the stream kernel's own counters.
/// The wide layouts are collapsed for `collapse_rays` (as the server collapses an SRDH tree
/// for its ray set), greedily by area when it is empty (as the server's SAH tree).
absl::StatusOr<TraceStats> TraceOnLayout(const CommonOptions& c, const TraceCmdOptions& o, const Bvh& bvh, const Scene& scene,
                                         std::span<const Ray> rays, Kernel kernel, uint64_t seed, uint8_t* occ, json* j,
                                         std::span<const Ray> collapse_rays = {}) {
  std::string_view name = o.layout;
  const bool stream = name == "stream" || name.ends_with("-stream");
  if (name.ends_with("-stream")) name.remove_suffix(std::string_view("-stream").size());
  std::optional<Layout> layout = name == "default" ? std::optional<Layout>(kernel == Kernel::kRandom ? Layout::kBinary : DefaultWideLayout())
                                 : name == "stream"  ? std::optional<Layout>(DefaultWideLayout())
                                                     : ParseLayout(name);
  if (!layout || (stream && *layout == Layout::kBinary))
    return absl::InvalidArgumentError(absl::StrCat("unknown layout '", o.layout,
                                                   "' (binary, wide4, wide8, wide4-stream, wide8-stream, stream, default)"));
  if (o.stream_set && !stream)
    return absl::InvalidArgumentError(absl::StrCat("--stream-width, --stream-cache and --stream-single-below set the stream walk; layout ",
                                                   std::string(LayoutName(*layout)), " is walked one ray at a time (use --layout stream, wide4-stream "
                                                   "or wide8-stream)"));
  (*j)["layout"] = std::string(LayoutName(*layout)) + (stream ? "-stream" : "");
  const Precision precision = o.precision == "robust" ? Precision::kRobust : Precision::kFast;
  (*j)["precision"] = o.precision;
  (*j)["alpha"] = o.alpha;
  const AlphaMode alpha = o.alpha == "opaque" ? AlphaMode::kOpaque : AlphaMode::kExact;
  auto binary_counts = [&](const TraceStats& stats) {
    (*j)["traversal_steps"] = stats.counters.traversal_steps;
    (*j)["steps_per_ray"] = rays.empty() ? 0.0 : double(stats.counters.traversal_steps) / rays.size();
    (*j)["leaves_visited"] = stats.counters.leaves_visited;
    (*j)["triangles_tested"] = stats.counters.triangles_tested;
  };
  if (*layout == Layout::kBinary) {
    Note(c, absl::StrFormat("tracing %zu rays, binary layout, kernel %s, %s precision", rays.size(), KernelName(kernel), o.precision));
    TraceStats stats = TraceOccluded(bvh, scene, rays, {.kernel = kernel, .seed = seed, .threads = c.threads, .precision = precision, .alpha = alpha}, occ);
    binary_counts(stats);
    return stats;
  }
  absl::StatusOr<WideTree> wide = collapse_rays.empty() ? WideTree::Build(bvh, kernel, *layout)
                                                        : WideTree::BuildForRays(bvh, kernel, scene, collapse_rays, *layout);
  if (!wide.ok()) return wide.status();
  const char* collapse = collapse_rays.empty() ? "greedy" : "rays";
  Note(c, absl::StrFormat("collapsed to %s (%s) in %.1f ms (%.1f MiB); tracing %zu rays with %s%s", LayoutName(*layout), collapse, wide->BuildMs(),
                          wide->MemoryBytes() / 1048576.0, rays.size(), SimdSummary(),
                          stream ? absl::StrFormat(", as octant streams (groups of %d, %d cached occluders per octant, one by one "
                                                   "at %d rays or fewer)", o.stream.width, o.stream.cache, o.stream.single_below)
                                 : std::string()));
  TraceOptions to{.threads = c.threads, .precision = precision, .alpha = alpha};
  if (stream) to.stream = o.stream;
  TraceStats stats = wide->Occluded(scene, rays, to, occ);
  // The timed pass carries no counter; the counted variant of the same code gives the work.
  std::vector<uint8_t> again(rays.size());
  WideCounters w;
  StreamCounters sc;
  if (stream) {
    if (wide->w8) TraceOccludedStream(*wide->w8, scene, rays, to, again.data(), &sc);
    else TraceOccludedStream(*wide->w4, scene, rays, to, again.data(), &sc);
    w = sc.wide;
  } else {
    wide->Occluded(scene, rays, to, again.data(), &w);
  }
  double n = std::max<size_t>(1, rays.size());
  // The paper's measure stays the binary traversal's steps, from an untimed counted pass on
  // the binary tree the wide one was collapsed from (same order, same leaves).
  binary_counts(TraceOccluded(bvh, scene, rays, {.kernel = kernel, .seed = seed, .threads = c.threads, .precision = precision, .alpha = alpha}, again.data()));
  (*j)["wide"] = {{"nodes_visited", w.nodes_visited}, {"boxes_tested", w.boxes_tested}, {"leaves_visited", w.leaves_visited},
                  {"triangles_tested", w.triangles_tested}, {"nodes_per_ray", w.nodes_visited / n},
                  {"boxes_per_ray", w.boxes_tested / n}, {"bytes", wide->MemoryBytes()}, {"collapse", collapse}, {"collapse_ms", wide->BuildMs()},
                  {"simd", std::string(SimdPathName(ActiveSimdPath()))}};
  if (stream)
    (*j)["stream"] = {{"width", o.stream.width}, {"cache", o.stream.cache}, {"single_below", o.stream.single_below},
                      {"groups", sc.groups}, {"rays_per_group", sc.groups ? double(rays.size()) / sc.groups : 0.0},
                      {"group_nodes", sc.group_nodes}, {"group_nodes_per_ray", sc.group_nodes / n},
                      {"group_leaves", sc.group_leaves}, {"cache_probes", sc.cache_probes}, {"cache_hits", sc.cache_hits},
                      {"cache_hit_rate", sc.cache_probes ? double(sc.cache_hits) / sc.cache_probes : 0.0},
                      {"cache_boxes", sc.cache_boxes}, {"cache_leaves", sc.cache_leaves}};
  return stats;
}

}  // namespace

absl::Status RunInfo(const CommonOptions& c, const InfoOptions& o) {
  absl::StatusOr<Loaded> l = LoadAndBuild(c, o.scene, /*frame=*/true);
  if (!l.ok()) return l.status();
  const Scene& s = l->scene;
  const Bvh& b = l->bvh;
  Bounds3 box = s.frame.BoundsToWorld(s.ComputeBounds());
  std::vector<std::string> choices = DescribeSceneChoices(s);
  size_t n = s.TriangleCount();
  json j = {
      {"scene", s.source},
      {"triangles", n},
      {"vertices", s.positions.size()},
      {"alpha_tested_triangles", s.alpha_triangles.size()},
      {"alpha_textures", s.alpha_textures.size()},
      {"bounds", {{"min", {box.min.x, box.min.y, box.min.z}}, {"max", {box.max.x, box.max.y, box.max.z}}}},
      {"diagonal", box.Diagonal()},
      {"scene_bytes", s.MemoryBytes()},
      {"scene_bytes_per_triangle", double(s.MemoryBytes()) / n},
      {"load_ms", l->load_ms},
      {"sah_build_ms", l->build_ms},
      {"sah_triangles_per_second", n / (l->build_ms / 1000.0)},
      {"spatial_splits", c.spatial_splits},
      {"tree_nodes", b.nodes.size()},
      {"tree_leaves", b.LeafCount()},
      {"tree_depth", b.depth},
      {"sah_cost", b.SahCost()},
      {"tree_bytes", b.MemoryBytes()},
      {"tree_bytes_per_triangle", double(b.MemoryBytes()) / n},
      {"warnings", s.warnings},
      {"simd", std::string(SimdPathName(ActiveSimdPath()))},
      {"simd_supported", [] { std::vector<std::string> v; for (SimdPath p : SupportedSimdPaths()) v.emplace_back(SimdPathName(p)); return v; }()},
      {"wide_layout", std::string(LayoutName(DefaultWideLayout()))},
      {"frame", {{"centre", s.frame.centre}, {"scale_exponent", s.frame.exponent}, {"reason", s.frame.reason}}},
      {"choices", choices},
  };
  if (o.json) return WriteJson("-", j);
  std::printf("scene            %s\n", s.source.c_str());
  std::printf("triangles        %zu (%zu vertices)\n", n, s.positions.size());
  std::printf("alpha-tested     %zu triangles, %zu masks\n", s.alpha_triangles.size(), s.alpha_textures.size());
  std::printf("bounds           (%g, %g, %g) - (%g, %g, %g), diagonal %g\n", box.min.x, box.min.y,
              box.min.z, box.max.x, box.max.y, box.max.z, box.Diagonal());
  std::printf("scene memory     %.2f MiB, %.1f bytes/triangle\n", s.MemoryBytes() / 1048576.0, double(s.MemoryBytes()) / n);
  std::printf("load             %.1f ms\n", l->load_ms);
  std::printf("SAH build        %.1f ms (%.2f Mtriangles/s)%s\n", l->build_ms, n / (l->build_ms * 1000.0),
              c.spatial_splits ? ", spatial splits" : "");
  std::printf("SAH tree         %zu nodes, %zu leaves, depth %d, SAH cost %.2f\n", b.nodes.size(),
              b.LeafCount(), b.depth, b.SahCost());
  std::printf("tree memory      %.2f MiB, %.1f bytes/triangle\n", b.MemoryBytes() / 1048576.0, double(b.MemoryBytes()) / n);
  std::printf("traversal        %s, default layout %s\n", SimdSummary().c_str(), std::string(LayoutName(DefaultWideLayout())).c_str());
  for (const std::string& ch : choices) std::printf("chosen           %s\n", ch.c_str());
  for (const std::string& w : s.warnings) std::printf("warning          %s\n", w.c_str());
  return absl::OkStatus();
}

absl::Status RunRays(const CommonOptions& c, const RaysOptions& o) {
  absl::StatusOr<View> view = LoadView(o.view);
  if (!view.ok()) return view.status();
  absl::StatusOr<Loaded> l = LoadAndBuild(c, o.scene);
  if (!l.ok()) return l.status();
  Note(c, absl::StrFormat("tracing %dx%d primary rays and %zu lights", o.resolution, o.resolution, view->lights.size()));
  auto t0 = std::chrono::steady_clock::now();
  ShadowRayOptions so;
  so.resolution = o.resolution;
  so.seed = o.seed;
  so.threads = c.threads;
  absl::StatusOr<ShadowRaySet> set = GenerateShadowRays(l->scene, l->bvh, *view, so);
  if (!set.ok()) return set.status();
  if (absl::Status s = WriteRaysFile(o.out, set->rays); !s.ok()) return s;
  std::printf("%zu shadow rays from %zu of %d primary hits in %.0f ms -> %s\n", set->rays.size(),
              set->primary_hits, o.resolution * o.resolution, MsSince(t0), o.out.c_str());
  return absl::OkStatus();
}

absl::Status RunTrace(const CommonOptions& c, const TraceCmdOptions& o) {
  absl::StatusOr<std::vector<Ray>> rays = ReadRaysFile(o.rays);
  if (!rays.ok()) return rays.status();
  absl::StatusOr<Loaded> l = LoadAndBuild(c, o.scene, /*frame=*/true);
  if (!l.ok()) return l.status();
  SceneFrame::Moves moves;  // a ray from beyond float's range whose segment misses the scene: traced as a miss
  if (absl::Status f = l->scene.frame.ToLocal(*rays, &moves); !f.ok()) return f;
  std::vector<uint8_t> occ(rays->size());
  TraceStats stats;
  json j;
  if (o.tree == "embree") {
    EmbreeVariant variant = o.embree_variant == "16" ? EmbreeVariant::kOccluded16
                            : o.embree_variant == "1M" ? EmbreeVariant::kOccluded1M
                                                       : EmbreeVariant::kOccluded1;
    absl::StatusOr<std::unique_ptr<EmbreeScene>> embree = EmbreeScene::Create(l->scene, {o.embree_robust});
    if (!embree.ok()) return embree.status();
    Note(c, absl::StrFormat("tracing %zu rays with Embree rtcOccluded%s", rays->size(), o.embree_variant));
    stats = TraceOccludedEmbree(**embree, *rays, variant, c.threads, occ.data(),
                                o.alpha == "opaque" ? AlphaMode::kOpaque : AlphaMode::kExact);
    j["alpha"] = o.alpha;
    j["traversal_steps"] = nullptr;  // Embree's traversal is not instrumented
    j["embree_variant"] = "rtcOccluded" + o.embree_variant;
    j["embree_robust"] = o.embree_robust;
    j["build_ms"] = {{"embree", (*embree)->build_ms()}};
  } else if (o.tree == "sah") {
    std::optional<Kernel> kernel = ParseKernel(o.kernel);
    if (!kernel) return absl::InvalidArgumentError(absl::StrCat("unknown kernel '", o.kernel, "'"));
    absl::StatusOr<TraceStats> st = TraceOnLayout(c, o, l->bvh, l->scene, *rays, *kernel, o.seed, occ.data(), &j);
    if (!st.ok()) return st.status();
    stats = *st;
    j["kernel"] = std::string(KernelName(*kernel));
    j["build_ms"] = {{"sah", l->build_ms}};
  } else if (o.tree == "srdh") {
    if (o.train.empty()) return absl::InvalidArgumentError("--tree srdh needs --train TRAIN.rays");
    absl::StatusOr<std::vector<Ray>> train = ReadRaysFile(o.train);
    if (!train.ok()) return train.status();
    SceneFrame::Moves train_moves;
    if (absl::Status f = l->scene.frame.ToLocal(*train, &train_moves); !f.ok()) return f;
    absl::StatusOr<SrdhTree> srdh = BuildSrdhFromRays(c, o, *l, std::move(*train), &j);
    if (!srdh.ok()) return srdh.status();
    if (o.wide_collapse != "rays" && o.wide_collapse != "greedy")
      return absl::InvalidArgumentError(absl::StrCat("unknown --wide-collapse '", o.wide_collapse, "' (rays, greedy)"));
    std::span<const Ray> collapse_rays;
    if (o.wide_collapse == "rays") collapse_rays = srdh->train;
    absl::StatusOr<TraceStats> st = TraceOnLayout(c, o, srdh->bvh, l->scene, *rays, Kernel::kStored, o.seed, occ.data(), &j, collapse_rays);
    if (!st.ok()) return st.status();
    stats = *st;
    j["kernel"] = "stored";
  } else {
    return absl::InvalidArgumentError(absl::StrCat("unknown tree '", o.tree, "' (sah, srdh, embree)"));
  }
  if (absl::Status s = WriteOccFile(o.out, occ); !s.ok()) return s;
  j["tree"] = o.tree;
  j["rays"] = stats.rays;
  j["occluded"] = stats.occluded;
  j["occluded_fraction"] = stats.rays ? double(stats.occluded) / stats.rays : 0.0;
  j["seconds"] = stats.seconds;
  j["rays_per_second"] = stats.seconds > 0 ? stats.rays / stats.seconds : 0.0;
  j["threads"] = c.threads;
  std::printf("%llu rays, %llu occluded (%.1f%%), %.3f s, %.2f Mrays/s", (unsigned long long)stats.rays,
              (unsigned long long)stats.occluded, stats.rays ? 100.0 * stats.occluded / stats.rays : 0.0,
              stats.seconds, stats.seconds > 0 ? stats.rays / stats.seconds / 1e6 : 0.0);
  if (j.contains("steps_per_ray")) std::printf(", %.2f steps/ray", j["steps_per_ray"].get<double>());
  if (j.contains("wide")) std::printf(", %s %.2f nodes/ray", j["layout"].get<std::string>().c_str(), j["wide"]["nodes_per_ray"].get<double>());
  if (j.contains("stream"))
    std::printf(" (%.2f group nodes/ray, cache hits %.1f%%)", j["stream"]["group_nodes_per_ray"].get<double>(),
                100 * j["stream"]["cache_hit_rate"].get<double>());
  std::printf(" -> %s\n", o.out.c_str());
  if (!o.stats_json.empty()) return WriteJson(o.stats_json, j);
  return absl::OkStatus();
}

}  // namespace srdh::tool
