// srdh-server: flags, wiring and shutdown. Everything else lives in service/ and core/.
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <malloc.h>
#include <signal.h>

#include <condition_variable>
#include <mutex>
#include <thread>
#include <sys/stat.h>
#include <unistd.h>

#include <CLI/CLI.hpp>

#include "core/simd/simd.h"
#include "core/trace.h"
#include <chrono>
#include <cstdio>
#include <fstream>
#include <memory>
#include <thread>

#include "core/util/timer.h"
#include "grpc/health/v1/health.pb.h"
#include "rpc/auth.h"
#include "rpc/convert.h"
#include "http/http_endpoint.h"
#include "http/metrics.h"
#include "rebuild/rebuild.h"
#include "store/scene_store.h"
#include "rpc/srdh_service.h"
#include "rebuild/store_poller.h"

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
  std::string tls_cert, tls_key, tls_client_ca, auth_tokens;
  bool insecure_listen = false, reflection = true;
  int max_threads = 64;
  app.add_option("--listen", listen, "address:port to serve gRPC on (port 0: any free port)")->capture_default_str();
  app.add_option("--data-dir", data_dir,
                 "where scenes, ray sets and SRDH trees are kept; replicas may share one (a ReadWriteMany volume: NFSv4, "
                 "CephFS), each with its own --replica-name")->capture_default_str();
  StoreOptions store_options;
  {
    char host[256] = {0};
    if (::gethostname(host, sizeof host - 1) == 0 && ValidReplicaName(host)) store_options.replica = host;
  }
  app.add_option("--replica-name", store_options.replica,
                 "this replica's name in --data-dir: its part of each ray set, its staging area, and the holder named in "
                 "rebuild leases (default: the host name, which a StatefulSet keeps per pod); replicas sharing a data "
                 "directory need different names")->capture_default_str();
  double poll_seconds = 2;
  app.add_option("--poll-seconds", poll_seconds,
                 "how often to look in --data-dir for what other replicas did: new and deleted scenes, newer SRDH trees, "
                 "default precisions, their ray set parts, rebuilds whose replica died (taken over here); 0: never")
      ->check(CLI::Range(0.0, 3600.0))->capture_default_str();
  app.add_option("--preload", store_options.preload,
                 "at start, load every stored scene that fits in --memory-budget-mib (and, at each poll, new ones that fit "
                 "beside them); false: each scene loads on its first query")->capture_default_str();
  app.add_option("--metrics-listen", metrics_listen,
                 "address:port of the HTTP side (off if empty): the dashboard at /, GetStats as JSON at /api/stats, "
                 "Prometheus text at /metrics; with --auth-tokens each asks for a query-role token (header "
                 "'Authorization: Bearer TOKEN', or ?token=TOKEN on the page's address); with --tls-cert, HTTPS with the same "
                 "certificate; off loopback it needs TLS and tokens, as --listen does");
  app.add_option("--port-file", port_file, "write the bound gRPC port here once listening (for tests and scripts)");
  std::string http_port_file;
  app.add_option("--http-port-file", http_port_file, "write the bound port of --metrics-listen here (written before --port-file)");
  srdh::service::HttpLimits http_limits;
  app.add_option("--http-head-timeout", http_limits.head_timeout_s,
                 "seconds a client of --metrics-listen has from connecting (or a kept-alive request's first byte) to the end of its "
                 "request head, TLS handshake included: one deadline for the whole head, so a client trickling bytes is cut off")
      ->capture_default_str()->check(CLI::Range(0.1, 600.0));
  app.add_option("--http-keep-alive", http_limits.keep_alive_s, "seconds a kept-alive HTTP connection may stay silent between requests")
      ->capture_default_str()->check(CLI::Range(0.0, 3600.0));
  app.add_option("--http-write-timeout", http_limits.write_timeout_s, "seconds an HTTP client has to take a whole response")
      ->capture_default_str()->check(CLI::Range(0.1, 3600.0));
  app.add_option("--http-max-connections", http_limits.max_connections,
                 "HTTP connections held at once; beyond it a new one pushes out the one waiting longest for its request head")
      ->capture_default_str()->check(CLI::Range(8, 65536));
  app.add_option("--http-threads", http_limits.workers,
                 "HTTP worker threads; they see only complete requests (one event loop holds every connection)")
      ->capture_default_str()->check(CLI::Range(1, 256));
  app.add_option("--threads", threads, "cores for large batches and rebuilds (0: all)")->capture_default_str();
  std::string simd = "auto";
  app.add_option("--simd", simd, "SIMD path of the wide traversal: auto (the best this CPU has), sse2, avx2, avx512 "
                                 "(the SRDH_SIMD environment variable sets the same)")->capture_default_str();
  app.add_option("--max-message-mib", max_message_mib, "largest gRPC message accepted, MiB")->capture_default_str();
  app.add_option("--max-rays-per-batch", limits.max_rays_per_batch, "rays in one query batch")->capture_default_str();
  app.add_option("--max-scene-mib", max_scene_mib, "bytes of one upload, MiB")->capture_default_str();
  app.add_option("--max-triangles", limits.max_triangles, "triangles of one scene")->capture_default_str();
  app.add_option("--max-node-instances", limits.max_node_instances,
                 "node instances one glTF scene may expand to (a node reached by k paths from the roots counts k times), "
                 "counted before anything is expanded")
      ->capture_default_str();
  app.add_option("--max-scenes", limits.max_scenes, "scenes stored")->capture_default_str();
  app.add_option("--memory-budget-mib", memory_mib,
                 "scenes, trees and ray sets held in memory, MiB; past it, the least recently used scenes that no call holds "
                 "are evicted, and reload from --data-dir on their next query")->capture_default_str();
  app.add_option("--max-texture-texels", limits.max_texture_texels,
                 "width x height of one alpha mask, checked from the image header before decoding")->capture_default_str();
  app.add_option("--ray-set-cap", limits.ray_set_cap, "representative rays kept per scene (reservoir)")->capture_default_str();
  app.add_option("--sample-traffic", service_options.sample_traffic,
                 "fraction of query rays sampled into the ray set when a request does not say; also the most that a token "
                 "below the write role may sample (sampling writes the ray set, as SubmitRays does): its larger "
                 "sample_fraction is lowered to this, the query is answered all the same, and the answer's trailing "
                 "metadata 'srdh-sample-fraction-clamped' says so")
      ->check(CLI::Range(0.0, 1.0))->capture_default_str();
  app.add_option("--auto-rebuild", service_options.auto_rebuild,
                 "rebuild on its own once the ray set grew by max(--auto-rebuild-min-rays, 25%)")->capture_default_str();
  app.add_option("--auto-rebuild-min-rays", service_options.auto_rebuild_min_rays, "see --auto-rebuild")->capture_default_str();
  std::string precision = "fast";
  app.add_option("--precision", precision,
                 "triangle test of queries that do not say: fast (Moller-Trumbore) or robust (watertight: no ray passes "
                 "between triangles sharing an edge; 0.89-1.05x fast's speed)")
      ->check(CLI::IsMember({"fast", "robust"}))->capture_default_str();
  std::string alpha = "exact";
  app.add_option("--alpha", alpha,
                 "alpha-tested triangles in queries that do not say: exact (a hit counts where the mask lets it) or opaque "
                 "(solid: faster where foliage is, and wrong there; measured in docs/TRADES.md)")
      ->check(CLI::IsMember({"exact", "opaque"}))->capture_default_str();
  std::string stats = "sampled";
  app.add_option("--stats", stats,
                 "what queries that do not say add to GetStats and /metrics: sampled (each batch's counts and latency, and "
                 "the observed steps of the rays --sample-traffic samples), exact (also every ray's wide node visits, on the "
                 "counted wide kernels) or off (no statistics work at all)")
      ->check(CLI::IsMember({"sampled", "exact", "off"}))->capture_default_str();
  app.add_option("--rebuild-drift", service_options.rebuild_drift,
                 "with --auto-rebuild: also rebuild when the step reduction of the SRDH tree over the SAH tree, measured on "
                 "sampled live rays (--sample-traffic), falls by this much (0.10: ten points) from the first window of "
                 "--drift-window-rays rays after a rebuild to the latest window; 0: never")
      ->check(CLI::Range(0.0, 1.0))->capture_default_str();
  app.add_option("--drift-window-rays", service_options.drift_window_rays, "see --rebuild-drift")
      ->check(CLI::PositiveNumber)->capture_default_str();
  app.add_option("--rebuild-workers", rebuild_options.workers, "rebuilds running at once")->capture_default_str();
  app.add_option("--srdh-rotate-passes", rebuild_options.rotate_passes,
                 "after each SRDH build, passes of tree rotations chosen by the exact steps of the ray set (0: none; "
                 "from 16x16 rays: 3-24% fewer steps on unseen rays, 10-30 ms on 100k-450k triangles)")
      ->check(CLI::Range(0, 16))->capture_default_str();
  app.add_option("--srdh-refine", rebuild_options.refine,
                 "after each SRDH build (and its rotations), every node's order chosen again by the exact steps of the ray set")
      ->capture_default_str();
  app.add_option("--drain-seconds", drain_seconds, "on SIGTERM, how long in-flight calls may finish")->capture_default_str();
  app.add_option("--tls-cert", tls_cert, "PEM certificate chain: serve gRPC over TLS (with --tls-key)")->check(CLI::ExistingFile);
  app.add_option("--tls-key", tls_key, "PEM private key of --tls-cert")->check(CLI::ExistingFile);
  app.add_option("--tls-client-ca", tls_client_ca, "PEM CA bundle: require and verify client certificates (mutual TLS)")
      ->check(CLI::ExistingFile);
  app.add_option("--auth-tokens", auth_tokens,
                 "token file: one 'TOKEN ROLE' a line (roles: query < write < admin; '#' comments); calls then need "
                 "'authorization: Bearer TOKEN' metadata")->check(CLI::ExistingFile);
  app.add_flag("--insecure-listen", insecure_listen,
               "allow a non-loopback --listen without TLS and tokens (anyone who can reach the port can upload and delete)");
  app.add_option("--max-threads", max_threads,
                 "gRPC handler threads (the synchronous server holds one per call in flight); calls beyond them are "
                 "answered RESOURCE_EXHAUSTED at once instead of queueing without bound")
      ->capture_default_str()->check(CLI::Range(4, 4096));
  double stream_idle_seconds = 60;
  app.add_option("--stream-idle-seconds", stream_idle_seconds,
                 "a stream (OccludedStream, IntersectStream, SubmitRays, UploadScene, WatchRebuild) that waits this long on "
                 "its client, for its next message or for it to take an answer, is ended DEADLINE_EXCEEDED, and its handler "
                 "thread goes back to the pool; time spent answering does not count, nor a WatchRebuild waiting for its job; "
                 "0: never")
      ->check(CLI::Range(0.0, 86400.0))->capture_default_str();
  int max_streams_per_client = 0;
  app.add_option("--max-streams-per-client", max_streams_per_client,
                 "streams one client may hold open at once, so that one client cannot hold every --max-threads handler "
                 "thread: a client is a token with --auth-tokens, else a host (the peer address without its port: behind a "
                 "proxy that hides client addresses, every client is one); the next stream is refused RESOURCE_EXHAUSTED "
                 "naming this flag; unary calls are not counted; 0: a quarter of --max-threads (16 of the default 64)")
      ->check(CLI::Range(0, 4096))->capture_default_str();
  app.add_option("--reflection", reflection, "serve gRPC server reflection (grpcurl list/describe)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  service_options.precision = precision == "robust" ? srdh::Precision::kRobust : srdh::Precision::kFast;
  service_options.alpha = alpha == "opaque" ? srdh::AlphaMode::kOpaque : srdh::AlphaMode::kExact;
  service_options.stats = stats == "exact" ? srdh::service::StatsMode::kExact
                          : stats == "off" ? srdh::service::StatsMode::kOff
                                           : srdh::service::StatsMode::kSampled;
  if (absl::Status s = srdh::ForceSimdPath(simd); !s.ok()) {
    std::fprintf(stderr, "srdh-server: --simd: %s\n", std::string(s.message()).c_str());
    return 2;
  }
  std::fprintf(stderr, "srdh-server: traversal %s, wide layout %s\n", srdh::SimdSummary().c_str(),
               std::string(srdh::LayoutName(srdh::DefaultWideLayout())).c_str());
  if (tls_cert.empty() != tls_key.empty()) {
    std::fprintf(stderr, "srdh-server: --tls-cert and --tls-key go together\n");
    return 2;
  }
  if (!tls_client_ca.empty() && tls_cert.empty()) {
    std::fprintf(stderr, "srdh-server: --tls-client-ca needs --tls-cert and --tls-key\n");
    return 2;
  }
  if (!metrics_listen.empty() && !IsLoopbackListen(metrics_listen) && (tls_cert.empty() || auth_tokens.empty()) && !insecure_listen) {
    std::fprintf(stderr,
                 "srdh-server: refusing to serve the dashboard and metrics on %s without TLS and tokens: anyone who reaches it\n"
                 "could read every scene's statistics. Give --tls-cert, --tls-key and --auth-tokens, or --insecure-listen.\n",
                 metrics_listen.c_str());
    return 2;
  }
  if (!IsLoopbackListen(listen) && (tls_cert.empty() || auth_tokens.empty()) && !insecure_listen) {
    std::fprintf(stderr,
                 "srdh-server: refusing to listen on %s without TLS and tokens: anyone who reaches it could upload, read\n"
                 "answers and delete. Give --tls-cert, --tls-key and --auth-tokens, or --insecure-listen to accept that.\n",
                 listen.c_str());
    return 2;
  }
  Authorizer authorizer;
  if (!auth_tokens.empty()) {
    absl::StatusOr<TokenTable> tokens = TokenTable::Load(auth_tokens);
    if (!tokens.ok()) {
      std::fprintf(stderr, "srdh-server: --auth-tokens: %s\n", std::string(tokens.status().message()).c_str());
      return 2;
    }
    std::fprintf(stderr, "srdh-server: %zu tokens loaded; calls need a bearer token\n", tokens->size());
    authorizer = Authorizer(std::move(*tokens));
  }
  std::shared_ptr<grpc::ServerCredentials> credentials = grpc::InsecureServerCredentials();
  if (!tls_cert.empty()) {
    auto read = [](const std::string& path) {
      std::ifstream in(path);
      return std::string(std::istreambuf_iterator<char>(in), {});
    };
    grpc::SslServerCredentialsOptions ssl(tls_client_ca.empty() ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                                                                : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
    ssl.pem_key_cert_pairs.push_back({read(tls_key), read(tls_cert)});
    if (!tls_client_ca.empty()) ssl.pem_root_certs = read(tls_client_ca);
    credentials = grpc::SslServerCredentials(ssl);
  }
  limits.max_message_bytes = max_message_mib << 20;
  limits.max_scene_bytes = max_scene_mib << 20;
  limits.memory_budget_bytes = memory_mib << 20;
  service_options.threads = threads;
  service_options.max_threads = max_threads;
  service_options.stream_idle_seconds = stream_idle_seconds;
  service_options.max_streams_per_client = max_streams_per_client > 0 ? max_streams_per_client : std::max(1, max_threads / 4);
  rebuild_options.build_threads = threads;

  // SIGTERM/SIGINT are taken by a waiting thread, never by a handler mid-call.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  // glibc gives each of up to 8 x cores threads its own malloc arena; with 50 handler threads
  // that made RSS swing by 14% under a steady ghz load (deploy/load.sh). Two arenas per core
  // kept it within 4% and 20 MiB lower, at the same throughput (tests/bench/RESULTS.md).
  ::mallopt(M_ARENA_MAX, static_cast<int>(std::max(2u, 2 * std::thread::hardware_concurrency())));
  // The data directory is the server's alone: files 0600, directories 0700.
  ::umask(0077);
  HidePathsInMessages(data_dir);
  auto t0 = std::chrono::steady_clock::now();
  if (!ValidReplicaName(store_options.replica)) {
    std::fprintf(stderr, "srdh-server: --replica-name '%s': use 1-64 of A-Z a-z 0-9 . _ - (not starting with '.')\n", store_options.replica.c_str());
    return 2;
  }
  SceneStore store(data_dir, limits, store_options);
  absl::StatusOr<size_t> loaded = store.Open();
  if (!loaded.ok()) {
    std::fprintf(stderr, "srdh-server: %s\n", std::string(loaded.status().message()).c_str());
    return 1;
  }
  double open_ms = srdh::MsSince(t0);
  std::fprintf(stderr, "srdh-server: replica %s: %zu of %zu stored scenes loaded from %s in %.0f ms\n", store.replica().c_str(), *loaded,
               store.Stored(), data_dir.c_str(), open_ms);
  RebuildManager rebuilds(store, rebuild_options);
  std::unique_ptr<StorePoller> poller;
  if (poll_seconds > 0) poller = std::make_unique<StorePoller>(store, rebuilds, poll_seconds);
  SrdhService service(store, rebuilds, service_options, std::move(authorizer));
  // A scene's SRDH tree is stored with its version at each rebuild and loaded at start; a
  // scene whose ray set survived but whose tree did not gets it rebuilt in the background,
  // and answers from the SAH tree until then.
  if (service_options.auto_rebuild)
    for (const auto& e : store.List())
      if (e->RaySetSize() >= rebuild_options.min_rays && !e->Snapshot()->srdh) rebuilds.Start(e).IgnoreError();

  // Link grpc.health.v1's descriptor in, so that reflection can describe the built-in
  // health service (Debian's gRPC links it without one).
  (void)grpc::health::v1::HealthCheckRequest::descriptor();
  grpc::EnableDefaultHealthCheckService(true);
  if (reflection) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(listen, credentials, &port);
  builder.SetMaxReceiveMessageSize(static_cast<int>(std::min<uint64_t>(limits.max_message_bytes, INT32_MAX)));
  builder.SetMaxSendMessageSize(static_cast<int>(std::min<uint64_t>(limits.max_message_bytes, INT32_MAX)));
  grpc::ResourceQuota quota("srdh-server");
  quota.SetMaxThreads(max_threads);
  builder.SetResourceQuota(quota);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "srdh-server: cannot listen on %s\n", listen.c_str());
    return 1;
  }
  std::unique_ptr<HttpEndpoint> http;
  if (!metrics_listen.empty()) {
    absl::StatusOr<std::unique_ptr<HttpEndpoint>> h = HttpEndpoint::Start(metrics_listen, [&service] { return service.Report(); }, service.auth(),
                                                                           {.cert_file = tls_cert, .key_file = tls_key}, http_limits);
    if (!h.ok()) {
      std::fprintf(stderr, "srdh-server: %s\n", std::string(h.status().message()).c_str());
      return 1;
    }
    http = std::move(*h);
  }
  std::string host = listen.substr(0, listen.rfind(':'));
  std::fprintf(stderr, "srdh-server: listening on %s:%d (%s%s, %s)%s\n", host.c_str(), port, tls_cert.empty() ? "plaintext" : "TLS",
               tls_client_ca.empty() ? "" : " with client certificates", auth_tokens.empty() ? "no tokens" : "bearer tokens",
               metrics_listen.empty() ? ""
                                      : absl::StrCat(", dashboard and metrics on ", tls_cert.empty() ? "http" : "https", "://", metrics_listen.substr(0, metrics_listen.rfind(':')),
                                                     ":", http->port(), "/").c_str());
  if (!IsLoopbackListen(listen) && (tls_cert.empty() || auth_tokens.empty()))
    std::fprintf(stderr, "srdh-server: WARNING: %s is reachable from other machines without TLS and tokens (--insecure-listen)\n",
                 listen.c_str());
  auto write_port = [](const std::string& file, int p) {
    std::string tmp = file + ".tmp";
    std::ofstream(tmp) << p << "\n";
    std::rename(tmp.c_str(), file.c_str());
  };
  if (!http_port_file.empty() && http) write_port(http_port_file, http->port());
  if (!port_file.empty()) write_port(port_file, port);  // last: a script waiting on it finds both
  // SERVING until the drain: a server whose handler threads are all held still is this
  // replica's to answer (a NOT_SERVING there would let one client take every replica out of
  // its load balancer); /metrics shows it (srdh_calls_in_flight against srdh_handler_threads,
  // srdh_streams_refused_total), and --max-streams-per-client and --stream-idle-seconds bound it.
  server->GetHealthCheckService()->SetServingStatus(true);

  int sig = 0;
  sigwait(&signals, &sig);
  std::fprintf(stderr, "srdh-server: %s: draining (up to %.0f s)\n", sig == SIGTERM ? "SIGTERM" : "SIGINT", drain_seconds);
  server->GetHealthCheckService()->SetServingStatus(false);
  // At the drain's end, every load still running stops (a call's sees its cancellation too,
  // a poll's does not): Shutdown then returns without waiting for them.
  std::mutex drain_mu;
  std::condition_variable drained;
  bool drain_over = false;
  std::thread canceller([&] {
    std::unique_lock<std::mutex> lock(drain_mu);
    drained.wait_for(lock, std::chrono::milliseconds(static_cast<int64_t>(drain_seconds * 1000)), [&] { return drain_over; });
    store.CancelLoads();
  });
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::milliseconds(static_cast<int64_t>(drain_seconds * 1000)));
  {
    std::lock_guard<std::mutex> lock(drain_mu);
    drain_over = true;
  }
  drained.notify_all();
  canceller.join();
  if (poller) poller->Stop();
  rebuilds.Stop();
  for (const auto& e : store.List())
    if (absl::Status s = e->PersistRaySet(); !s.ok())
      std::fprintf(stderr, "srdh-server: scene %s: ray set not saved: %s\n", e->id().c_str(), std::string(s.message()).c_str());
  std::fprintf(stderr, "srdh-server: stopped\n");
  return 0;
}
