// srdh-tool: the offline front end of the core (scenes, trees, rays, traversal).
#include <CLI/CLI.hpp>

#include <cstdio>

#include "tools/tool_commands.h"

int main(int argc, char** argv) {
  using namespace srdh::tool;
  CLI::App app{
      "srdh-tool: offline scene, BVH and shadow-ray tool of srdh.\n"
      "SCENE is a .gltf/.glb/.obj file, or a directory holding exactly one.\n"
      "Examples:\n"
      "  srdh-tool info build/scenes/room --json\n"
      "  srdh-tool rays build/scenes/room --view build/scenes/room/view.json --res 256 --out room.rays\n"
      "  srdh-tool trace build/scenes/room --rays room.rays --out room.occ --kernel back-to-front --stats-json s.json\n"
      "Ray files hold 32-byte records (ox oy oz tmin dx dy dz tmax, float32 LE); .occ files one byte per ray."};
  app.require_subcommand(1);
  CommonOptions common;
  app.add_flag("--spatial-splits", common.spatial_splits,
               "build the SAH tree with Embree's spatial-split (HIGH quality) builder");
  app.add_option("--threads", common.threads, "worker threads (0: all cores)")->check(CLI::NonNegativeNumber);
  app.add_flag("-q,--quiet", common.quiet, "no progress lines on stderr");

  InfoOptions info;
  CLI::App* info_cmd = app.add_subcommand("info", "triangles, bounds, memory, SAH build time, depth and cost");
  info_cmd->add_option("SCENE", info.scene, "scene file or directory")->required();
  info_cmd->add_flag("--json", info.json, "print JSON (keys: triangles, sah_build_ms, tree_depth, sah_cost, ...)");

  RaysOptions rays;
  CLI::App* rays_cmd = app.add_subcommand(
      "rays", "shadow rays of a view: primary hits, then one ray per light per pixel");
  rays_cmd->add_option("SCENE", rays.scene, "scene file or directory")->required();
  rays_cmd->add_option("--view", rays.view, "view.json (camera and lights)")->required();
  rays_cmd->add_option("--res", rays.resolution, "square resolution N (N x N pixels)")->required()->check(CLI::Range(1, 16384));
  rays_cmd->add_option("--out", rays.out, "output .rays file")->required();
  rays_cmd->add_option("--seed", rays.seed, "seed of the light samples")->capture_default_str();

  TraceCmdOptions trace;
  CLI::App* trace_cmd = app.add_subcommand("trace", "answer shadow rays: one byte per ray in OUT (1 occluded)");
  trace_cmd->add_option("SCENE", trace.scene, "scene file or directory")->required();
  trace_cmd->add_option("--rays", trace.rays, "input .rays file")->required();
  trace_cmd->add_option("--out", trace.out, "output .occ file")->required();
  trace_cmd->add_option("--tree", trace.tree, "sah: our traversal over the SAH tree; embree: rtcOccluded")
      ->check(CLI::IsMember({"sah", "embree"}))->capture_default_str();
  trace_cmd->add_option("--kernel", trace.kernel, "child order on the SAH tree")
      ->check(CLI::IsMember({"left", "right", "random", "front-to-back", "back-to-front"}))->capture_default_str();
  trace_cmd->add_option("--seed", trace.seed, "seed of the random kernel")->capture_default_str();
  trace_cmd->add_option("--embree-variant", trace.embree_variant, "rtcOccluded1, rtcOccluded16 or rtcOccluded1M (incoherent)")
      ->check(CLI::IsMember({"1", "16", "1M"}))->capture_default_str();
  trace_cmd->add_flag("--embree-robust", trace.embree_robust, "RTC_SCENE_FLAG_ROBUST");
  trace_cmd->add_option("--stats-json", trace.stats_json,
                        "write rays, occluded, traversal_steps (null for embree), seconds, ... ('-': stdout)");

  CLI11_PARSE(app, argc, argv);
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
