// srdh-bench-trades: the price of the approximations a query may ask for, besides precision
// (srdh-bench-precision) and the ray set's size (srdh-experiment's curve):
// - alpha EXACT against OPAQUE: speed on the wide8 SAH tree and on Embree's rtcOccluded1M,
//   and the share of answers that flip;
// - stats: what exact counters cost per ray on the fast path (the wide8 kernel, counted
//   against uncounted), and what a batch's record into the statistics costs (SAMPLED and
//   EXACT pay it, OFF does not).
// One thread, the scene's view shadow rays, variants interleaved in every repeat (medians).
// Writes markdown to stdout and, with --csv, one row per scene and trade for the plot.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <vector>

#include "bench_util.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/embree/embree_scene.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/srdh/srdh_builder.h"
#include "core/scene/frame.h"
#include "core/trace/trace.h"
#include "engine/stats.h"

namespace fs = std::filesystem;
using namespace srdh;

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-trades: alpha exact against opaque (speed, answers that flip) and the cost of exact statistics\n"
               "counters, per scene, one thread, on the scene's view shadow rays."};
  std::vector<std::string> scenes;
  int res = 384, repeats = 5;
  std::string csv;
  app.add_option("--scene", scenes, "scene directories (each with view.json); repeat the flag")->required();
  app.add_option("--res", res, "view rays at RES x RES")->capture_default_str();
  app.add_option("--repeats", repeats, "timed repeats (medians)")->capture_default_str();
  app.add_option("--csv", csv, "also write scene,trade,setting,mrays,relative_speed,error_share rows here");
  std::vector<std::string> sections = {"alpha", "stats", "frame"};
  app.add_option("--sections", sections, "which to run: alpha, stats, frame")->delimiter(',')->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  auto want = [&](const char* s) { return std::find(sections.begin(), sections.end(), s) != sections.end(); };
  std::ofstream out_csv;
  if (!csv.empty()) {
    out_csv.open(csv);
    out_csv << "scene,trade,setting,mrays,relative_speed,error_share\n";
  }
  std::printf("SIMD path: %s\n\n", SimdSummary().c_str());
  if (want("alpha")) std::printf("### alpha: EXACT against OPAQUE, one thread, M rays/s (medians of %d)\n\n", repeats);
  if (want("alpha")) std::printf("| scene | rays | alpha-tested triangles | wide8 EXACT | wide8 OPAQUE | OPAQUE / EXACT | Embree EXACT | Embree OPAQUE | OPAQUE / EXACT | answers that flip |\n");
  if (want("alpha")) std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  struct Loaded {
    std::string name;
    Scene scene;
    Bvh sah;
    Wide8Bvh w8;
    std::vector<Ray> rays;
  };
  std::vector<Loaded> loaded;
  for (const std::string& dir : scenes) {
    absl::StatusOr<Scene> scene = LoadScene(dir);
    absl::StatusOr<View> view = LoadView(dir + "/view.json");
    if (!scene.ok() || !view.ok()) {
      std::fprintf(stderr, "srdh-bench-trades: %s: %s\n", dir.c_str(), (!scene.ok() ? scene.status() : view.status()).ToString().c_str());
      return 1;
    }
    Loaded l;
    l.name = fs::path(dir).filename().string();
    l.scene = std::move(*scene);
    l.sah = *BuildSahBvh(l.scene);
    l.rays = GenerateShadowRays(l.scene, l.sah, *view, {.resolution = res})->rays;
    l.w8 = *CollapseBvh<8>(l.sah, BestSahKernel(l.sah, l.scene, l.rays));
    loaded.push_back(std::move(l));
  }
  for (const Loaded& l : loaded) {
    if (!want("alpha")) break;
    auto embree = *EmbreeScene::Create(l.scene, {.robust = true});
    std::vector<double> t[4];
    std::vector<uint8_t> exact(l.rays.size()), opaque(l.rays.size()), e_exact(l.rays.size()), e_opaque(l.rays.size());
    for (int i = 0; i < repeats; ++i) {
      t[0].push_back(TraceOccluded(l.w8, l.scene, l.rays, {.threads = 1}, exact.data()).seconds);
      t[1].push_back(TraceOccluded(l.w8, l.scene, l.rays, {.threads = 1, .alpha = AlphaMode::kOpaque}, opaque.data()).seconds);
      t[2].push_back(TraceOccludedEmbree(*embree, l.rays, EmbreeVariant::kOccluded1M, 1, e_exact.data()).seconds);
      t[3].push_back(TraceOccludedEmbree(*embree, l.rays, EmbreeVariant::kOccluded1M, 1, e_opaque.data(), AlphaMode::kOpaque).seconds);
    }
    size_t flips = 0, alpha_tris = 0;
    for (size_t i = 0; i < l.rays.size(); ++i) flips += exact[i] != opaque[i];
    for (uint32_t tri = 0; tri < l.scene.TriangleCount(); ++tri) alpha_tris += l.scene.IsAlphaTested(tri);
    double m[4];
    for (int v = 0; v < 4; ++v) m[v] = l.rays.size() / bench::Median(t[v]) / 1e6;
    double share = double(flips) / l.rays.size();
    std::printf("| %s | %zu | %zu | %.2f | %.2f | %.2fx | %.2f | %.2f | %.2fx | %zu (%.2f%%) |\n", l.name.c_str(), l.rays.size(), alpha_tris, m[0], m[1],
                m[1] / m[0], m[2], m[3], m[3] / m[2], flips, 100 * share);
    std::fflush(stdout);
    if (out_csv) {
      out_csv << l.name << ",alpha,exact," << m[0] << ",1,0\n";
      out_csv << l.name << ",alpha,opaque," << m[1] << "," << m[1] / m[0] << "," << share << "\n";
    }
  }

  if (want("stats")) std::printf("\n### stats: exact counters on the fast path, one thread, ns per ray (medians of %d)\n\n", repeats);
  if (want("stats")) std::printf("| scene | rays | wide8 uncounted | wide8 counted | added per ray | counted / uncounted | binary counted (one sampled tree) | "
              "SAMPLED at 1%% | SAMPLED at 10%% |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  for (const Loaded& l : loaded) {
    if (!want("stats")) break;
    std::vector<double> t[3];
    std::vector<uint8_t> a(l.rays.size()), b(l.rays.size());
    Kernel k = BestSahKernel(l.sah, l.scene, l.rays);
    for (int i = 0; i < repeats; ++i) {
      t[0].push_back(TraceOccluded(l.w8, l.scene, l.rays, {.threads = 1}, a.data()).seconds);
      WideCounters wc;
      t[1].push_back(TraceOccluded(l.w8, l.scene, l.rays, {.threads = 1}, b.data(), &wc).seconds);
      t[2].push_back(TraceOccluded(l.sah, l.scene, l.rays, {.kernel = k, .threads = 1}, b.data()).seconds);
    }
    if (a != b) {
      std::fprintf(stderr, "srdh-bench-trades: %s: the counted kernel answers differently\n", l.name.c_str());
      return 1;
    }
    double ns[3];
    for (int v = 0; v < 3; ++v) ns[v] = 1e9 * bench::Median(t[v]) / l.rays.size();
    // SAMPLED with --sample-traffic p traces each sampled ray counted on the SRDH and the SAH
    // binary trees (ObserveSteps): about 2 p binary traces per answered ray, the SAH tree's
    // cost standing in for both.
    auto sampled = [&](double p) { return ns[0] / (ns[0] + 2 * p * ns[2]); };
    std::printf("| %s | %zu | %.1f | %.1f | %+.1f | %.2fx | %.1f | %.2fx | %.2fx |\n", l.name.c_str(), l.rays.size(), ns[0], ns[1], ns[1] - ns[0],
                ns[1] / ns[0], ns[2], sampled(0.01), sampled(0.1));
    if (out_csv) {
      // error_share here: the share of rays whose work goes uncounted.
      out_csv << l.name << ",stats,off," << 1e3 / ns[0] << ",1,1\n";
      out_csv << l.name << ",stats,sampled-1%," << 1e3 / ns[0] * sampled(0.01) << "," << sampled(0.01) << ",0.99\n";
      out_csv << l.name << ",stats,sampled-10%," << 1e3 / ns[0] * sampled(0.1) << "," << sampled(0.1) << ",0.9\n";
      out_csv << l.name << ",stats,exact," << 1e3 / ns[1] << "," << ns[0] / ns[1] << ",0\n";
    }
  }
  // A batch's record (counts, steps, busy time, the latency histogram): what SAMPLED and
  // EXACT add per batch and OFF skips. Per ray it is this over the batch's size.
  if (want("stats")) {
    service::TreeCounters counters;
    constexpr int kRecords = 2'000'000;
    std::vector<double> per;
    for (int r = 0; r < repeats; ++r) {
      auto t0 = std::chrono::steady_clock::now();
      for (int i = 0; i < kRecords; ++i) counters.Record(4096, 1000 + (i & 7), 90000, 1'000'000 + 1000 * (i & 63));
      per.push_back(std::chrono::duration<double, std::nano>(std::chrono::steady_clock::now() - t0).count() / kRecords);
    }
    double rec = bench::Median(per);
    std::printf("\nOne batch's record into the statistics: %.1f ns (%.4f ns per ray in a 4096-ray batch, %.2f ns per ray in a 64-ray batch); "
                "STATS_OFF skips it.\n", rec, rec / 4096, rec / 64);
  }

  if (want("frame")) {
    // What moving rays into a scene's frame costs per ray (SceneFrame::ToLocal; the server
    // does it for every ray of a scene whose frame is not the identity): a power-of-two
    // scale (what tiny and huge scenes get), and that with a centre (rebase_far, not used).
    std::printf("\n### The scene's frame: moving rays into it, ns per ray (medians of %d)\n\n", repeats);
    std::printf("| scene | rays | identity | scaled | centred and scaled | trace (wide8, one thread) |\n|---|---:|---:|---:|---:|---:|\n");
    for (const Loaded& l : loaded) {
      SceneFrame id, scaled, centred;
      scaled.exponent = 20;
      centred.exponent = 20;
      for (int a = 0; a < 3; ++a) centred.centre[a] = 1000.0;
      std::vector<double> t[4];
      std::vector<uint8_t> occ(l.rays.size());
      for (int i = 0; i < repeats; ++i) {
        for (int f = 0; f < 3; ++f) {
          std::vector<Ray> copy = l.rays;
          const SceneFrame& fr = f == 0 ? id : f == 1 ? scaled : centred;
          auto t0 = std::chrono::steady_clock::now();
          fr.ToLocal(copy).IgnoreError();
          t[f].push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
        }
        t[3].push_back(TraceOccluded(l.w8, l.scene, l.rays, {.threads = 1}, occ.data()).seconds);
      }
      double ns[4];
      for (int v = 0; v < 4; ++v) ns[v] = 1e9 * bench::Median(t[v]) / l.rays.size();
      std::printf("| %s | %zu | %.2f | %.2f | %.2f | %.1f |\n", l.name.c_str(), l.rays.size(), ns[0], ns[1], ns[2], ns[3]);
    }
  }
  return 0;
}
