// srdh-server: flags (ServerOptions, ParseFlags), wiring (Serve) and shutdown. Everything else
// lives in the layers below: rpc/ and http/ on rebuild/, replica/, store/, engine/ and core/.
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <malloc.h>
#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <fstream>
#include <memory>
#include <mutex>
#include <optional>
#include <thread>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/simd/simd.h"
#include "core/trace/trace.h"
#include "core/util/timer.h"
#include "grpc/health/v1/health.pb.h"
#include "http/http_endpoint.h"
#include "rebuild/rebuild.h"
#include "rebuild/rebuild_stats.h"
#include "rebuild/store_poller.h"
#include "rpc/auth.h"
#include "rpc/convert.h"
#include "rpc/srdh_service.h"
#include "rpc/unix_socket.h"
#include "store/scene_store.h"

namespace srdh::service {
namespace {

/// Everything the flags say (srdh-server --help explains each one).
struct ServerOptions {
  std::string listen = "127.0.0.1:50051", data_dir = "srdh-data", metrics_listen, port_file, http_port_file;
  ServerLimits limits;
  ServiceOptions service;
  RebuildOptions rebuild;
  StoreOptions store;
  HttpLimits http;
  int threads = 0;
  std::string simd = "auto";
  std::string wide_collapse = "rays";  // --wide-collapse: rays or greedy
  std::string srdh_silent = "fresh";   // --srdh-silent: fresh or restrict
  uint64_t max_message_mib = ServerLimits{}.max_message_bytes >> 20, max_scene_mib = ServerLimits{}.max_scene_bytes >> 20,
           memory_mib = ServerLimits{}.memory_budget_bytes >> 20;
  std::string precision = "fast", alpha = "exact", stats = "sampled";
  double poll_seconds = 2, drain_seconds = 10, stream_idle_seconds = 60;
  std::string tls_cert, tls_key, tls_client_ca, auth_tokens;
  bool insecure_listen = false, reflection = true;
  int max_threads = 64, max_streams_per_client = 0;
  std::string unix_socket_mode = "0600";
  uint64_t shm_max_mib = RegionLimits{}.max_bytes >> 20;
};

/// Where gRPC listens and the store: the data directory and this replica in it.
void AddStoreFlags(CLI::App& app, ServerOptions& o) {
  app.add_option("--listen", o.listen,
                 "address:port to serve gRPC on (port 0: any free port), or unix:PATH for a unix socket (local clients only, "
                 "tokens as on TCP; PATH must not exist unless it is a stale socket; removed at shutdown)")->capture_default_str();
  app.add_option("--unix-socket-mode", o.unix_socket_mode,
                 "with --listen unix:PATH, the socket's mode (octal): 0600 lets only the server's user connect, 0660 its group "
                 "too; it is created under umask 0077 and then set to this")->capture_default_str();
  app.add_option("--data-dir", o.data_dir,
                 "where scenes, ray sets and SRDH trees are kept; replicas may share one (a ReadWriteMany volume: NFSv4, "
                 "CephFS), each with its own --replica-name")->capture_default_str();
  app.add_option("--replica-name", o.store.replica,
                 "this replica's name in --data-dir: its part of each ray set, its staging area, and the holder named in "
                 "rebuild leases (default: the host name, which a StatefulSet keeps per pod); replicas sharing a data "
                 "directory need different names")->capture_default_str();
  app.add_option("--poll-seconds", o.poll_seconds,
                 "how often to look in --data-dir for what other replicas did: new and deleted scenes, newer SRDH trees, "
                 "default precisions, their ray set parts, rebuilds whose replica died (taken over here); 0: never")
      ->check(CLI::Range(0.0, 3600.0))->capture_default_str();
  app.add_option("--preload", o.store.preload,
                 "at start, load every stored scene that fits in --memory-budget-mib (and, at each poll, new ones that fit "
                 "beside them); false: each scene loads on its first query")->capture_default_str();
}

/// The HTTP side (--metrics-listen) and the port files.
void AddHttpFlags(CLI::App& app, ServerOptions& o) {
  app.add_option("--metrics-listen", o.metrics_listen,
                 "address:port of the HTTP side (off if empty): the dashboard at /, GetStats as JSON at /api/stats, "
                 "Prometheus text at /metrics; with --auth-tokens each asks for a query-role token (header "
                 "'Authorization: Bearer TOKEN', or ?token=TOKEN on the page's address); with --tls-cert, HTTPS with the same "
                 "certificate; off loopback it needs TLS and tokens, as --listen does");
  app.add_option("--port-file", o.port_file, "write the bound gRPC port here once listening (for tests and scripts)");
  app.add_option("--http-port-file", o.http_port_file, "write the bound port of --metrics-listen here (written before --port-file)");
  app.add_option("--http-head-timeout", o.http.head_timeout_s,
                 "seconds a client of --metrics-listen has from connecting (or a kept-alive request's first byte) to the end of its "
                 "request head, TLS handshake included: one deadline for the whole head, so a client trickling bytes is cut off")
      ->capture_default_str()->check(CLI::Range(0.1, 600.0));
  app.add_option("--http-keep-alive", o.http.keep_alive_s, "seconds a kept-alive HTTP connection may stay silent between requests")
      ->capture_default_str()->check(CLI::Range(0.0, 3600.0));
  app.add_option("--http-write-timeout", o.http.write_timeout_s, "seconds an HTTP client has to take a whole response")
      ->capture_default_str()->check(CLI::Range(0.1, 3600.0));
  app.add_option("--http-max-connections", o.http.max_connections,
                 "HTTP connections held at once; beyond it a new one pushes out the one waiting longest for its request head")
      ->capture_default_str()->check(CLI::Range(8, 65536));
  app.add_option("--http-threads", o.http.workers,
                 "HTTP worker threads; they see only complete requests (one event loop holds every connection)")
      ->capture_default_str()->check(CLI::Range(1, 256));
}

/// Cores, the SIMD path and the limits on what a client may send or store.
void AddLimitFlags(CLI::App& app, ServerOptions& o) {
  app.add_option("--threads", o.threads, "cores for large batches and rebuilds (0: all)")->capture_default_str();
  app.add_option("--simd", o.simd, "SIMD path of the wide traversal: auto (the best this CPU has), sse2, avx2, avx512 "
                                 "(the SRDH_SIMD environment variable sets the same)")->capture_default_str();
  app.add_option("--max-message-mib", o.max_message_mib, "largest gRPC message accepted, MiB")->capture_default_str();
  app.add_option("--max-rays-per-batch", o.limits.max_rays_per_batch, "rays in one query batch")->capture_default_str();
  app.add_option("--max-scene-mib", o.max_scene_mib, "bytes of one upload, MiB")->capture_default_str();
  app.add_option("--max-triangles", o.limits.max_triangles, "triangles of one scene")->capture_default_str();
  app.add_option("--max-triangles-per-byte", o.limits.max_triangles_per_byte,
                 "triangles one scene may expand to per byte of its upload (instancing lets a few KiB name millions), at least 2^20; "
                 "0: only --max-triangles bounds it")
      ->capture_default_str();
  app.add_option("--max-node-instances", o.limits.max_node_instances,
                 "node instances one glTF scene may expand to (a node reached by k paths from the roots counts k times), "
                 "counted before anything is expanded")
      ->capture_default_str();
  app.add_option("--max-scenes", o.limits.max_scenes, "scenes stored")->capture_default_str();
  app.add_option("--memory-budget-mib", o.memory_mib,
                 "scenes, trees and ray sets held in memory, MiB; past it, the least recently used scenes that no call holds "
                 "are evicted, and reload from --data-dir on their next query")->capture_default_str();
  app.add_option("--max-texture-texels", o.limits.max_texture_texels,
                 "width x height of one alpha mask, checked from the image header before decoding")->capture_default_str();
  app.add_option("--ray-set-cap", o.limits.ray_set_cap, "representative rays kept per scene (reservoir)")->capture_default_str();
}

/// What queries that do not say get, traffic sampling and rebuilds.
void AddQueryFlags(CLI::App& app, ServerOptions& o) {
  app.add_option("--sample-traffic", o.service.learning.sample_traffic,
                 "fraction of query rays sampled into the ray set when a request does not say; also the most that a token "
                 "below the write role may sample (sampling writes the ray set, as SubmitRays does): its larger "
                 "sample_fraction is lowered to this, the query is answered all the same, and the answer's trailing "
                 "metadata 'srdh-sample-fraction-clamped' says so")
      ->check(CLI::Range(0.0, 1.0))->capture_default_str();
  app.add_option("--auto-rebuild", o.service.learning.rebuild.auto_rebuild,
                 "rebuild on its own once the ray set grew by max(--auto-rebuild-min-rays, 25%) (submitted rays count, sampled "
                 "ones as they enter the set), or the camera moved (--rebuild-drift)")->capture_default_str();
  app.add_option("--auto-rebuild-min-rays", o.service.learning.rebuild.auto_rebuild_min_rays, "see --auto-rebuild")->capture_default_str();
  app.add_option("--precision", o.precision,
                 "triangle test of queries that do not say: fast (Moller-Trumbore) or robust (watertight: no ray passes "
                 "between triangles sharing an edge; its price on each tree and SIMD path: docs/TRADES.md)")
      ->check(CLI::IsMember({"fast", "robust"}))->capture_default_str();
  app.add_option("--alpha", o.alpha,
                 "alpha-tested triangles in queries that do not say: exact (a hit counts where the mask lets it) or opaque "
                 "(solid: faster where foliage is, and wrong there; measured in docs/TRADES.md)")
      ->check(CLI::IsMember({"exact", "opaque"}))->capture_default_str();
  app.add_option("--stats", o.stats,
                 "what queries that do not say add to GetStats and /metrics: sampled (each batch's counts and latency, and "
                 "the observed steps of the rays --sample-traffic samples), exact (also every ray's wide node visits, on the "
                 "counted wide kernels) or off (no statistics work at all)")
      ->check(CLI::IsMember({"sampled", "exact", "off"}))->capture_default_str();
  app.add_option("--rebuild-drift", o.service.learning.rebuild.rebuild_drift,
                 "with --auto-rebuild: also rebuild when the step reduction of the SRDH tree over the SAH tree, measured on "
                 "sampled live rays (--sample-traffic), falls by this much (0.10: ten points) from the first window of "
                 "--drift-window-rays rays after a rebuild to the latest window; 0: never")
      ->check(CLI::Range(0.0, 1.0))->capture_default_str();
  app.add_option("--drift-window-rays", o.service.learning.rebuild.drift_window_rays, "see --rebuild-drift")
      ->check(CLI::PositiveNumber)->capture_default_str();
  app.add_option("--rebuild-workers", o.rebuild.workers, "rebuilds running at once")->capture_default_str();
  app.add_option("--srdh-rotate-passes", o.rebuild.rotate_passes,
                 "after each SRDH build, passes of tree rotations chosen by the exact steps of the ray set (0: none; "
                 "from 16x16 rays: 3-24% fewer steps on unseen rays, 10-30 ms on 100k-450k triangles)")
      ->check(CLI::Range(0, 16))->capture_default_str();
  app.add_option("--srdh-refine", o.rebuild.refine,
                 "after each SRDH build (and its rotations), every node's order chosen again by the exact steps of the ray set")
      ->capture_default_str();
  app.add_option("--wide-collapse", o.wide_collapse,
                 "how the SRDH tree's wide layout (what queries walk) is made from its binary tree, at a rebuild and when a "
                 "stored tree is loaded: rays (which nodes each wide node opens and its per-octant child orders chosen by the "
                 "exact wide cost of the ray set, at most 65,536 of its rays; never costlier on them than greedy: "
                 "docs/core.md) or greedy (by box area)")
      ->check(CLI::IsMember({"rays", "greedy"}))->capture_default_str();
  app.add_option("--srdh-silent", o.srdh_silent,
                 "how a rebuild makes the SRDH tree's subtrees that no ray of the set reaches: fresh (an SAH build over their "
                 "triangles) or restrict (the scene's SAH tree restricted to them: the SRDH build in about half the time, "
                 "1-4 points more wide nodes on unseen rays; tests/bench/RESULTS.md, \"The build's time\")")
      ->check(CLI::IsMember({"fresh", "restrict"}))->capture_default_str();
  app.add_option("--srdh-occluders", o.rebuild.occluders,
                 "beside the planes, the occluder split: where the triangles that stop most of the rays reaching a node pay "
                 "for a leaf of their own, that leaf is the node's first child and the rest its second; off: on unseen rays it "
                 "costs more leaf tests than it saves nodes (docs/design.md, \"The cost model\")")
      ->capture_default_str();
}

/// Shutdown, TLS and tokens, handler threads and streams, reflection.
void AddSecurityFlags(CLI::App& app, ServerOptions& o) {
  app.add_option("--drain-seconds", o.drain_seconds, "on SIGTERM, how long in-flight calls may finish")->capture_default_str();
  app.add_option("--tls-cert", o.tls_cert, "PEM certificate chain: serve gRPC over TLS (with --tls-key)")->check(CLI::ExistingFile);
  app.add_option("--tls-key", o.tls_key, "PEM private key of --tls-cert")->check(CLI::ExistingFile);
  app.add_option("--tls-client-ca", o.tls_client_ca, "PEM CA bundle: require and verify client certificates (mutual TLS)")
      ->check(CLI::ExistingFile);
  app.add_option("--auth-tokens", o.auth_tokens,
                 "token file: one 'TOKEN ROLE' a line (roles: query < write < admin; '#' comments); calls then need "
                 "'authorization: Bearer TOKEN' metadata")->check(CLI::ExistingFile);
  app.add_flag("--insecure-listen", o.insecure_listen,
               "allow a non-loopback --listen without TLS and tokens (anyone who can reach the port can upload and delete)");
  app.add_option("--max-threads", o.max_threads,
                 "gRPC handler threads (the synchronous server holds one per call in flight); calls beyond them are "
                 "answered RESOURCE_EXHAUSTED at once instead of queueing without bound")
      ->capture_default_str()->check(CLI::Range(4, 4096));
  app.add_option("--stream-idle-seconds", o.stream_idle_seconds,
                 "a stream (OccludedStream, IntersectStream, SubmitRays, UploadScene, WatchRebuild) that waits this long on "
                 "its client, for its next message or for it to take an answer, is ended DEADLINE_EXCEEDED, and its handler "
                 "thread goes back to the pool; time spent answering does not count, nor a WatchRebuild waiting for its job; "
                 "0: never")
      ->check(CLI::Range(0.0, 86400.0))->capture_default_str();
  app.add_option("--max-streams-per-client", o.max_streams_per_client,
                 "streams one client may hold open at once, so that one client cannot hold every --max-threads handler "
                 "thread: a client is a token with --auth-tokens, else a host (the peer address without its port: behind a "
                 "proxy that hides client addresses, every client is one); the next stream is refused RESOURCE_EXHAUSTED "
                 "naming this flag; unary calls are not counted; 0: a quarter of --max-threads (16 of the default 64)")
      ->check(CLI::Range(0, 4096))->capture_default_str();
  app.add_option("--reflection", o.reflection, "serve gRPC server reflection (grpcurl list/describe)")->capture_default_str();
  app.add_option("--shared-memory", o.service.shared_memory,
                 "let local clients (unix socket or loopback, write role) register sealed memfds of their own process "
                 "(RegisterRegion) and send batches through them instead of in messages (OccludedRequest.shm)")
      ->capture_default_str();
  app.add_option("--shm-max-regions", o.service.regions.max_regions, "shared-memory regions mapped at once, all clients together")
      ->capture_default_str()->check(CLI::Range(0, 4096));
  app.add_option("--shm-max-mib", o.shm_max_mib, "MiB of shared-memory regions mapped at once, all clients together (one region at most this)")
      ->capture_default_str()->check(CLI::Range(uint64_t{1}, uint64_t{1} << 20));
}

/// Fills `o` from the command line; an exit status when the process ends here (--help, a bad
/// flag).
std::optional<int> ParseFlags(int argc, char** argv, ServerOptions& o) {
  CLI::App app{
      "srdh-server: the srdh.v1 visibility service. Keeps each scene's SAH BVH, takes representative\n"
      "shadow rays, rebuilds SRDH trees in the background and answers occlusion and closest-hit\n"
      "queries over gRPC (with grpc.health.v1 and server reflection). Listens on loopback unless told.\n"
      "Example: srdh-server --data-dir /var/lib/srdh --metrics-listen 127.0.0.1:9464"};
  {
    char host[256] = {0};
    if (::gethostname(host, sizeof host - 1) == 0 && ValidReplicaName(host)) o.store.replica = host;
  }
  AddStoreFlags(app, o);
  AddHttpFlags(app, o);
  AddLimitFlags(app, o);
  AddQueryFlags(app, o);
  AddSecurityFlags(app, o);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  o.service.precision = o.precision == "robust" ? Precision::kRobust : Precision::kFast;
  o.service.alpha = o.alpha == "opaque" ? AlphaMode::kOpaque : AlphaMode::kExact;
  o.service.stats = o.stats == "exact" ? StatsMode::kExact : o.stats == "off" ? StatsMode::kOff : StatsMode::kSampled;
  o.limits.max_message_bytes = o.max_message_mib << 20;
  o.limits.max_scene_bytes = o.max_scene_mib << 20;
  o.limits.memory_budget_bytes = o.memory_mib << 20;
  o.service.threads = o.threads;
  o.service.max_threads = o.max_threads;
  o.service.stream_idle_seconds = o.stream_idle_seconds;
  o.service.max_streams_per_client = o.max_streams_per_client > 0 ? o.max_streams_per_client : std::max(1, o.max_threads / 4);
  o.rebuild.build_threads = o.threads;
  o.service.regions.max_bytes = o.shm_max_mib << 20;
  o.rebuild.wide_for_rays = o.store.wide_for_rays = o.wide_collapse == "rays";
  o.rebuild.restrict_silent = o.srdh_silent == "restrict";
  return std::nullopt;
}

/// The SIMD path, and the flags that do not fit together or would expose the server; 0 when
/// it may start, else the exit status (the reason printed).
int CheckOptions(const ServerOptions& o) {
  if (absl::Status s = ForceSimdPath(o.simd); !s.ok()) {
    std::fprintf(stderr, "srdh-server: --simd: %s\n", std::string(s.message()).c_str());
    return 2;
  }
  std::fprintf(stderr, "srdh-server: traversal %s, wide layout %s\n", SimdSummary().c_str(), std::string(LayoutName(DefaultWideLayout())).c_str());
  if (o.tls_cert.empty() != o.tls_key.empty()) {
    std::fprintf(stderr, "srdh-server: --tls-cert and --tls-key go together\n");
    return 2;
  }
  if (!o.tls_client_ca.empty() && o.tls_cert.empty()) {
    std::fprintf(stderr, "srdh-server: --tls-client-ca needs --tls-cert and --tls-key\n");
    return 2;
  }
  bool secured = !o.tls_cert.empty() && !o.auth_tokens.empty();
  if (!o.metrics_listen.empty() && !IsLoopbackListen(o.metrics_listen) && !secured && !o.insecure_listen) {
    std::fprintf(stderr,
                 "srdh-server: refusing to serve the dashboard and metrics on %s without TLS and tokens: anyone who reaches it\n"
                 "could read every scene's statistics. Give --tls-cert, --tls-key and --auth-tokens, or --insecure-listen.\n",
                 o.metrics_listen.c_str());
    return 2;
  }
  if (absl::StatusOr<mode_t> m = ParseSocketMode(o.unix_socket_mode); !m.ok()) {
    std::fprintf(stderr, "srdh-server: %s\n", std::string(m.status().message()).c_str());
    return 2;
  }
  if (std::string path = UnixSocketPath(o.listen); absl::StartsWith(o.listen, "unix:")) {
    if (absl::Status s = PrepareUnixSocket(path); !s.ok()) {
      std::fprintf(stderr, "srdh-server: %s\n", std::string(s.message()).c_str());
      return 2;
    }
  }
  if (!IsLoopbackListen(o.listen) && !secured && !o.insecure_listen) {
    std::fprintf(stderr,
                 "srdh-server: refusing to listen on %s without TLS and tokens: anyone who reaches it could upload, read\n"
                 "answers and delete. Give --tls-cert, --tls-key and --auth-tokens, or --insecure-listen to accept that.\n",
                 o.listen.c_str());
    return 2;
  }
  return 0;
}

/// The token table of --auth-tokens (none: every call allowed); nullopt when it does not load.
std::optional<Authorizer> LoadTokens(const ServerOptions& o) {
  if (o.auth_tokens.empty()) return Authorizer();
  absl::StatusOr<TokenTable> tokens = TokenTable::Load(o.auth_tokens);
  if (!tokens.ok()) {
    std::fprintf(stderr, "srdh-server: --auth-tokens: %s\n", std::string(tokens.status().message()).c_str());
    return std::nullopt;
  }
  std::fprintf(stderr, "srdh-server: %zu tokens loaded; calls need a bearer token\n", tokens->size());
  return Authorizer(std::move(*tokens));
}

std::shared_ptr<grpc::ServerCredentials> Credentials(const ServerOptions& o) {
  if (o.tls_cert.empty()) return grpc::InsecureServerCredentials();
  auto read = [](const std::string& path) {
    std::ifstream in(path);
    return std::string(std::istreambuf_iterator<char>(in), {});
  };
  grpc::SslServerCredentialsOptions ssl(o.tls_client_ca.empty() ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                                                                : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
  ssl.pem_key_cert_pairs.push_back({read(o.tls_key), read(o.tls_cert)});
  if (!o.tls_client_ca.empty()) ssl.pem_root_certs = read(o.tls_client_ca);
  return grpc::SslServerCredentials(ssl);
}

/// Blocks SIGTERM and SIGINT in every thread started from here on: a waiting thread takes
/// them (sigwait), never a handler mid-call.
sigset_t BlockStopSignals() {
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  return signals;
}

/// The gRPC server on --listen, started; null (the reason printed) when it cannot listen.
std::unique_ptr<grpc::Server> StartGrpc(const ServerOptions& o, SrdhService& service, int* port) {
  // Link grpc.health.v1's descriptor in, so that reflection can describe the built-in
  // health service (Debian's gRPC links it without one).
  (void)grpc::health::v1::HealthCheckRequest::descriptor();
  grpc::EnableDefaultHealthCheckService(true);
  if (o.reflection) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  builder.AddListeningPort(o.listen, Credentials(o), port);
  builder.SetMaxReceiveMessageSize(static_cast<int>(std::min<uint64_t>(o.limits.max_message_bytes, INT32_MAX)));
  builder.SetMaxSendMessageSize(static_cast<int>(std::min<uint64_t>(o.limits.max_message_bytes, INT32_MAX)));
  grpc::ResourceQuota quota("srdh-server");
  quota.SetMaxThreads(o.max_threads);
  builder.SetResourceQuota(quota);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || *port == 0) {
    std::fprintf(stderr, "srdh-server: cannot listen on %s\n", o.listen.c_str());
    return nullptr;
  }
  return server;
}

void WritePortFile(const std::string& file, int port) {
  std::string tmp = file + ".tmp";
  std::ofstream(tmp) << port << "\n";
  std::rename(tmp.c_str(), file.c_str());
}

/// Where it listens, said once it does, and the port files (--port-file last: a script waiting
/// on it finds both).
void Announce(const ServerOptions& o, int port, const HttpEndpoint* http) {
  std::string where = absl::StartsWith(o.listen, "unix:") ? o.listen : absl::StrCat(o.listen.substr(0, o.listen.rfind(':')), ":", port);
  std::fprintf(stderr, "srdh-server: listening on %s (%s%s, %s)%s\n", where.c_str(), o.tls_cert.empty() ? "plaintext" : "TLS",
               o.tls_client_ca.empty() ? "" : " with client certificates", o.auth_tokens.empty() ? "no tokens" : "bearer tokens",
               !http ? ""
                     : absl::StrCat(", dashboard and metrics on ", o.tls_cert.empty() ? "http" : "https", "://",
                                    o.metrics_listen.substr(0, o.metrics_listen.rfind(':')), ":", http->port(), "/").c_str());
  if (!IsLoopbackListen(o.listen) && (o.tls_cert.empty() || o.auth_tokens.empty()))
    std::fprintf(stderr, "srdh-server: WARNING: %s is reachable from other machines without TLS and tokens (--insecure-listen)\n",
                 o.listen.c_str());
  if (!o.http_port_file.empty() && http) WritePortFile(o.http_port_file, http->port());
  if (!o.port_file.empty()) WritePortFile(o.port_file, port);
}

/// Stops taking calls and lets those in flight finish for --drain-seconds. At the drain's end,
/// every load still running stops (a call's sees its cancellation too, a poll's does not):
/// Shutdown then returns without waiting for them.
void Drain(const ServerOptions& o, grpc::Server& server, SceneStore& store) {
  server.GetHealthCheckService()->SetServingStatus(false);
  std::mutex drain_mu;
  std::condition_variable drained;
  bool drain_over = false;
  auto budget = std::chrono::milliseconds(static_cast<int64_t>(o.drain_seconds * 1000));
  std::thread canceller([&] {
    std::unique_lock<std::mutex> lock(drain_mu);
    drained.wait_for(lock, budget, [&] { return drain_over; });
    store.CancelLoads();
  });
  server.Shutdown(std::chrono::system_clock::now() + budget);
  {
    std::lock_guard<std::mutex> lock(drain_mu);
    drain_over = true;
  }
  drained.notify_all();
  canceller.join();
}

/// The process's own settings for serving: malloc arenas, the umask, and paths kept out of
/// the messages clients see.
void SetUpProcess(const ServerOptions& o) {
  // Two malloc arenas per core (at least two), whatever --max-threads is: the memory that
  // idle arenas hold grows with the cores, not with the handler threads, which glibc's default
  // (up to eight arenas per core) would give one arena each.
  ::mallopt(M_ARENA_MAX, static_cast<int>(std::max(2u, 2 * std::thread::hardware_concurrency())));
  // The data directory is the server's alone: files 0600, directories 0700.
  ::umask(0077);
  HidePathsInMessages(o.data_dir);
}

/// A scene's SRDH tree is stored with its version at each rebuild and loaded at start; a
/// scene whose ray set survived but whose tree did not gets it rebuilt in the background,
/// and answers from the SAH tree until then.
void RebuildMissingTrees(const ServerOptions& o, SceneStore& store, RebuildManager& rebuilds) {
  if (o.service.learning.rebuild.auto_rebuild)
    for (const auto& e : store.List())
      if (e->RaySetSize() >= o.rebuild.min_rays && !e->Snapshot()->srdh) rebuilds.Start(e).IgnoreError();
}

/// A unix socket (--listen unix:PATH) is bound under the umask (0700 at most), then given its
/// mode here: its inode, 0 for a TCP listener, nothing (after saying why) when that failed.
std::optional<ino_t> SecureListenSocket(const ServerOptions& o, const std::string& socket_path) {
  if (!absl::StartsWith(o.listen, "unix:")) return ino_t{0};
  absl::StatusOr<ino_t> ino = SecureUnixSocket(socket_path, *ParseSocketMode(o.unix_socket_mode));
  if (!ino.ok()) {
    std::fprintf(stderr, "srdh-server: %s\n", std::string(ino.status().message()).c_str());
    return std::nullopt;
  }
  return *ino;
}

/// The dashboard and metrics endpoint on --metrics-listen: null when that is not set, an
/// error (said here) when it cannot start.
absl::StatusOr<std::unique_ptr<HttpEndpoint>> StartHttp(const ServerOptions& o, const StatsReporter& stats, const Authorizer& auth) {
  if (o.metrics_listen.empty()) return std::unique_ptr<HttpEndpoint>();
  absl::StatusOr<std::unique_ptr<HttpEndpoint>> h = HttpEndpoint::Start(o.metrics_listen, stats, auth,
                                                                         {.cert_file = o.tls_cert, .key_file = o.tls_key}, o.http);
  if (!h.ok()) std::fprintf(stderr, "srdh-server: %s\n", std::string(h.status().message()).c_str());
  return h;
}

/// After the drain: the unix socket removed (when it is still ours), polls and rebuilds
/// stopped, and every scene's ray set saved (a failure said, not fatal).
void StopAfterDrain(const std::string& socket_path, ino_t socket_inode, StorePoller* poller, RebuildManager& rebuilds,
                    SceneStore& store) {
  if (!socket_path.empty()) RemoveUnixSocket(socket_path, socket_inode);
  if (poller) poller->Stop();
  rebuilds.Stop();
  for (const auto& e : store.List())
    if (absl::Status s = e->PersistRaySet(); !s.ok())
      std::fprintf(stderr, "srdh-server: scene %s: ray set not saved: %s\n", e->id().c_str(), std::string(s.message()).c_str());
}

/// Runs the server until SIGTERM or SIGINT; the process's exit status.
int Serve(const ServerOptions& o) {
  if (int rc = CheckOptions(o); rc != 0) return rc;
  std::optional<Authorizer> authorizer = LoadTokens(o);
  if (!authorizer) return 2;
  sigset_t signals = BlockStopSignals();
  SetUpProcess(o);
  auto t0 = std::chrono::steady_clock::now();
  if (!ValidReplicaName(o.store.replica)) {
    std::fprintf(stderr, "srdh-server: --replica-name '%s': use 1-64 of A-Z a-z 0-9 . _ - (not starting with '.')\n", o.store.replica.c_str());
    return 2;
  }
  SceneStore store(o.data_dir, o.limits, o.store);
  absl::StatusOr<size_t> loaded = store.Open();
  if (!loaded.ok()) {
    std::fprintf(stderr, "srdh-server: %s\n", std::string(loaded.status().message()).c_str());
    return 1;
  }
  std::fprintf(stderr, "srdh-server: replica %s: %zu of %zu stored scenes loaded from %s in %.0f ms\n", store.replica().c_str(), *loaded,
               store.Stored(), o.data_dir.c_str(), MsSince(t0));
  RebuildManager rebuilds(store, o.rebuild);
  std::unique_ptr<StorePoller> poller;
  if (o.poll_seconds > 0) poller = std::make_unique<StorePoller>(store, rebuilds, o.poll_seconds);
  // The one report that GetStats, /api/stats, /metrics and the dashboard read: the store and
  // the rebuild jobs hand it their part, the service its calls, streams and regions.
  StatsReporter stats;
  AddStoreStats(stats, store, rebuilds);
  SrdhService service(store, rebuilds, stats, o.service, std::move(*authorizer));
  RebuildMissingTrees(o, store, rebuilds);

  int port = 0;
  std::unique_ptr<grpc::Server> server = StartGrpc(o, service, &port);
  if (!server) return 1;
  const std::string socket_path = UnixSocketPath(o.listen);
  std::optional<ino_t> socket_inode = SecureListenSocket(o, socket_path);
  if (!socket_inode) {
    server->Shutdown();
    return 1;
  }
  absl::StatusOr<std::unique_ptr<HttpEndpoint>> http = StartHttp(o, stats, service.auth());
  if (!http.ok()) return 1;
  Announce(o, port, http->get());
  // SERVING until the drain: a server whose handler threads are all held still is this
  // replica's to answer (a NOT_SERVING there would let one client take every replica out of
  // its load balancer); /metrics shows it (srdh_calls_in_flight against srdh_handler_threads,
  // srdh_streams_refused_total), and --max-streams-per-client and --stream-idle-seconds bound it.
  server->GetHealthCheckService()->SetServingStatus(true);

  int sig = 0;
  sigwait(&signals, &sig);
  std::fprintf(stderr, "srdh-server: %s: draining (up to %.0f s)\n", sig == SIGTERM ? "SIGTERM" : "SIGINT", o.drain_seconds);
  service.EndRegions();  // their streams end now, not at the drain's end
  Drain(o, *server, store);
  StopAfterDrain(socket_path, *socket_inode, poller.get(), rebuilds, store);
  std::fprintf(stderr, "srdh-server: stopped\n");
  return 0;
}

}  // namespace
}  // namespace srdh::service

int main(int argc, char** argv) {
  srdh::service::ServerOptions options;
  if (std::optional<int> rc = srdh::service::ParseFlags(argc, argv, options)) return *rc;
  return srdh::service::Serve(options);
}
