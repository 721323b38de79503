// srdh-tool: the offline front end of the core (scenes, trees, rays, traversal).
#include <CLI/CLI.hpp>

#include <cstdio>

#include "core/simd/simd.h"
#include "tools/tool_commands.h"

namespace {

using namespace srdh::tool;

/// The options of every command (--spatial-splits, --threads, -q, --simd), also taken after the command.
void AddCommonOptions(CLI::App& app, CommonOptions& common, std::string& simd) {
  app.require_subcommand(1);
  app.fallthrough();  // --simd, --threads, -q also after the command
  app.add_flag("--spatial-splits", common.spatial_splits,
               "build the SAH tree with Embree's spatial-split (HIGH quality) builder");
  app.add_option("--threads", common.threads, "worker threads (0: all cores)")->check(CLI::NonNegativeNumber);
  app.add_flag("-q,--quiet", common.quiet, "no progress lines on stderr");
  app.add_option("--simd", simd, "SIMD path of the wide traversal: auto (the best this CPU has), sse2, avx2, avx512; "
                                 "the SRDH_SIMD environment variable sets the same")->capture_default_str();
}

CLI::App* AddInfo(CLI::App& app, InfoOptions& info) {
  CLI::App* info_cmd = app.add_subcommand("info", "triangles, bounds, memory, SAH build time, depth and cost");
  info_cmd->add_option("SCENE", info.scene, "scene file or directory")->required();
  info_cmd->add_flag("--json", info.json, "print JSON (keys: triangles, sah_build_ms, tree_depth, sah_cost, ...)");
  return info_cmd;
}

CLI::App* AddRays(CLI::App& app, RaysOptions& rays) {
  CLI::App* rays_cmd = app.add_subcommand(
      "rays", "shadow rays of a view: primary hits, then one ray per light per pixel");
  rays_cmd->add_option("SCENE", rays.scene, "scene file or directory")->required();
  rays_cmd->add_option("--view", rays.view, "view.json (camera and lights)")->required();
  rays_cmd->add_option("--res", rays.resolution, "square resolution N (N x N pixels)")->required()->check(CLI::Range(1, 16384));
  rays_cmd->add_option("--out", rays.out, "output .rays file")->required();
  rays_cmd->add_option("--seed", rays.seed, "seed of the light samples")->capture_default_str();
  return rays_cmd;
}

/// trace's SRDH build options (--srdh-*, --wide-collapse, --all-hits).
void AddTraceSrdhOptions(CLI::App* trace_cmd, TraceCmdOptions& trace) {
  trace_cmd->add_option("--srdh-bins", trace.srdh_bins, "SRDH: candidate buckets per axis")
      ->check(CLI::Range(2, 64))->capture_default_str();
  trace_cmd->add_option("--srdh-kernels", trace.srdh_kernels, "SRDH: kernels tried per node")
      ->check(CLI::IsMember({"left-right", "front-back", "all"}))->capture_default_str();
  trace_cmd->add_option("--srdh-miss", trace.srdh_miss,
                        "SRDH: weight of rays that hit nothing in a candidate child: exact box test, or area ratio")
      ->check(CLI::IsMember({"exact", "area"}))->capture_default_str();
  trace_cmd->add_option("--srdh-subtree", trace.srdh_subtree,
                        "SRDH: a child's expected cost for an entering ray: its triangle count (the talk's), "
                        "or hit-aware (2 log2 n + 1 when the ray hits in it)")
      ->check(CLI::IsMember({"count", "hit-aware"}))->capture_default_str();
  trace_cmd->add_option("--srdh-rotate-passes", trace.srdh_rotate_passes,
                         "SRDH: after the build, passes of tree rotations chosen by the exact steps of the training rays (0: none)")
      ->check(CLI::Range(0, 16))->capture_default_str();
  trace_cmd->add_option("--srdh-refine", trace.srdh_refine,
                         "SRDH: after the build, choose every node's order again by the exact steps of the training rays "
                         "(never raises them; 2-16% fewer steps on unseen rays on the shared scenes)")
      ->capture_default_str();
  trace_cmd->add_option("--srdh-silent", trace.srdh_silent,
                         "SRDH: subtrees no training ray reaches: fresh (an SAH build over their triangles) or restrict (the "
                         "SAH tree restricted to them: faster to build, slightly more work on unseen rays)")
      ->check(CLI::IsMember({"fresh", "restrict"}))->capture_default_str();
  trace_cmd->add_option("--srdh-occluders", trace.srdh_occluders,
                         "SRDH: beside the planes, the occluder split (a node's first child a leaf of the triangles that stop "
                         "most of the training rays reaching it, where that pays; the rest its second)")
      ->capture_default_str();
  trace_cmd->add_option("--srdh-min-rays", trace.srdh_min_rays, "SRDH: fewer rays than this at a node: SAH below it")
      ->capture_default_str();
  trace_cmd->add_option("--srdh-prior-rays", trace.srdh_prior_rays,
                        "SRDH: at a node n rays reach, weigh their cost n/(n+K) against the SAH's (0: the rays' cost alone)")
      ->check(CLI::NonNegativeNumber)->capture_default_str();
  trace_cmd->add_option("--wide-collapse", trace.wide_collapse,
                        "SRDH: how its wide layouts are made from the binary tree, as srdh-server's --wide-collapse: rays "
                        "(treelets and per-octant orders chosen by the exact wide cost of the training rays, at most 65,536 of "
                        "them; the tree the server serves) or greedy (by box area)")
      ->check(CLI::IsMember({"rays", "greedy"}))->capture_default_str();
  trace_cmd->add_option("--all-hits", trace.all_hits, "SRDH stage 2 on our traversal or on Embree (context filter)")
      ->check(CLI::IsMember({"ours", "embree"}))->capture_default_str();
}

/// trace's stream walk options (--stream-*).
void AddTraceStreamOptions(CLI::App* trace_cmd, TraceCmdOptions& trace) {
  // The stream walk: rays bucketed by direction octant in arrival order walk the tree in groups.
  trace_cmd->add_option("--stream-width", trace.stream.width,
                        "stream layouts: rays per group, 1-64; wider groups load each node once for more rays (coherent rays "
                        "gain), and carry more rays that have left the node's box (incoherent rays lose)")
      ->check(CLI::Range(1, srdh::kMaxStreamWidth))->capture_default_str();
  trace_cmd->add_option("--stream-cache", trace.stream.cache,
                        "stream layouts: occluding leaves remembered per octant, 0-16 (0: none); a ray first tests those leaves' "
                        "boxes and triangles and, when one blocks it, is answered without a descent: neighbouring shadow rays "
                        "often share an occluder, and each entry costs every ray of the octant a box test")
      ->check(CLI::Range(0, srdh::kMaxOccluderCache))->capture_default_str();
  trace_cmd->add_option("--stream-single-below", trace.stream.single_below,
                        "stream layouts: at a node that this many of a group's rays or fewer reach, they go on one by one "
                        "with the single-ray step (0: never); the group walk pays off where many rays share a node, the "
                        "single-ray step where few do")
      ->check(CLI::Range(0, srdh::kMaxStreamWidth))->capture_default_str();
}

/// trace, its options registered in the order --help lists them.
CLI::App* AddTrace(CLI::App& app, TraceCmdOptions& trace) {
  CLI::App* trace_cmd = app.add_subcommand("trace", "answer shadow rays: one byte per ray in OUT (1 occluded)");
  trace_cmd->add_option("SCENE", trace.scene, "scene file or directory")->required();
  trace_cmd->add_option("--rays", trace.rays, "input .rays file")->required();
  trace_cmd->add_option("--out", trace.out, "output .occ file")->required();
  trace_cmd->add_option("--tree", trace.tree,
                        "sah: our traversal over the SAH tree; srdh: build the SRDH tree from --train, then "
                        "trace with its stored kernels; embree: rtcOccluded")
      ->check(CLI::IsMember({"sah", "srdh", "embree"}))->capture_default_str();
  trace_cmd->add_option("--train", trace.train, "--tree srdh: the representative rays (e.g. a 16x16 pre-render's)");
  AddTraceSrdhOptions(trace_cmd, trace);
  trace_cmd->add_option("--layout", trace.layout,
                        "node layout: binary (the paper's counted traversal), wide4, wide8 (one ray at a time); wide4-stream, "
                        "wide8-stream: the same wide tree walked by octant ray streams (--stream-*; the same answers), stream: "
                        "that on this CPU's wide width; default: the fastest wide width for this CPU (binary for --kernel random)")
      ->check(CLI::IsMember({"default", "binary", "wide4", "wide8", "wide4-stream", "wide8-stream", "stream"}))->capture_default_str();
  AddTraceStreamOptions(trace_cmd, trace);
  trace_cmd->add_option("--precision", trace.precision,
                        "triangle test on our trees: fast (Moller-Trumbore, edges widened by 2^-20) or robust (watertight, Woop et al. "
                        "2013, on the scene's vertices: no ray passes between triangles that share an edge)")
      ->check(CLI::IsMember({"fast", "robust"}))->capture_default_str();
  trace_cmd->add_option("--alpha", trace.alpha,
                        "alpha-tested triangles: exact (a hit counts where the mask lets it) or opaque (solid: faster, and wrong "
                        "on foliage; every tree, Embree included)")
      ->check(CLI::IsMember({"exact", "opaque"}))->capture_default_str();
  trace_cmd->add_option("--kernel", trace.kernel, "child order on the SAH tree")
      ->check(CLI::IsMember({"left", "right", "random", "front-to-back", "back-to-front"}))->capture_default_str();
  trace_cmd->add_option("--seed", trace.seed, "seed of the random kernel")->capture_default_str();
  trace_cmd->add_option("--embree-variant", trace.embree_variant, "rtcOccluded1, rtcOccluded16 or rtcOccluded1M (incoherent)")
      ->check(CLI::IsMember({"1", "16", "1M"}))->capture_default_str();
  trace_cmd->add_flag("--embree-robust", trace.embree_robust, "RTC_SCENE_FLAG_ROBUST");
  trace_cmd->add_option("--stats-json", trace.stats_json,
                        "write rays, occluded, traversal_steps (null for embree), seconds, ... ('-': stdout)");
  return trace_cmd;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{
      "srdh-tool: offline scene, BVH and shadow-ray tool of srdh.\n"
      "SCENE is a .gltf/.glb/.obj file, or a directory holding exactly one.\n"
      "Examples:\n"
      "  srdh-tool info build/bundled-scenes/room --json\n"
      "  srdh-tool rays build/bundled-scenes/room --view build/bundled-scenes/room/view.json --res 256 --out room.rays\n"
      "  srdh-tool trace build/bundled-scenes/room --rays room.rays --out room.occ --kernel back-to-front --stats-json s.json\n"
      "  srdh-tool trace build/bundled-scenes/room --rays room.rays --tree srdh --train room16.rays --out room.occ\n"
      "  srdh-tool trace build/bundled-scenes/room --rays room.rays --out room.occ --layout wide8-stream --stream-width 32 --stats-json s.json\n"
      "Ray files hold 32-byte records (ox oy oz tmin dx dy dz tmax, float32 LE); .occ files one byte per ray."};
  CommonOptions common;
  std::string simd = "auto";
  AddCommonOptions(app, common, simd);
  InfoOptions info;
  CLI::App* info_cmd = AddInfo(app, info);
  RaysOptions rays;
  CLI::App* rays_cmd = AddRays(app, rays);
  TraceCmdOptions trace;
  CLI::App* trace_cmd = AddTrace(app, trace);

  CLI11_PARSE(app, argc, argv);
  trace.stream_set = trace_cmd->count("--stream-width") + trace_cmd->count("--stream-cache") + trace_cmd->count("--stream-single-below") > 0;
  if (absl::Status s = srdh::ForceSimdPath(simd); !s.ok()) {
    std::fprintf(stderr, "srdh-tool: --simd: %s\n", std::string(s.message()).c_str());
    return 2;
  }
  absl::Status status;
  if (*info_cmd) status = RunInfo(common, info);
  else if (*rays_cmd) status = RunRays(common, rays);
  else if (*trace_cmd) status = RunTrace(common, trace);
  if (!status.ok()) {
    std::fprintf(stderr, "srdh-tool: error: %s\n", std::string(status.message()).c_str());
    return 1;
  }
  return 0;
}
