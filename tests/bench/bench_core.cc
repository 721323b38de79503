// srdh-bench-core: per shared scene, SAH build time, single-core rays/s of our traversal
// against Embree's rtcOccluded variants on the same view rays, and traversal steps per
// ray for each kernel. Prints a markdown table; timings are medians of --repeats runs.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

#include "absl/strings/str_format.h"
#include "core/bvh/sah_builder.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/trace/trace.h"
#include "bench_util.h"

namespace {

using namespace srdh;
using bench::Median;

struct Row {
  std::string name;
  size_t triangles = 0, rays = 0;
  double occluded = 0, build_ms = 0, ours = 0, embree1 = 0, embree16 = 0, embree1m = 0;
  double steps[5] = {};
};

const Kernel kKernels[5] = {Kernel::kFrontToBack, Kernel::kBackToFront, Kernel::kLeftFirst,
                            Kernel::kRightFirst, Kernel::kRandom};

bool BenchScene(const std::string& dir, int res, int repeats, Row* row) {
  absl::StatusOr<Scene> scene = LoadScene(dir);
  if (!scene.ok()) { std::fprintf(stderr, "%s\n", std::string(scene.status().message()).c_str()); return false; }
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!view.ok()) { std::fprintf(stderr, "%s\n", std::string(view.status().message()).c_str()); return false; }
  row->triangles = scene->TriangleCount();
  std::vector<double> build;
  Bvh bvh;
  for (int i = 0; i < repeats; ++i) {
    double ms;
    bvh = *BuildSahBvh(*scene, {}, &ms);
    build.push_back(ms);
  }
  row->build_ms = Median(build);
  ShadowRaySet set = *GenerateShadowRays(*scene, bvh, *view, {.resolution = res});
  row->rays = set.rays.size();
  auto embree = *EmbreeScene::Create(*scene);
  std::vector<uint8_t> occ(set.rays.size());
  std::vector<double> ours, e1, e16, e1m;
  for (int i = 0; i < repeats; ++i) {  // interleaved so that machine noise hits all alike
    TraceStats s = TraceOccluded(bvh, *scene, set.rays, {.kernel = Kernel::kFrontToBack, .threads = 1}, occ.data());
    ours.push_back(s.rays / s.seconds);
    row->occluded = double(s.occluded) / s.rays;
    e1.push_back(set.rays.size() / TraceOccludedEmbree(*embree, set.rays, EmbreeVariant::kOccluded1, 1, occ.data()).seconds);
    e16.push_back(set.rays.size() / TraceOccludedEmbree(*embree, set.rays, EmbreeVariant::kOccluded16, 1, occ.data()).seconds);
    e1m.push_back(set.rays.size() / TraceOccludedEmbree(*embree, set.rays, EmbreeVariant::kOccluded1M, 1, occ.data()).seconds);
  }
  row->ours = Median(ours), row->embree1 = Median(e1), row->embree16 = Median(e16), row->embree1m = Median(e1m);
  for (int k = 0; k < 5; ++k) {
    TraceStats s = TraceOccluded(bvh, *scene, set.rays, {.kernel = kKernels[k]}, occ.data());
    row->steps[k] = double(s.counters.traversal_steps) / s.rays;
  }
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-core: SAH build time, single-core rays/s of our traversal (front-to-back) against\n"
               "Embree's rtcOccluded1/16/1M on the same view rays, and traversal steps per ray per kernel,\n"
               "for every scene directory (with view.json) under --scenes. Prints markdown."};
  std::string scenes, only;
  int res = 256, repeats = 5;
  app.add_option("--scenes", scenes, "directory of scene directories (e.g. $SRDH_SCENES)")->required();
  app.add_option("--only", only, "one scene directory name");
  app.add_option("--res", res, "view resolution")->capture_default_str();
  app.add_option("--repeats", repeats, "timed runs per figure (the median is reported)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  std::vector<std::string> dirs;
  for (const auto& e : std::filesystem::directory_iterator(scenes))
    if (e.is_directory() && std::filesystem::exists(e.path() / "view.json") && (only.empty() || e.path().filename() == only))
      dirs.push_back(e.path().string());
  std::sort(dirs.begin(), dirs.end());
  std::vector<Row> rows;
  for (const std::string& d : dirs) {
    Row row;
    row.name = std::filesystem::path(d).filename().string();
    std::fprintf(stderr, "srdh-bench-core: %s\n", row.name.c_str());
    if (BenchScene(d, res, repeats, &row)) rows.push_back(row);
  }
  std::printf("| scene | triangles | SAH build ms | Mtri/s | rays | occluded | ours FTB Mrays/s | rtcOccluded1 | rtcOccluded16 | rtcOccluded1M | ours / rtcOccluded1 | ours / best Embree |\n");
  std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  for (const Row& r : rows) {
    double best = std::max({r.embree1, r.embree16, r.embree1m});
    std::printf("| %s | %zu | %.1f | %.2f | %zu | %.1f%% | %.2f | %.2f | %.2f | %.2f | %.2f | %.2f |\n", r.name.c_str(),
                r.triangles, r.build_ms, r.triangles / r.build_ms / 1000, r.rays, 100 * r.occluded, r.ours / 1e6,
                r.embree1 / 1e6, r.embree16 / 1e6, r.embree1m / 1e6, r.ours / r.embree1, r.ours / best);
  }
  std::printf("\nTraversal steps per shadow ray (exact counts, SAH tree):\n\n");
  std::printf("| scene | front-to-back | back-to-front | left-first | right-first | random |\n|---|---:|---:|---:|---:|---:|\n");
  for (const Row& r : rows)
    std::printf("| %s | %.2f | %.2f | %.2f | %.2f | %.2f |\n", r.name.c_str(), r.steps[0], r.steps[1], r.steps[2], r.steps[3], r.steps[4]);
  return 0;
}
