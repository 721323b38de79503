// Roles and streams against a real srdh-server on loopback: a query-role token samples no more
// than --sample-traffic into a ray set; one client holds at most --max-streams-per-client
// streams, and a stream idle past --stream-idle-seconds is ended and its handler thread freed;
// /metrics says so. And tree versions only go up when a stored tree file is damaged.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <arpa/inet.h>
#include <sys/socket.h>

#include <chrono>
#include <cstring>
#include <filesystem>
#include <limits>
#include <thread>

#include "client/client.h"
#include "core/util/sha256.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "ref_fixture.h"
#include "fixtures/server_process.h"
#include "test_env.h"
#include "tree_file_bytes.h"

namespace srdh {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;
using Clock = std::chrono::steady_clock;

constexpr const char* kQueryToken = "query-token-0123456789";
constexpr const char* kOtherQueryToken = "other-query-token-0123456789";
constexpr const char* kWriteToken = "write-token-0123456789";
constexpr const char* kClampKey = "srdh-sample-fraction-clamped";

std::string WriteTokens(const TempDir& dir) {
  std::string path = dir / "tokens";
  srdh::testing::WriteText(path, std::string(kQueryToken) + " query\n" + kOtherQueryToken + " query\n" + kWriteToken + " write\n");
  return path;
}

std::unique_ptr<client::Client> Connect(const std::string& address, const std::string& token = "") {
  auto c = client::Client::Connect(address, {.token = token});
  EXPECT_TRUE(c.ok()) << c.status();
  return std::move(*c);
}

/// The flags of a server whose /metrics port is written into `dir`.
std::vector<std::string> WithMetrics(const TempDir& dir, std::vector<std::string> flags) {
  flags.insert(flags.end(), {"--metrics-listen", "127.0.0.1:0", "--http-port-file", dir / "http.port"});
  return flags;
}

/// A /metrics figure without labels (-1 when absent).
double Metric(const TempDir& dir, const std::string& name, const std::string& token = "") {
  int port = std::stoi(srdh::testing::ReadText(dir / "http.port"));
  int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(port);
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  EXPECT_EQ(connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  std::string get = "GET /metrics HTTP/1.0\r\nHost: 127.0.0.1\r\n" + (token.empty() ? "" : "Authorization: Bearer " + token + "\r\n") + "\r\n";
  EXPECT_EQ(send(fd, get.data(), get.size(), MSG_NOSIGNAL), static_cast<ssize_t>(get.size()));  // a dead server fails the test, not kills it
  std::string body;
  char buf[4096];
  for (ssize_t n; (n = read(fd, buf, sizeof buf)) > 0;) body.append(buf, n);
  close(fd);
  size_t at = body.find("\n" + name + " ");
  if (at == std::string::npos) {
    ADD_FAILURE() << name << " not in /metrics:\n" << body.substr(0, 2000);
    return -1;
  }
  return std::strtod(body.c_str() + at + name.size() + 2, nullptr);
}

v1::OccludedRequest Request(const std::string& scene, const std::string& rays, float sample_fraction = 0) {
  v1::OccludedRequest req;
  req.set_scene_id(scene);
  req.set_rays(rays);
  req.set_tree(v1::TREE_SAH);
  req.set_sample_fraction(sample_fraction);
  return req;
}

std::string Trailer(const grpc::ClientContext& ctx, const std::string& key) {
  const auto& md = ctx.GetServerTrailingMetadata();
  auto it = md.find(key);
  return it == md.end() ? "" : std::string(it->second.data(), it->second.size());
}

/// An OccludedStream held open.
struct HeldStream {
  std::unique_ptr<grpc::ClientContext> ctx;
  std::unique_ptr<grpc::ClientReaderWriter<v1::OccludedRequest, v1::OccludedResponse>> stream;
  /// One batch, answered.
  bool Ask(const v1::OccludedRequest& req) {
    v1::OccludedResponse resp;
    return stream->Write(req) && stream->Read(&resp);
  }
};

HeldStream Open(client::Client& c) {
  HeldStream h;
  h.ctx = std::make_unique<grpc::ClientContext>();
  h.ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
  h.stream = c.stub().OccludedStream(h.ctx.get());
  return h;
}

/// Waits for `pred` up to `seconds`.
template <class F>
bool Eventually(double seconds, F pred) {
  auto end = Clock::now() + std::chrono::duration<double>(seconds);
  while (Clock::now() < end) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  return pred();
}

TEST(RolesStreamsTest, AQueryRoleTokenSamplesNoMoreThanSampleTraffic) {
  TempDir dir;
  ServerProcess server(dir / "data", WithMetrics(dir, {"--auth-tokens", WriteTokens(dir), "--sample-traffic", "0.01"}));
  auto write = Connect(server.Address(), kWriteToken);
  auto query = Connect(server.Address(), kQueryToken);
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture("room");
  std::string rays = f.RayBytes();
  const uint64_t n = rays.size() / 32;
  ASSERT_GE(n, 4000u);
  auto info = write->Upload(f.dir);
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  ASSERT_TRUE(write->SubmitRays(id, rays.substr(0, 2 * 32)).ok());
  EXPECT_EQ(query->SubmitRays(id, rays).status().code(), absl::StatusCode::kPermissionDenied);

  // sample_fraction 1 from the query role: answered, sampled at --sample-traffic, said so.
  {
    grpc::ClientContext ctx;
    v1::OccludedResponse resp;
    grpc::Status s = query->stub().Occluded(&ctx, Request(id, rays, 1), &resp);
    ASSERT_TRUE(s.ok()) << s.error_message();
    EXPECT_EQ(resp.ray_count(), n);
    EXPECT_THAT(Trailer(ctx, kClampKey), HasSubstr("asked 1, applied 0.01 (--sample-traffic)"));
    EXPECT_THAT(Trailer(ctx, kClampKey), HasSubstr("needs the write role"));
  }
  // The same on a stream: every batch lowered, said once at its end.
  {
    HeldStream h = Open(*query);
    EXPECT_TRUE(h.Ask(Request(id, rays, 1)));
    EXPECT_TRUE(h.Ask(Request(id, rays, 0.5f)));
    h.stream->WritesDone();
    ASSERT_TRUE(h.stream->Finish().ok());
    EXPECT_THAT(Trailer(*h.ctx, kClampKey), HasSubstr("asked 1, applied 0.01"));
  }
  // A fraction at or below the server's is the caller's to choose.
  {
    grpc::ClientContext ctx;
    v1::OccludedResponse resp;
    ASSERT_TRUE(query->stub().Occluded(&ctx, Request(id, rays, 0.005f), &resp).ok());
    EXPECT_EQ(Trailer(ctx, kClampKey), "");
  }
  auto stats = query->Stats(id);
  ASSERT_TRUE(stats.ok()) << stats.status();
  const v1::SceneStats& s = stats->scenes(0);
  // 4 batches of ~4096 rays at p <= 0.01: about 150 rays; the unclamped run took all 4096 each.
  EXPECT_LT(s.ray_set_size(), 2 + 4 * n / 20) << "a query-role token grew the ray set past --sample-traffic";
  EXPECT_GT(s.ray_set_size(), 2u) << "--sample-traffic still applies to it";
  EXPECT_EQ(s.version(), 1u);
  EXPECT_FALSE(s.has_rebuild()) << "a query-role token started a rebuild";
  EXPECT_EQ(Metric(dir, "srdh_sample_fraction_clamped_total", kQueryToken), 3);

  // The write role samples what it asks for, and that starts an auto-rebuild.
  const uint64_t before = s.ray_set_size();
  {
    grpc::ClientContext ctx;
    v1::OccludedResponse resp;
    ASSERT_TRUE(write->stub().Occluded(&ctx, Request(id, rays, 1), &resp).ok());
    EXPECT_EQ(Trailer(ctx, kClampKey), "");
  }
  stats = write->Stats(id);
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->scenes(0).ray_set_size(), before + n);
  EXPECT_TRUE(Eventually(60, [&] {
    auto g = write->GetScene(id);
    return g.ok() && g->version() == 2;
  })) << "the write role's sampled rays started no rebuild; log:\n" << server.Log();
  EXPECT_EQ(Metric(dir, "srdh_sample_fraction_clamped_total", kQueryToken), 3);
}

TEST(RolesStreamsTest, OneClientHoldsAtMostItsStreamsAndIdleStreamsEnd) {
  TempDir dir;
  ServerProcess server(dir / "data", WithMetrics(dir, {"--auth-tokens", WriteTokens(dir), "--max-threads", "16", "--max-streams-per-client", "3",
                                                       "--stream-idle-seconds", "2", "--sample-traffic", "0"}));  // ray sets counted exactly
  auto write = Connect(server.Address(), kWriteToken);
  auto query = Connect(server.Address(), kQueryToken);
  auto other = Connect(server.Address(), kOtherQueryToken);
  auto info = write->Upload(srdh::testing::BundledScenes() + "/room");
  ASSERT_TRUE(info.ok()) << info.status();
  std::string rays = srdh::testing::LoadRefFixture("room").RayBytes().substr(0, 64 * 32);
  v1::OccludedRequest req = Request(info->scene_id(), rays);

  std::vector<HeldStream> held;
  for (int i = 0; i < 3; ++i) {
    held.push_back(Open(*query));
    ASSERT_TRUE(held.back().Ask(req)) << "stream " << i << ": " << held.back().stream->Finish().error_message();
  }
  auto answered_at = Clock::now();
  {
    HeldStream extra = Open(*query);
    EXPECT_FALSE(extra.Ask(req));
    grpc::Status s = extra.stream->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
    EXPECT_THAT(s.error_message(), HasSubstr("--max-streams-per-client 3"));
    EXPECT_THAT(s.error_message(), HasSubstr("holds 3 streams"));
    EXPECT_THAT(s.error_message(), ::testing::Not(HasSubstr(kQueryToken))) << "a token is never echoed";
  }
  // Another token is served meanwhile, on a stream and unary; the bound counts streams only.
  {
    HeldStream h = Open(*other);
    EXPECT_TRUE(h.Ask(req));
    EXPECT_EQ(Metric(dir, "srdh_streams_open", kQueryToken), 4);
    h.stream->WritesDone();
    EXPECT_TRUE(h.stream->Finish().ok());
  }
  EXPECT_TRUE(other->Occluded(info->scene_id(), rays).ok());
  EXPECT_TRUE(query->Occluded(info->scene_id(), rays).ok());
  EXPECT_EQ(Metric(dir, "srdh_streams_refused_total", kQueryToken), 1);
  EXPECT_EQ(Metric(dir, "srdh_handler_threads", kQueryToken), 16);
  EXPECT_GE(Metric(dir, "srdh_calls_in_flight", kQueryToken), 3);

  // Idle: each held stream is ended about 2 s after its last answer, saying why.
  for (HeldStream& h : held) {
    v1::OccludedResponse resp;
    EXPECT_FALSE(h.stream->Read(&resp));
    grpc::Status s = h.stream->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED) << s.error_message();
    EXPECT_THAT(s.error_message(), HasSubstr("--stream-idle-seconds 2"));
    EXPECT_THAT(s.error_message(), HasSubstr("no message from the client"));
  }
  double waited = std::chrono::duration<double>(Clock::now() - answered_at).count();
  EXPECT_GT(waited, 1.5);
  EXPECT_LT(waited, 8);
  EXPECT_EQ(Metric(dir, "srdh_streams_idle_ended_total", kQueryToken), 3);
  // Their places are free again.
  HeldStream again = Open(*query);
  EXPECT_TRUE(again.Ask(req));
  again.stream->WritesDone();
  EXPECT_TRUE(again.stream->Finish().ok());
  EXPECT_TRUE(Eventually(5, [&] { return Metric(dir, "srdh_streams_open", kQueryToken) == 0; }));

  // A client stream that sends nothing is ended too, and applies nothing.
  {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
    v1::SubmitRaysResponse resp;
    auto w = write->stub().SubmitRays(&ctx, &resp);
    v1::SubmitRaysRequest r;
    r.set_scene_id(info->scene_id());
    r.set_rays(rays);
    ASSERT_TRUE(w->Write(r));
    auto t0 = Clock::now();
    grpc::Status s = w->Finish();  // without WritesDone: the server waits for more
    EXPECT_EQ(s.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED) << s.error_message();
    EXPECT_THAT(s.error_message(), HasSubstr("SubmitRays: idle"));
    EXPECT_LT(Clock::now() - t0, std::chrono::seconds(8));
    auto g = write->Stats(info->scene_id());
    ASSERT_TRUE(g.ok());
    EXPECT_EQ(g->scenes(0).ray_set_size(), 0u) << "an ended SubmitRays applied its rays";
  }
}

TEST(RolesStreamsTest, IdleStreamsHoldingEveryThreadAreEndedAndTheServerServesAgain) {
  TempDir dir;
  // No tokens: a client is a host, and here the thread pool binds before the per-client bound.
  ServerProcess server(dir / "data", WithMetrics(dir, {"--max-threads", "4", "--max-streams-per-client", "64", "--stream-idle-seconds", "2"}));
  client::Client c(server.Address());
  auto info = c.Upload(srdh::testing::BundledScenes() + "/room");
  ASSERT_TRUE(info.ok()) << info.status();
  v1::OccludedRequest req = Request(info->scene_id(), srdh::testing::LoadRefFixture("room").RayBytes().substr(0, 32));
  std::vector<HeldStream> held;
  int exhausted = 0;
  for (int i = 0; i < 12; ++i) {
    HeldStream h = Open(c);
    if (h.Ask(req)) {
      held.push_back(std::move(h));
    } else {
      grpc::Status s = h.stream->Finish();
      EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
      ++exhausted;
    }
  }
  ASSERT_FALSE(held.empty());
  ASSERT_GT(exhausted, 0) << "all 12 streams were served with --max-threads 4";
  // Saturated: new calls are refused, the health check still says SERVING (the server is up;
  // taking it out of rotation would let one client take every replica out), and /metrics says
  // the handlers are all held.
  EXPECT_EQ(c.ListScenes().status().code(), absl::StatusCode::kResourceExhausted);
  auto health = grpc::health::v1::Health::NewStub(grpc::CreateChannel(server.Address(), grpc::InsecureChannelCredentials()));
  {
    grpc::ClientContext ctx;
    grpc::health::v1::HealthCheckResponse resp;
    ASSERT_TRUE(health->Check(&ctx, {}, &resp).ok());
    EXPECT_EQ(resp.status(), grpc::health::v1::HealthCheckResponse::SERVING);
  }
  EXPECT_EQ(Metric(dir, "srdh_calls_in_flight"), static_cast<double>(held.size()));
  EXPECT_EQ(Metric(dir, "srdh_streams_open"), static_cast<double>(held.size()));
  EXPECT_EQ(Metric(dir, "srdh_handler_threads"), 4);
  // Nothing is cancelled here: the server ends the idle streams itself.
  for (HeldStream& h : held) {
    v1::OccludedResponse resp;
    EXPECT_FALSE(h.stream->Read(&resp));
    EXPECT_EQ(h.stream->Finish().error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
  }
  EXPECT_TRUE(Eventually(5, [&] { return c.ListScenes().ok(); })) << "the threads of the ended streams did not come back";
  HeldStream fresh = Open(c);
  EXPECT_TRUE(fresh.Ask(req));
  fresh.stream->WritesDone();
  EXPECT_TRUE(fresh.stream->Finish().ok());
  EXPECT_EQ(Metric(dir, "srdh_streams_idle_ended_total"), static_cast<double>(held.size()));
}

// --- Tree file versions across restarts ------------------------------------------------------

using srdh::testing::AsFormat1;
constexpr size_t kVersionOffset = srdh::testing::kTreeVersionOffset;

TEST(RolesStreamsTest, ADamagedTreeFileNeverTakesTheVersionBack) {
  TempDir dir;
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture("room");
  std::string rays = f.RayBytes().substr(0, 600 * 32), id;
  {
    ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
    client::Client c(server.Address());
    auto info = c.Upload(f.dir);
    ASSERT_TRUE(info.ok()) << info.status();
    id = info->scene_id();
    ASSERT_TRUE(c.SubmitRays(id, rays).ok());
    for (uint64_t want : {2u, 3u}) {
      auto job = c.Rebuild(id);
      ASSERT_TRUE(job.ok()) << job.status();
      auto done = c.WatchRebuild(*job, nullptr);
      ASSERT_TRUE(done.ok()) << done.status();
      ASSERT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
      EXPECT_EQ(done->version(), want);
    }
  }
  const std::string tree = dir / ("data/scenes/" + id + "/srdh.tree");
  ASSERT_TRUE(fs::exists(tree));
  ASSERT_TRUE(fs::exists(tree + ".version")) << "the rebuild recorded its version beside the tree";
  // Restarted with auto-rebuild on: the scene serves its SAH tree above every version known
  // (highest + 1, never a version an earlier tree had), and the refused tree is rebuilt at
  // start above that (highest + 2).
  auto restart_expect = [&](uint64_t want, const std::string& why) {
    ServerProcess server(dir / "data");
    client::Client c(server.Address());
    bool rebuilt = Eventually(60, [&] {
      auto g = c.GetScene(id);
      return g.ok() && g->has_srdh();
    });
    ASSERT_TRUE(rebuilt) << "no SRDH tree after the restart; log:\n" << server.Log();
    auto g = c.GetScene(id);
    ASSERT_TRUE(g.ok());
    EXPECT_EQ(g->version(), want) << server.Log();
    EXPECT_THAT(server.Log(), HasSubstr("stored SRDH tree not used"));
    EXPECT_THAT(server.Log(), HasSubstr(why));
    // The job's record follows its publication.
    absl::StatusOr<v1::GetStatsResponse> stats;
    EXPECT_TRUE(Eventually(10, [&] { return (stats = c.Stats(id)).ok() && stats->scenes(0).rebuilds_size() > 0; }));
    ASSERT_TRUE(stats.ok());
    ASSERT_EQ(stats->scenes(0).rebuilds_size(), 1) << "the refused tree was rebuilt";
    EXPECT_EQ(stats->scenes(0).rebuilds(0).version(), want);
  };
  // The version field set to 2^64 - 1: before, the rebuild wrapped to v0.
  std::string bytes = srdh::testing::ReadText(tree);
  uint64_t max = std::numeric_limits<uint64_t>::max();
  std::memcpy(&bytes[kVersionOffset], &max, 8);
  srdh::testing::WriteText(tree, bytes);
  restart_expect(5, "header checksum mismatch");
  // Byte 0 flipped: before, the rebuild went back from v3 to v2.
  bytes = srdh::testing::ReadText(tree);
  bytes[0] ^= 0x01;
  srdh::testing::WriteText(tree, bytes);
  restart_expect(7, "not an srdh tree");
  // A format 1 file (a server before the header checksum) and no record: refused, rebuilt
  // above the version its own checksum vouches for.
  srdh::testing::WriteText(tree, AsFormat1(srdh::testing::ReadText(tree)));
  fs::remove(tree + ".version");
  restart_expect(9, "format 1");
}

}  // namespace
}  // namespace srdh
