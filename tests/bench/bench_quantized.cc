// srdh-bench-quantized: do quantized child boxes measure faster? The wide8 SAH tree with float
// child boxes (the shipped kernel on the AVX2 path, and on the CPU's best path) against the
// same tree with 8-bit quantized child boxes (tests/bench/quantized.h, AVX2), one thread, the
// scene's view shadow rays, variants interleaved in every repeat (medians). The answers must
// be the same: quantized boxes contain the float ones.
#include <CLI/CLI.hpp>

#include <cstdio>
#include <filesystem>

#include "bench_util.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/trace/trace.h"
#include "quantized.h"

namespace fs = std::filesystem;
using namespace srdh;

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-quantized: wide8 with float child boxes against 8-bit quantized child boxes (AVX2), one thread."};
  std::vector<std::string> scenes;
  int res = 384, repeats = 5;
  app.add_option("--scene", scenes, "scene directories (each with view.json); repeat the flag")->required();
  app.add_option("--res", res, "view rays at RES x RES")->capture_default_str();
  app.add_option("--repeats", repeats, "timed repeats (medians)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  bool avx2 = false;
  for (SimdPath p : SupportedSimdPaths()) avx2 |= p == SimdPath::kAvx2;
  if (!avx2) {
    std::fprintf(stderr, "srdh-bench-quantized: this CPU has no AVX2; the experiment needs it\n");
    return 1;
  }
  std::printf("SIMD path: %s\n\n### wide8 SAH, one thread, M rays/s (medians of %d)\n\n", SimdSummary().c_str(), repeats);
  std::printf("| scene | rays | node MiB float | node MiB quantized | float, avx2 | quantized, avx2 | quantized / float | float, %s | "
              "nodes/ray float | nodes/ray quantized |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
              std::string(SimdPathName(ActiveSimdPath())).c_str());
  for (const std::string& dir : scenes) {
    absl::StatusOr<Scene> scene = LoadScene(dir);
    absl::StatusOr<View> view = LoadView(dir + "/view.json");
    if (!scene.ok() || !view.ok()) {
      std::fprintf(stderr, "srdh-bench-quantized: %s: %s\n", dir.c_str(), (!scene.ok() ? scene.status() : view.status()).ToString().c_str());
      return 1;
    }
    Bvh sah = *BuildSahBvh(*scene);
    std::vector<Ray> rays = GenerateShadowRays(*scene, sah, *view, {.resolution = res})->rays;
    Wide8Bvh w8 = *CollapseBvh<8>(sah, BestSahKernel(sah, *scene, rays));
    absl::StatusOr<bench::QuantizedWide8> q = bench::Quantize(w8);
    if (!q.ok()) {
      std::fprintf(stderr, "srdh-bench-quantized: %s: %s\n", dir.c_str(), q.status().ToString().c_str());
      return 1;
    }
    std::vector<double> t[3];
    std::vector<uint8_t> a(rays.size()), b(rays.size()), c(rays.size());
    uint64_t q_nodes = 0;
    for (int i = 0; i < repeats; ++i) {
      t[0].push_back(TraceOccluded(w8, *scene, rays, {.threads = 1, .simd = SimdPath::kAvx2}, a.data()).seconds);
      auto t0 = std::chrono::steady_clock::now();
      q_nodes = bench::OccludedQuantizedAvx2(*q, *scene, rays, b.data());
      t[1].push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
      t[2].push_back(TraceOccluded(w8, *scene, rays, {.threads = 1}, c.data()).seconds);
    }
    if (a != b) {
      std::fprintf(stderr, "srdh-bench-quantized: %s: the quantized tree answers differently\n", dir.c_str());
      return 1;
    }
    WideCounters wc;
    TraceOccluded(w8, *scene, rays, {.threads = 1}, c.data(), &wc);
    double m[3];
    for (int v = 0; v < 3; ++v) m[v] = rays.size() / bench::Median(t[v]) / 1e6;
    std::printf("| %s | %zu | %.2f | %.2f | %.2f | %.2f | %.2fx | %.2f | %.2f | %.2f |\n", fs::path(dir).filename().c_str(), rays.size(),
                w8.nodes.size() * sizeof(WideNode<8>) / 1048576.0, q->nodes.size() * sizeof(bench::QuantizedNode8) / 1048576.0, m[0], m[1],
                m[1] / m[0], m[2], double(wc.nodes_visited) / rays.size(), double(q_nodes) / rays.size());
    std::fflush(stdout);
  }
  return 0;
}
