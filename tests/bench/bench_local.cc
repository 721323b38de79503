// srdh-bench-local: the embedded library (client/local_tracer.h) against Embree in the same
// process, one thread, on the view shadow rays of each scene: the tracer before learning (its
// SAH tree, and TREE_AUTO, which answers on the Embree scene until a rebuild has timed the
// trees), after a rebuild from a pre-render's shadow rays (TREE_AUTO: what the rebuild timed
// fastest), and Embree's rtcOccluded1M on a plain scene (Embree's default, non-robust mode).
// Variants interleaved in every repeat; medians. Sampling is off in the timed calls except in
// the last column: the same rebuilt tree, each call sampling 1/32 of its rays into the reservoir
// and counting the sample's steps on both trees for the drift rule (the default), with the
// reservoir's bound set so high that no rebuild starts while it is timed.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <vector>

#include "bench_util.h"
#include "client/local_tracer.h"
#include "core/bvh/sah_builder.h"
#include "core/embree/embree_scene.h"
#include "core/scene/loaders.h"
#include "core/simd/simd.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"

namespace fs = std::filesystem;
using namespace srdh;

namespace {

struct Args {
  std::string scenes;
  int res = 512, prerender = 16, repeats = 7;
};

template <typename F>
double Seconds(F&& f) {
  auto t0 = std::chrono::steady_clock::now();
  f();
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

size_t Differ(const std::vector<uint8_t>& a, const std::vector<uint8_t>& b) {
  size_t n = 0;
  for (size_t i = 0; i < a.size(); ++i) n += a[i] != b[i];
  return n;
}

/// One scene's row: Embree 1M, local SAH v1, local auto v1, local auto v2 (M rays/s).
bool RunScene(const std::string& dir, const Args& a) {
  absl::StatusOr<Scene> scene = LoadScene(dir);
  absl::StatusOr<View> view = LoadView(dir + "/view.json");
  if (!scene.ok() || !view.ok()) return false;
  Bvh sah = *BuildSahBvh(*scene);
  std::vector<Ray> rays = GenerateShadowRays(*scene, sah, *view, {.resolution = a.res})->rays;
  std::vector<Ray> preview = GenerateShadowRays(*scene, sah, *view, {.resolution = a.prerender, .seed = 7})->rays;
  std::unique_ptr<EmbreeScene> embree = *EmbreeScene::Create(*scene);
  LocalTracerOptions lo{.threads = 1, .learn = false};
  std::unique_ptr<LocalTracer> before = *LocalTracer::Create(*scene, lo), after = *LocalTracer::Create(*scene, lo);
  std::unique_ptr<LocalTracer> learning = *LocalTracer::Create(*scene, {.threads = 1, .max_sampled_rays = uint64_t{1} << 40, .min_rebuild_rays = uint64_t{1} << 40});
  for (LocalTracer* t : {after.get(), learning.get()})
    if (!t->SubmitRays(preview).ok() || !t->Rebuild().ok() || !t->WaitForRebuild(std::chrono::hours(1))) return false;
  LocalTracerStats st = after->Stats();
  if (st.version != 2) {
    std::fprintf(stderr, "%s: the rebuild failed: %s\n", dir.c_str(), st.last_error.c_str());
    return false;
  }
  std::vector<uint8_t> e(rays.size()), s1(rays.size()), a1(rays.size()), a2(rays.size()), l2(rays.size());
  const LocalQuery sah_q{.tree = service::TreeId::kSah, .sample = false}, auto_q{.sample = false};
  std::vector<double> t[5];
  for (int i = 0; i < a.repeats; ++i) {
    t[0].push_back(Seconds([&] { embree->Occluded(rays, EmbreeVariant::kOccluded1M, e.data()); }));
    t[1].push_back(Seconds([&] { (void)before->Occluded(rays, s1.data(), sah_q); }));
    t[2].push_back(Seconds([&] { (void)before->Occluded(rays, a1.data(), auto_q); }));
    t[3].push_back(Seconds([&] { (void)after->Occluded(rays, a2.data(), auto_q); }));
    t[4].push_back(Seconds([&] { (void)learning->Occluded(rays, l2.data()); }));
  }
  double m[5];
  for (int v = 0; v < 5; ++v) m[v] = rays.size() / bench::Median(t[v]) / 1e6;
  std::printf("| %s | %zu | %zu | %.2f | %.2f | %.2f | %.2f (%s) | %.2fx | %.2f | %.0f | %zu |\n", fs::path(dir).filename().c_str(),
              rays.size(), preview.size(), m[0], m[1], m[2], m[3], st.kind.c_str(), m[3] / m[0], m[4], st.last_build_ms, Differ(a2, e));
  std::fflush(stdout);
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-local: the embedded library (LocalTracer) before and after learning from a pre-render, against\n"
               "Embree's rtcOccluded1M in the same process, one thread, on each scene's view shadow rays (medians)."};
  Args a;
  app.add_option("--scenes", a.scenes, "directory of scene directories (each with view.json)")->required();
  app.add_option("--res", a.res, "timed view rays at RES x RES")->capture_default_str();
  app.add_option("--prerender", a.prerender, "the pre-render the rebuild learns from, N x N (another seed)")->capture_default_str();
  app.add_option("--repeats", a.repeats, "timed repeats (medians)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  std::vector<std::string> dirs;
  for (const auto& e : fs::directory_iterator(a.scenes))
    if (fs::exists(e.path() / "view.json")) dirs.push_back(e.path().string());
  std::sort(dirs.begin(), dirs.end());
  std::printf("SIMD path: %s\n\n### One thread, M rays/s (medians of %d, interleaved)\n\n", SimdSummary().c_str(), a.repeats);
  std::printf("| scene | rays | pre-render rays | Embree 1M | local SAH (v1) | local auto (v1: Embree robust) | local auto (v2) | v2 / Embree | "
              "v2, sampling on | build ms | v2 answers differing from Embree |\n");
  std::printf("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
  for (const std::string& dir : dirs)
    if (!RunScene(dir, a)) std::fprintf(stderr, "srdh-bench-local: %s skipped\n", dir.c_str());
  return 0;
}
