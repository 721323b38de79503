// srdh-bench-local-transports: one Occluded batch (4096 and 65,536 view shadow rays) carried
// five ways, TCP loopback bytes, unix-socket bytes, shared memory named by a call over the unix
// socket and over TCP, and shared memory rung on a doorbell (no call per batch), against the server's own tracing rate on the same batches (GetStats: rays over the
// time spent answering, taken before and after each run). Per batch: client serialization,
// the server's unpack / trace / pack (OccludedRequest.want_timing) and the rest of the round
// trip (transport and queueing). Two servers on the same tree: one on a unix socket, one on
// 127.0.0.1 (--listen takes one address). Results: tests/bench/results/local_transports.md.
#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <map>
#include <memory>

#include "bench_util.h"
#include "client/client.h"
#include "client/shm.h"
#include "core/bvh/sah_builder.h"
#include "core/scene/loaders.h"
#include "core/workload/shadow_rays.h"
#include "fixtures/server_process.h"

namespace {

using namespace srdh;
using Clock = std::chrono::steady_clock;
namespace fs = std::filesystem;
using bench::Median;

double Ms(Clock::time_point a, Clock::time_point b) { return std::chrono::duration<double, std::milli>(b - a).count(); }

struct Figures {
  double batch_ms, rtt_ms, serialize_ms, unpack_ms, trace_ms, pack_ms, rest_ms, server_mrays;
};

/// Rays and busy seconds of every tree in the server's statistics.
std::pair<double, double> Busy(client::Client& c) {
  auto s = c.Stats();
  double rays = 0, busy = 0;
  if (s.ok())
    for (const auto& sc : s->scenes())
      for (const auto& t : sc.trees()) rays += t.rays(), busy += t.busy_seconds();
  return {rays, busy};
}

enum class Way { kBytes, kShmCall, kDoorbell };

/// `reps` batches of `rays` one way, after two warm-ups; medians. The doorbell's batches carry
/// no server timing (it does not fit the control block): its server time per batch is the
/// batch over the server's own rate, and transport+queue the round trip less that.
Figures Run(client::Client& c, const std::string& id, const std::string& rays, Way way, int reps) {
  size_t n = rays.size() / 32;
  const uint64_t at = client::SharedRegion::kBatchOffset;
  std::unique_ptr<client::SharedRegion> region;
  if (way != Way::kBytes) {
    auto r = client::SharedRegion::Create(c.stub(), {}, at + client::SharedRegion::BatchBytes(n));
    if (!r.ok()) {
      std::fprintf(stderr, "RegisterRegion: %s\n", std::string(r.status().message()).c_str());
      std::exit(1);
    }
    region = std::move(*r);
  }
  if (way == Way::kDoorbell) {
    v1::OccludedRequest bound;
    bound.set_scene_id(id);
    if (absl::Status s = region->Bind(bound); !s.ok()) {
      std::fprintf(stderr, "DoorbellBind: %s\n", std::string(s.message()).c_str());
      std::exit(1);
    }
  }
  std::vector<double> whole, rtt, ser, unpack, trace, pack, rest;
  auto before = Busy(c);
  for (int i = -2; i < reps; ++i) {
    auto t0 = Clock::now();
    v1::OccludedRequest req;
    req.set_scene_id(id);
    req.set_want_timing(true);
    if (region) region->Fill(at, rays.data(), n, &req);
    else req.set_rays(rays);
    auto built = Clock::now();
    std::string wire = way == Way::kDoorbell ? "" : req.SerializeAsString();  // what the call does again below: its cost, measured apart
    auto t1 = Clock::now();
    v1::OccludedResponse resp;
    if (way == Way::kDoorbell) {
      absl::StatusOr<v1::OccludedResponse> r = region->Ring(at, n, 0, 60);
      if (!r.ok()) {
        std::fprintf(stderr, "doorbell: %s\n", std::string(r.status().message()).c_str());
        std::exit(1);
      }
      resp = std::move(*r);
    } else {
      grpc::ClientContext ctx;
      grpc::Status s = c.stub().Occluded(&ctx, req, &resp);
      if (!s.ok()) {
        std::fprintf(stderr, "Occluded: %s\n", s.error_message().c_str());
        std::exit(1);
      }
    }
    auto t2 = Clock::now();
    const char* bits = region ? region->Answers(at, n) : resp.occluded().data();
    volatile uint8_t sink = static_cast<uint8_t>(bits[0]);  // the answers read where they are
    (void)sink;
    if (i < 0) continue;
    whole.push_back(Ms(t0, built) + Ms(t1, t2));  // the batch as a client sends it: built, then the call
    rtt.push_back(Ms(t1, t2));
    ser.push_back(Ms(t0, t1));
    unpack.push_back(resp.timing().unpack_ms());
    trace.push_back(resp.timing().trace_ms());
    pack.push_back(resp.timing().pack_ms());
    rest.push_back(Ms(t1, t2) - resp.timing().handler_ms());
  }
  auto after = Busy(c);
  double server = (after.second - before.second) > 0 ? (after.first - before.first) / (after.second - before.second) / 1e6 : 0;
  Figures f{Median(whole), Median(rtt), Median(ser), Median(unpack), Median(trace), Median(pack), Median(rest), server};
  if (way == Way::kDoorbell && server > 0) f.rest_ms = f.rtt_ms - n / server / 1e3;
  return f;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-bench-local-transports: one batch over TCP bytes, unix-socket bytes and shared memory, against the server's own rate"};
  std::string scene_dir, server_bin = "build/server/srdh-server", work = "/tmp/srdh-bench-local";
  int res = 384, reps = 9;
  app.add_option("--scene", scene_dir, "scene directory with view.json")->required();
  app.add_option("--server-bin", server_bin, "srdh-server binary")->capture_default_str();
  app.add_option("--work", work, "scratch directory (removed first): data, socket")->capture_default_str();
  app.add_option("--res", res, "view resolution of the shadow rays (at least 65,536 are needed)")->capture_default_str();
  app.add_option("--reps", reps, "batches per figure (medians)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  Scene scene = *LoadScene(scene_dir);
  Bvh bvh = *BuildSahBvh(scene);
  ShadowRaySet set = *GenerateShadowRays(scene, bvh, *LoadView(scene_dir + "/view.json"), {.resolution = res});
  if (set.rays.size() < 65536) return std::fprintf(stderr, "only %zu shadow rays at --res %d\n", set.rays.size(), res), 1;
  fs::remove_all(work);
  fs::create_directories(work);
  std::vector<std::string> flags = {"--auto-rebuild", "false", "--max-rays-per-batch", "1048576"};
  auto with = [&](std::vector<std::string> extra) {
    extra.insert(extra.end(), flags.begin(), flags.end());
    return extra;
  };
  srdh::testing::ServerProcess unix_server(work + "/data-unix", with({"--listen", "unix:" + work + "/srdh.sock"}), work + "/unix", server_bin);
  srdh::testing::ServerProcess tcp_server(work + "/data-tcp", flags, work + "/tcp", server_bin);
  if (!unix_server.ok() || !tcp_server.ok()) return 1;
  client::Client uc(unix_server.Address()), tc(tcp_server.Address());
  auto ui = uc.Upload(scene_dir);
  auto ti = tc.Upload(scene_dir);
  if (!ui.ok() || !ti.ok()) return std::fprintf(stderr, "upload failed\n"), 1;

  std::printf("| batch | transport | Mrays/s | server's own Mrays/s | ratio | round trip ms | serialize ms | unpack ms | trace ms | pack ms | transport+queue ms |\n");
  std::printf("|---|---|---|---|---|---|---|---|---|---|---|\n");
  for (size_t n : {size_t{4096}, size_t{65536}}) {
    std::string rays(reinterpret_cast<const char*>(set.rays.data()), n * sizeof(Ray));
    struct Mode {
      const char* name;
      client::Client* c;
      const std::string* id;
      Way way;
    } modes[] = {{"TCP bytes", &tc, &ti->scene_id(), Way::kBytes},
                 {"unix bytes", &uc, &ui->scene_id(), Way::kBytes},
                 {"shm call (unix)", &uc, &ui->scene_id(), Way::kShmCall},
                 {"shm call (TCP loopback)", &tc, &ti->scene_id(), Way::kShmCall},
                 {"shm doorbell", &uc, &ui->scene_id(), Way::kDoorbell}};
    for (const Mode& m : modes) {
      Figures f = Run(*m.c, *m.id, rays, m.way, reps);
      double mrays = n / f.batch_ms / 1e3;
      if (m.way == Way::kDoorbell)  // no per-stage server timing on the doorbell
        std::printf("| %zu | %s | %.2f | %.2f | %.2f | %.3f | %.3f | - | - | - | %.3f |\n", n, m.name, mrays, f.server_mrays,
                    f.server_mrays > 0 ? mrays / f.server_mrays : 0, f.rtt_ms, f.serialize_ms, f.rest_ms);
      else
        std::printf("| %zu | %s | %.2f | %.2f | %.2f | %.3f | %.3f | %.3f | %.3f | %.3f | %.3f |\n", n, m.name, mrays, f.server_mrays,
                    f.server_mrays > 0 ? mrays / f.server_mrays : 0, f.rtt_ms, f.serialize_ms, f.unpack_ms, f.trace_ms, f.pack_ms, f.rest_ms);
    }
  }
  return 0;
}
