// srdh-bench-service: service throughput against in-process tracing on the same rays,
// batches of 256..65536 rays, 1 and 2 client streams, p50/p99 batch latency; the cost of
// the statistics counters; restart time. Starts its own srdh-server on loopback.
#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <thread>

#include "client/client.h"
#include "core/bvh/sah_builder.h"
#include "core/workload/shadow_rays.h"
#include "core/scene/loaders.h"
#include "core/trace/trace.h"
#include "engine/stats.h"
#include "bench_util.h"
#include "fixtures/server_process.h"

namespace {

using namespace srdh;
using Clock = std::chrono::steady_clock;
namespace fs = std::filesystem;

double Seconds(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }
using bench::Median;
using bench::Quantile;

/// The server, started on a scratch data directory: one tracing thread per call for the
/// throughput runs, the default for the restarts.
std::unique_ptr<srdh::testing::ServerProcess> StartServer(const std::string& bin, const std::string& data, int threads) {
  auto server = std::make_unique<srdh::testing::ServerProcess>(
      data, std::vector<std::string>{"--threads", std::to_string(threads), "--auto-rebuild", "false", "--max-rays-per-batch", "1048576"}, "",
      bin);
  if (!server->ok()) std::exit(1);
  return server;
}

struct Run {
  double rays_per_second;
  std::vector<double> latency_ms;
};

/// Every stream sends all rays in batches of `batch`, 2 batches in flight, and records each
/// batch's round trip.
Run Service(const std::string& address, const std::string& id, const std::string& rays, size_t batch, int streams,
            v1::Tree tree = v1::TREE_SAH, v1::Layout layout = v1::LAYOUT_BINARY) {
  std::vector<std::vector<double>> lat(streams);
  auto t0 = Clock::now();
  std::vector<std::thread> threads;
  for (int s = 0; s < streams; ++s)
    threads.emplace_back([&, s] {
      client::Client c(address);
      grpc::ClientContext ctx;
      auto stream = c.stub().OccludedStream(&ctx);
      size_t n = rays.size() / 32, batches = (n + batch - 1) / batch, sent = 0, got = 0;
      std::vector<Clock::time_point> at(batches);
      while (got < batches) {
        while (sent < batches && sent - got < 2) {
          v1::OccludedRequest req;
          req.set_scene_id(id);
          size_t b = sent * batch;
          req.set_rays(rays.substr(b * 32, std::min(batch, n - b) * 32));
          req.set_tree(tree);
          req.set_layout(layout);
          req.set_batch(sent);
          at[sent] = Clock::now();
          stream->Write(req);
          ++sent;
        }
        v1::OccludedResponse r;
        if (!stream->Read(&r)) break;
        lat[s].push_back(Seconds(at[r.batch()]) * 1000);
        ++got;
      }
      stream->WritesDone();
      stream->Finish();
    });
  for (auto& t : threads) t.join();
  Run out;
  out.rays_per_second = double(rays.size() / 32) * streams / Seconds(t0);
  for (auto& l : lat) out.latency_ms.insert(out.latency_ms.end(), l.begin(), l.end());
  return out;
}

/// The same work in this process: each "stream" a thread tracing the same batches.
double InProcess(const Bvh& bvh, const Scene& scene, const std::vector<Ray>& rays, size_t batch, int streams) {
  auto t0 = Clock::now();
  std::vector<std::thread> threads;
  for (int s = 0; s < streams; ++s)
    threads.emplace_back([&] {
      std::vector<uint8_t> occ(batch);
      for (size_t b = 0; b < rays.size(); b += batch) {
        size_t n = std::min(batch, rays.size() - b);
        TraceOccluded(bvh, scene, std::span<const Ray>(rays).subspan(b, n), {.kernel = Kernel::kFrontToBack, .threads = 1}, occ.data());
      }
    });
  for (auto& t : threads) t.join();
  return double(rays.size()) * streams / Seconds(t0);
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-service: srdh-server throughput and latency against in-process tracing on the same rays.\n"
               "Starts its own server (--server-bin) on loopback with a scratch --data-dir."};
  std::string scene_dir, server_bin = "build/server/srdh-server", data = "/tmp/srdh-bench-data";
  int res = 256, repeats = 3;
  bool auto_only = false;
  app.add_flag("--auto-only", auto_only, "only the TREE_AUTO section: rebuild from a 16x16 pre-render, then AUTO against Embree in 4096-ray batches");
  app.add_option("--scene", scene_dir, "scene directory with view.json")->required();
  app.add_option("--server-bin", server_bin, "srdh-server binary")->capture_default_str();
  app.add_option("--data-dir", data, "scratch data directory (removed first)")->capture_default_str();
  app.add_option("--res", res, "view resolution of the rays")->capture_default_str();
  app.add_option("--repeats", repeats, "runs per figure (medians)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  Scene scene = *LoadScene(scene_dir);
  Bvh bvh = *BuildSahBvh(scene);
  ShadowRaySet set = *GenerateShadowRays(scene, bvh, *LoadView(scene_dir + "/view.json"), {.resolution = res});
  std::string bytes(reinterpret_cast<const char*>(set.rays.data()), set.rays.size() * sizeof(Ray));
  fs::remove_all(data);
  auto server = StartServer(server_bin, data, 1);  // one tracing thread per call, like the in-process side
  client::Client c(server->Address());
  auto info = c.Upload(scene_dir);
  if (!info.ok()) return std::fprintf(stderr, "upload: %s\n", std::string(info.status().message()).c_str()), 1;

  if (!auto_only) {
  std::printf("Rays: %zu (%s at %dx%d), binary SAH tree, front-to-back; server --threads 1; medians of %d.\n\n", set.rays.size(),
              fs::path(scene_dir).filename().c_str(), res, res, repeats);
  std::printf("| batch rays | streams | in-process Mrays/s | service Mrays/s | service / in-process | p50 ms | p99 ms |\n");
  std::printf("|---:|---:|---:|---:|---:|---:|---:|\n");
  for (size_t batch : {256, 1024, 4096, 16384, 65536}) {
    for (int streams : {1, 2}) {
      std::vector<double> in, svc, p50, p99;
      for (int r = 0; r < repeats; ++r) {
        in.push_back(InProcess(bvh, scene, set.rays, batch, streams));
        Run run = Service(server->Address(), info->scene_id(), bytes, batch, streams);
        svc.push_back(run.rays_per_second);
        p50.push_back(Quantile(run.latency_ms, 0.5));
        p99.push_back(Quantile(run.latency_ms, 0.99));
      }
      std::printf("| %zu | %d | %.2f | %.2f | %.2f | %.3f | %.3f |\n", batch, streams, Median(in) / 1e6, Median(svc) / 1e6,
                  Median(svc) / Median(in), Median(p50), Median(p99));
      std::fflush(stdout);
    }
  }
  // The statistics counters: what one batch's Record costs, against tracing a 256-ray batch.
  service::TreeCounters counters;
  auto t0 = Clock::now();
  const int kRecords = 1000000;
  for (int i = 0; i < kRecords; ++i) counters.Record(256, 100, 9000, 120000 + i);
  double record_ns = Seconds(t0) * 1e9 / kRecords;
  std::vector<uint8_t> occ(256);
  t0 = Clock::now();
  int batches = 0;
  for (size_t b = 0; b + 256 <= set.rays.size(); b += 256, ++batches)
    TraceOccluded(bvh, scene, std::span<const Ray>(set.rays).subspan(b, 256), {.threads = 1}, occ.data());
  double batch_ns = Seconds(t0) * 1e9 / batches;
  std::printf("\nStatistics: %.1f ns per batch recorded (counters + latency histogram), %.4f%% of tracing one 256-ray batch (%.0f ns).\n",
              record_ns, 100 * record_ns / batch_ns, batch_ns);
  // Restart: the scene is reloaded from disk, hash-checked, and its SAH tree rebuilt.
  std::vector<double> restarts;
  for (int r = 0; r < repeats; ++r) {
    server.reset();
    server = StartServer(server_bin, data, 0);
    restarts.push_back(server->start_seconds());
  }
  std::printf("Restart to listening with this scene stored (%llu triangles): %.0f ms (median of %d).\n",
              (unsigned long long)info->triangles(), Median(restarts) * 1000, repeats);
  }
  // TREE_AUTO after a rebuild from a 16x16 pre-render, against the Embree tree, through the
  // service in 4096-ray batches (one stream), as GetStats reports them.
  {
    ShadowRaySet pre = *GenerateShadowRays(scene, bvh, *LoadView(scene_dir + "/view.json"), {.resolution = 16, .seed = 7});
    std::string pre_bytes(reinterpret_cast<const char*>(pre.rays.data()), pre.rays.size() * sizeof(Ray));
    if (auto sub = c.SubmitRays(info->scene_id(), pre_bytes); !sub.ok())
      return std::fprintf(stderr, "submit: %s\n", std::string(sub.status().message()).c_str()), 1;
    auto job = c.Rebuild(info->scene_id());
    if (!job.ok()) return std::fprintf(stderr, "rebuild: %s\n", std::string(job.status().message()).c_str()), 1;
    auto done = c.WatchRebuild(*job, nullptr);
    if (!done.ok() || done->phase() != v1::PHASE_DONE) return std::fprintf(stderr, "rebuild did not finish\n"), 1;
    std::vector<double> auto_runs, embree_runs;
    for (int r = 0; r < repeats; ++r) {
      auto_runs.push_back(Service(server->Address(), info->scene_id(), bytes, 4096, 1, v1::TREE_AUTO, v1::LAYOUT_DEFAULT).rays_per_second);
      embree_runs.push_back(Service(server->Address(), info->scene_id(), bytes, 4096, 1, v1::TREE_EMBREE, v1::LAYOUT_DEFAULT).rays_per_second);
    }
    auto stats = c.Stats(info->scene_id());
    if (!stats.ok() || stats->scenes_size() != 1) return std::fprintf(stderr, "stats failed\n"), 1;
    const v1::SceneStats& ss = stats->scenes(0);
    std::printf("\nTREE_AUTO after a rebuild from a 16x16 pre-render (%zu rays), 4096-ray batches, one stream, medians of %d:\n\n",
                pre.rays.size(), repeats);
    std::printf("- auto answers with **%s%s%s**: %s\n", ss.auto_tree().c_str(), ss.auto_layout().empty() ? "" : " ", ss.auto_layout().c_str(),
                ss.auto_reason().c_str());
    double auto_rate = 0, embree_rate = 0;
    for (const auto& t : ss.trees())
      if (t.version() == done->version()) {
        std::printf("- GetStats, version %llu, tree %s: %.2f Mrays/s over the time spent answering, %llu rays\n",
                    (unsigned long long)t.version(), t.tree().c_str(), t.rays_per_second() / 1e6, (unsigned long long)t.rays());
        if (t.tree() == "embree") embree_rate = t.rays_per_second();
        if (t.tree() == ss.auto_tree()) auto_rate = t.rays_per_second();
      }
    std::printf("- client-side: auto %.2f Mrays/s, embree %.2f Mrays/s (ratio %.2f)\n", Median(auto_runs) / 1e6,
                Median(embree_runs) / 1e6, Median(auto_runs) / Median(embree_runs));
    if (ss.auto_tree() != "embree")
      std::printf("- GetStats: auto's tree (%s, every layout of it counted together) / embree = %.2f\n", ss.auto_tree().c_str(),
                  embree_rate > 0 ? auto_rate / embree_rate : 0.0);
    else
      std::printf("- GetStats: auto is the Embree tree itself (one row for both)\n");
  }
  server.reset();
  fs::remove_all(data);
  return 0;
}
