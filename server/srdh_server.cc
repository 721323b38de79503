// srdh-server: flags, wiring and shutdown. Everything else lives in service/ and core/.
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <prometheus/exposer.h>
#include <signal.h>
#include <sys/stat.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <memory>
#include <thread>

#include "core/util/timer.h"
#include "grpc/health/v1/health.pb.h"
#include "service/convert.h"
#include "service/metrics.h"
#include "service/rebuild.h"
#include "service/scene_store.h"
#include "service/srdh_service.h"

int main(int argc, char** argv) {
  using namespace srdh::service;
  CLI::App app{
      "srdh-server: the srdh.v1 visibility service. Keeps each scene's SAH BVH, takes representative\n"
      "shadow rays, rebuilds SRDH trees in the background and answers occlusion and closest-hit\n"
      "queries over gRPC (with grpc.health.v1 and server reflection). Listens on loopback unless told.\n"
      "Example: srdh-server --data-dir /var/lib/srdh --metrics-listen 127.0.0.1:9464"};
  std::string listen = "127.0.0.1:50051", data_dir = "srdh-data", metrics_listen, port_file;
  ServerLimits limits;
  ServiceOptions service_options;
  RebuildOptions rebuild_options;
  int threads = 0;
  uint64_t max_message_mib = limits.max_message_bytes >> 20, max_scene_mib = limits.max_scene_bytes >> 20,
           memory_mib = limits.memory_budget_bytes >> 20;
  double drain_seconds = 10;
  app.add_option("--listen", listen, "address:port to serve gRPC on (port 0: any free port)")->capture_default_str();
  app.add_option("--data-dir", data_dir, "where scenes and ray sets are kept")->capture_default_str();
  app.add_option("--metrics-listen", metrics_listen, "address:port of a Prometheus /metrics endpoint (off if empty)");
  app.add_option("--port-file", port_file, "write the bound gRPC port here once listening (for tests and scripts)");
  app.add_option("--threads", threads, "cores for large batches and rebuilds (0: all)")->capture_default_str();
  app.add_option("--max-message-mib", max_message_mib, "largest gRPC message accepted, MiB")->capture_default_str();
  app.add_option("--max-rays-per-batch", limits.max_rays_per_batch, "rays in one query batch")->capture_default_str();
  app.add_option("--max-scene-mib", max_scene_mib, "bytes of one upload, MiB")->capture_default_str();
  app.add_option("--max-triangles", limits.max_triangles, "triangles of one scene")->capture_default_str();
  app.add_option("--max-scenes", limits.max_scenes, "scenes stored")->capture_default_str();
  app.add_option("--memory-budget-mib", memory_mib, "scenes and trees held in memory, MiB")->capture_default_str();
  app.add_option("--ray-set-cap", limits.ray_set_cap, "representative rays kept per scene (reservoir)")->capture_default_str();
  app.add_option("--sample-traffic", service_options.sample_traffic,
                 "fraction of query rays sampled into the ray set when a request does not say")->capture_default_str();
  app.add_option("--auto-rebuild", service_options.auto_rebuild,
                 "rebuild on its own once the ray set grew by max(--auto-rebuild-min-rays, 25%)")->capture_default_str();
  app.add_option("--auto-rebuild-min-rays", service_options.auto_rebuild_min_rays, "see --auto-rebuild")->capture_default_str();
  app.add_option("--rebuild-workers", rebuild_options.workers, "rebuilds running at once")->capture_default_str();
  app.add_option("--drain-seconds", drain_seconds, "on SIGTERM, how long in-flight calls may finish")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  limits.max_message_bytes = max_message_mib << 20;
  limits.max_scene_bytes = max_scene_mib << 20;
  limits.memory_budget_bytes = memory_mib << 20;
  service_options.threads = threads;
  rebuild_options.build_threads = threads;

  // SIGTERM/SIGINT are taken by a waiting thread, never by a handler mid-call.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  // The data directory is the server's alone: files 0600, directories 0700.
  ::umask(0077);
  HidePathsInMessages(data_dir);
  auto t0 = std::chrono::steady_clock::now();
  SceneStore store(data_dir, limits);
  absl::StatusOr<size_t> loaded = store.Open();
  if (!loaded.ok()) {
    std::fprintf(stderr, "srdh-server: %s\n", std::string(loaded.status().message()).c_str());
    return 1;
  }
  double open_ms = srdh::MsSince(t0);
  std::fprintf(stderr, "srdh-server: %zu scenes loaded from %s in %.0f ms\n", *loaded, data_dir.c_str(), open_ms);
  RebuildManager rebuilds(store, rebuild_options);
  SrdhService service(store, rebuilds, service_options);
  // Trees are not cached on disk (a SAH build is cheaper than reading one back, measured in
  // tests/bench/RESULTS.md); scenes whose ray set survived get their SRDH tree rebuilt in the
  // background, and answer from the SAH tree until then.
  if (service_options.auto_rebuild)
    for (const auto& e : store.List())
      if (e->RaySetSize() >= rebuild_options.min_rays) rebuilds.Start(e).IgnoreError();

  // Link grpc.health.v1's descriptor in, so that reflection can describe the built-in
  // health service (STACK.md trap 6).
  (void)grpc::health::v1::HealthCheckRequest::descriptor();
  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(listen, grpc::InsecureServerCredentials(), &port);
  builder.SetMaxReceiveMessageSize(static_cast<int>(std::min<uint64_t>(limits.max_message_bytes, INT32_MAX)));
  builder.SetMaxSendMessageSize(static_cast<int>(std::min<uint64_t>(limits.max_message_bytes, INT32_MAX)));
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "srdh-server: cannot listen on %s\n", listen.c_str());
    return 1;
  }
  std::unique_ptr<prometheus::Exposer> exposer;
  auto collectable = std::make_shared<StatsCollectable>(service, store);
  if (!metrics_listen.empty()) {
    try {
      exposer = std::make_unique<prometheus::Exposer>(metrics_listen);
      exposer->RegisterCollectable(collectable);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "srdh-server: cannot serve metrics on %s: %s\n", metrics_listen.c_str(), e.what());
      return 1;
    }
  }
  std::string host = listen.substr(0, listen.rfind(':'));
  std::fprintf(stderr, "srdh-server: listening on %s:%d%s\n", host.c_str(), port,
               metrics_listen.empty() ? "" : (", metrics on " + metrics_listen).c_str());
  if (!port_file.empty()) {
    std::string tmp = port_file + ".tmp";
    std::ofstream(tmp) << port << "\n";
    std::rename(tmp.c_str(), port_file.c_str());
  }
  server->GetHealthCheckService()->SetServingStatus(true);

  int sig = 0;
  sigwait(&signals, &sig);
  std::fprintf(stderr, "srdh-server: %s: draining (up to %.0f s)\n", sig == SIGTERM ? "SIGTERM" : "SIGINT", drain_seconds);
  server->GetHealthCheckService()->SetServingStatus(false);
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::milliseconds(static_cast<int64_t>(drain_seconds * 1000)));
  rebuilds.Stop();
  for (const auto& e : store.List())
    if (absl::Status s = e->PersistRaySet(); !s.ok())
      std::fprintf(stderr, "srdh-server: scene %s: ray set not saved: %s\n", e->id().c_str(), std::string(s.message()).c_str());
  std::fprintf(stderr, "srdh-server: stopped\n");
  return 0;
}
