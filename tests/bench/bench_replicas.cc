// srdh-bench-replicas: throughput of 1, 2 and 3 srdh-server replicas behind one client target
// (a list of loopback addresses, gRPC round_robin), in one run, against one replica. The
// replicas share one data directory (each its own --replica-name); the scene is uploaded
// through the first, and the others load it from the store. The client runs T threads of
// blocking Occluded calls of B rays for S seconds per setting. Replicas run with --threads R
// (default 1: one core's worth each), so the curve shows what adding replicas buys while
// cores are free, and where this machine's cores run out.
//
// Then the cold scene: after a rebuild has stored an SRDH tree, a fresh replica with
// --preload false answers its first query by reading the scene and the tree from the store,
// building the SAH tree and Embree's, and loading the stored tree; that first query's
// latency, against the next one's, is the cost of a cold scene, and the store's bytes over
// it the read rate a cold scene needs.
#include <CLI/CLI.hpp>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <thread>
#include <vector>

#include "bench_util.h"
#include "client/client.h"
#include "fixtures/server_process.h"
#include "core/bvh/sah_builder.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"

namespace fs = std::filesystem;
using namespace srdh;

namespace {

/// A replica over the shared data directory `data`, its port and log files in `dir`.
std::unique_ptr<srdh::testing::ServerProcess> StartReplica(const std::string& bin, const std::string& dir, const std::string& data,
                                                          int threads, bool preload = true) {
  fs::create_directories(dir);
  auto replica = std::make_unique<srdh::testing::ServerProcess>(
      data,
      std::vector<std::string>{"--replica-name", fs::path(dir).filename().string(), "--auto-rebuild", "false", "--threads",
                               std::to_string(threads), "--preload", preload ? "true" : "false"},
      dir + "/server", bin);
  if (!replica->ok()) std::exit(1);
  return replica;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-replicas: rays/s of 1, 2 and 3 srdh-server replicas behind one round_robin client target."};
  std::string server_bin, scene_dir;
  int seconds = 5, client_threads = 4, batch = 4096, replica_threads = 1, repeats = 3, max_replicas = 3;
  app.add_option("--server-bin", server_bin, "srdh-server")->required();
  app.add_option("--scene", scene_dir, "scene directory with view.json")->required();
  app.add_option("--seconds", seconds, "per measurement")->capture_default_str();
  app.add_option("--client-threads", client_threads, "threads of blocking Occluded calls")->capture_default_str();
  app.add_option("--batch", batch, "rays per call")->capture_default_str();
  app.add_option("--replica-threads", replica_threads, "each replica's --threads")->capture_default_str();
  app.add_option("--replicas", max_replicas, "up to this many replicas")->capture_default_str();
  app.add_option("--repeats", repeats, "measurements per setting, interleaved (medians)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  absl::StatusOr<Scene> scene = LoadScene(scene_dir);
  absl::StatusOr<View> view = LoadView(scene_dir + "/view.json");
  if (!scene.ok() || !view.ok()) {
    std::fprintf(stderr, "srdh-bench-replicas: %s: cannot load the scene or its view\n", scene_dir.c_str());
    return 1;
  }
  Bvh sah = *BuildSahBvh(*scene);
  std::vector<Ray> rays = GenerateShadowRays(*scene, sah, *view, {.resolution = 256})->rays;
  std::string bytes(reinterpret_cast<const char*>(rays.data()), std::min<size_t>(rays.size(), batch) * sizeof(Ray));
  std::string work = (fs::temp_directory_path() / ("srdh-bench-replicas-" + std::to_string(getpid()))).string();
  std::vector<std::unique_ptr<srdh::testing::ServerProcess>> replicas;
  std::string id;
  const std::string data = work + "/data";
  for (int i = 0; i < max_replicas; ++i) {
    replicas.push_back(StartReplica(server_bin, work + "/r" + std::to_string(i), data, replica_threads));
    client::Client one(replicas.back()->Address());
    if (i == 0) {  // through the first; the others load it from the shared store when they start
      auto info = one.Upload(scene_dir);
      if (!info.ok()) {
        std::fprintf(stderr, "srdh-bench-replicas: upload: %s\n", info.status().ToString().c_str());
        return 1;
      }
      id = info->scene_id();
    } else if (!one.GetScene(id).ok()) {
      std::fprintf(stderr, "srdh-bench-replicas: replica %d does not find the scene in the shared store\n", i);
      return 1;
    }
  }
  std::printf("Scene %s, %d-ray batches of its view's shadow rays, %d client threads, replicas with --threads %d, %d s per "
              "measurement, medians of %d; machine cores: %u\n\n",
              fs::path(scene_dir).filename().c_str(), static_cast<int>(bytes.size() / sizeof(Ray)), client_threads, replica_threads,
              seconds, repeats, std::thread::hardware_concurrency());
  std::vector<std::vector<double>> rate(max_replicas + 1);
  for (int rep = 0; rep < repeats; ++rep)
    for (int n = 1; n <= max_replicas; ++n) {
      std::string target;
      for (int i = 0; i < n; ++i) target += (i ? "," : "") + replicas[i]->Address();
      client::Client c(target);
      for (int i = 0; i < 3 * n; ++i) c.Occluded(id, bytes, v1::TREE_AUTO).IgnoreError();  // connect to every replica
      std::atomic<uint64_t> answered{0}, failed{0};
      std::atomic<bool> stop{false};
      std::vector<std::thread> load;
      auto t0 = std::chrono::steady_clock::now();
      for (int t = 0; t < client_threads; ++t)
        load.emplace_back([&] {
          while (!stop) {
            auto r = c.Occluded(id, bytes, v1::TREE_AUTO);
            if (r.ok()) answered += r->ray_count(); else ++failed;
          }
        });
      std::this_thread::sleep_for(std::chrono::seconds(seconds));
      stop = true;
      for (auto& t : load) t.join();
      double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      rate[n].push_back(answered / s);
      if (failed) std::fprintf(stderr, "srdh-bench-replicas: %llu failed calls with %d replicas\n", (unsigned long long)failed.load(), n);
    }
  std::printf("| replicas | M rays/s | against one |\n|---:|---:|---:|\n");
  double one = bench::Median(rate[1]);
  for (int n = 1; n <= max_replicas; ++n)
    std::printf("| %d | %.2f | %.2fx |\n", n, bench::Median(rate[n]) / 1e6, bench::Median(rate[n]) / one);

  // The cold scene, with a stored SRDH tree.
  {
    client::Client first(replicas[0]->Address());
    std::string train(reinterpret_cast<const char*>(rays.data()), std::min<size_t>(rays.size(), 4096) * sizeof(Ray));
    auto job = first.SubmitRays(id, train).ok() ? first.Rebuild(id) : absl::StatusOr<std::string>(absl::InternalError("SubmitRays"));
    if (!job.ok() || !first.WatchRebuild(*job, nullptr).ok()) {
      std::fprintf(stderr, "srdh-bench-replicas: rebuild for the cold-scene run failed\n");
      return 1;
    }
  }
  uint64_t stored_bytes = 0;
  for (const auto& f : fs::recursive_directory_iterator(data + "/scenes/" + id))
    if (f.is_regular_file()) stored_bytes += f.file_size();
  std::vector<double> cold_ms, warm_ms;
  for (int rep = 0; rep < repeats; ++rep) {
    auto fresh = StartReplica(server_bin, work + "/cold" + std::to_string(rep), data, replica_threads, /*preload=*/false);
    client::Client c(fresh->Address());
    c.ListScenes().IgnoreError();  // connected before the clock starts
    for (int k = 0; k < 2; ++k) {
      auto t0 = std::chrono::steady_clock::now();
      auto r = c.Occluded(id, bytes, v1::TREE_AUTO);
      double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
      if (!r.ok()) {
        std::fprintf(stderr, "srdh-bench-replicas: cold query: %s\n", r.status().ToString().c_str());
        return 1;
      }
      (k == 0 ? cold_ms : warm_ms).push_back(ms);
    }
    fresh.reset();
  }
  double cold = bench::Median(cold_ms), warm = bench::Median(warm_ms);
  std::printf("\nCold scene (a fresh replica, --preload false, the scene and its stored SRDH tree in the shared store: %.1f MB), medians of %d:\n\n",
              stored_bytes / 1e6, repeats);
  std::printf("| first query | next query | load | store bytes over the load |\n|---:|---:|---:|---:|\n");
  std::printf("| %.0f ms | %.1f ms | %.0f ms | %.1f MB/s |\n", cold, warm, cold - warm, stored_bytes / 1e6 / ((cold - warm) / 1e3));
  replicas.clear();  // each stopped (SIGTERM) and waited for
  fs::remove_all(work);
  return 0;
}
