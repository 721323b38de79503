// srdh-bench-precision: the price and the gain of Precision::kRobust. Speed: FAST against
// ROBUST on the binary SAH tree, its wide8 collapse one ray at a time and as octant streams
// (the stream kernel), one thread, the same view rays, on the SIMD path --simd names,
// variants interleaved in every repeat (medians). Accuracy: rays from inside closed meshes
// (tests/closed_meshes.h) that get out, per million, for FAST, ROBUST and Embree in both modes.
#include <CLI/CLI.hpp>

#include <cstdio>
#include <filesystem>
#include <vector>

#include "absl/strings/str_format.h"
#include "bench_util.h"
#include "closed_meshes.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/embree/embree_scene.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"

namespace fs = std::filesystem;
using namespace srdh;

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-precision: FAST against ROBUST (speed on the shared scenes' view rays, one thread; leaks from\n"
               "closed meshes at scales 1e-6..1e6 and offsets up to 1e7, against Embree's fast and robust modes)."};
  std::string scenes;
  int res = 512, repeats = 5;
  std::string simd = "auto";
  app.add_option("--scenes", scenes, "directory of scene directories (each with view.json)")->required();
  app.add_option("--res", res, "view rays at RES x RES")->capture_default_str();
  app.add_option("--repeats", repeats, "timed repeats (medians)")->capture_default_str();
  app.add_option("--simd", simd, "SIMD path: auto, sse2, avx2, avx512 (one the CPU has)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  if (simd != "auto")
    if (absl::Status s = ForceSimdPath(simd); !s.ok()) {
      std::fprintf(stderr, "srdh-bench-precision: --simd %s: %s\n", simd.c_str(), std::string(s.message()).c_str());
      return 2;
    }
  std::printf("SIMD path: %s\n\n### One thread, M rays/s (medians of %d)\n\n", SimdSummary().c_str(), repeats);
  std::printf("| scene | rays | binary FAST | binary ROBUST | ROBUST / FAST | wide8 FAST | wide8 ROBUST | ROBUST / FAST | stream FAST | "
              "stream ROBUST | ROBUST / FAST | answers that differ |\n");
  std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  std::vector<std::string> dirs;
  for (const auto& e : fs::directory_iterator(scenes))
    if (fs::exists(e.path() / "view.json")) dirs.push_back(e.path().string());
  std::sort(dirs.begin(), dirs.end());
  for (const std::string& dir : dirs) {
    absl::StatusOr<Scene> scene = LoadScene(dir);
    absl::StatusOr<View> view = LoadView(dir + "/view.json");
    if (!scene.ok() || !view.ok()) continue;
    Bvh sah = *BuildSahBvh(*scene);
    std::vector<Ray> rays = GenerateShadowRays(*scene, sah, *view, {.resolution = res})->rays;
    Kernel k = BestSahKernel(sah, *scene, rays);
    Wide8Bvh w8 = *CollapseBvh<8>(sah, k);
    std::vector<double> t[6];
    std::vector<uint8_t> fast(rays.size()), robust(rays.size());
    for (int i = 0; i < repeats; ++i) {
      t[0].push_back(TraceOccluded(sah, *scene, rays, {.kernel = k, .threads = 1}, fast.data()).seconds);
      t[1].push_back(TraceOccluded(sah, *scene, rays, {.kernel = k, .threads = 1, .precision = Precision::kRobust}, robust.data()).seconds);
      t[2].push_back(TraceOccluded(w8, *scene, rays, {.threads = 1}, fast.data()).seconds);
      t[3].push_back(TraceOccluded(w8, *scene, rays, {.threads = 1, .precision = Precision::kRobust}, robust.data()).seconds);
      t[4].push_back(TraceOccludedStream(w8, *scene, rays, {.threads = 1}, fast.data()).seconds);
      t[5].push_back(TraceOccludedStream(w8, *scene, rays, {.threads = 1, .precision = Precision::kRobust}, robust.data()).seconds);
    }
    size_t differ = 0;
    for (size_t i = 0; i < rays.size(); ++i) differ += fast[i] != robust[i];
    double m[6];
    for (int v = 0; v < 6; ++v) m[v] = rays.size() / bench::Median(t[v]) / 1e6;
    std::printf("| %s | %zu | %.2f | %.2f | %.2fx | %.2f | %.2f | %.2fx | %.2f | %.2f | %.2fx | %zu |\n", fs::path(dir).filename().c_str(),
                rays.size(), m[0], m[1], m[1] / m[0], m[2], m[3], m[3] / m[2], m[4], m[5], m[5] / m[4], differ);
    std::fflush(stdout);
  }
  std::printf("\n### Rays from inside closed meshes that get out (leaks)\n\n");
  std::printf("| mesh | scale | offset | rays | FAST | ROBUST | Embree fast | Embree robust |\n|---|---:|---:|---:|---:|---:|---:|---:|\n");
  size_t total = 0, sums[4] = {};
  for (const srdh::testing::Mesh& mesh : {srdh::testing::Icosphere(3), srdh::testing::TiledCube(12)})
    for (const srdh::testing::Placement& p : srdh::testing::LeakPlacements()) {
      Scene scene = srdh::testing::Place(mesh, p.scale, p.offset);
      Bvh bvh = *BuildSahBvh(scene);
      Wide8Bvh w8 = *CollapseBvh<8>(bvh, Kernel::kFrontToBack);
      std::vector<Ray> rays = srdh::testing::RaysFromInside(scene, p.scale, p.offset, 7);
      std::vector<uint8_t> occ(rays.size());
      size_t leaks[4];
      auto count = [&] { size_t n = 0; for (uint8_t o : occ) n += !o; return n; };
      TraceOccluded(w8, scene, rays, {}, occ.data());
      leaks[0] = count();
      TraceOccluded(w8, scene, rays, {.precision = Precision::kRobust}, occ.data());
      leaks[1] = count();
      (*EmbreeScene::Create(scene, {.robust = false}))->Occluded(rays, EmbreeVariant::kOccluded1, occ.data());
      leaks[2] = count();
      (*EmbreeScene::Create(scene, {.robust = true}))->Occluded(rays, EmbreeVariant::kOccluded1, occ.data());
      leaks[3] = count();
      std::printf("| %s | %g | %g | %zu | %zu | %zu | %zu | %zu |\n", mesh.name.c_str(), p.scale, p.offset, rays.size(), leaks[0],
                  leaks[1], leaks[2], leaks[3]);
      total += rays.size();
      for (int v = 0; v < 4; ++v) sums[v] += leaks[v];
    }
  std::printf("| all | | | %zu | %.0f per million | %.0f per million | %.0f per million | %.0f per million |\n", total,
              1e6 * sums[0] / total, 1e6 * sums[1] / total, 1e6 * sums[2] / total, 1e6 * sums[3] / total);
  return 0;
}
