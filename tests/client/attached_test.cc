// Attached mode (client/attached_tracer.h) against a real srdh-server on loopback, on the
// bundled room: its answers are the server's Occluded answers bit for bit on the same version
// (the SAH version, then the SRDH version a server rebuild publishes, which arrives by itself);
// its traffic shows in GetStats and /metrics; with the server killed it keeps answering,
// keeps its queue bounded and says it is disconnected, and it reconnects to the restarted
// server; another copy of the scene, or no such scene, is refused at Attach; and bundles a
// server sends damaged, out of order or going back are refused while the last good version
// answers.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>

#include <chrono>
#include <string>
#include <thread>
#include <vector>

#include "client/attached_tracer.h"
#include "client/client.h"
#include "core/bvh/sah_builder.h"
#include "core/scene/loaders.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "engine/tree_bundle.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

using namespace std::chrono_literals;
using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;

std::string Room() { return srdh::testing::BundledScenes() + "/room"; }

const std::vector<Ray>& RoomRays() {
  static const std::vector<Ray> rays = [] {
    Scene s = *LoadScene(Room());
    return GenerateShadowRays(s, *BuildSahBvh(s), *LoadView(Room() + "/view.json"), {.resolution = 32})->rays;
  }();
  return rays;
}

std::string Bytes(std::span<const Ray> rays) { return std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray)); }

/// The server's answers, one byte per ray, and the version that gave them.
std::pair<std::vector<uint8_t>, uint64_t> ServerAnswers(client::Client& c, const std::string& id, std::span<const Ray> rays, v1::Tree tree) {
  auto r = c.Occluded(id, Bytes(rays), tree);
  EXPECT_TRUE(r.ok()) << r.status();
  std::vector<uint8_t> out(rays.size());
  if (!r.ok()) return {out, 0};
  for (size_t i = 0; i < rays.size(); ++i) out[i] = (r->occluded()[i / 8] >> (i % 8)) & 1;
  return {out, r->version()};
}

std::vector<uint8_t> LocalAnswers(AttachedTracer& t, std::span<const Ray> rays, v1::Tree tree, LocalAnswerInfo* info = nullptr) {
  std::vector<uint8_t> out(rays.size(), 7);
  absl::Status s = t.Occluded(rays, out.data(), {.tree = static_cast<service::TreeId>(tree), .info = info});
  EXPECT_TRUE(s.ok()) << s;
  return out;
}

AttachOptions FastOptions() {
  AttachOptions o;
  o.report_every = 50ms;
  o.backoff_min = 50ms;
  o.backoff_max = 400ms;
  o.first_tree_timeout = 60s;
  return o;
}

/// Polls `f` every 20 ms for up to `timeout`.
template <class F>
bool Eventually(F f, std::chrono::milliseconds timeout) {
  for (auto end = std::chrono::steady_clock::now() + timeout; std::chrono::steady_clock::now() < end; std::this_thread::sleep_for(20ms))
    if (f()) return true;
  return f();
}

uint64_t RebuildOnServer(client::Client& c, const std::string& id) {
  EXPECT_TRUE(c.SubmitRays(id, Bytes(RoomRays())).ok());
  auto job = c.Rebuild(id);
  EXPECT_TRUE(job.ok()) << job.status();
  auto done = c.WatchRebuild(*job, [](const v1::RebuildStatus&) {});
  EXPECT_TRUE(done.ok()) << done.status();
  EXPECT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
  return done->version();
}

void ExpectTheServersAnswers(AttachedTracer& t, client::Client& c, const std::string& id, uint64_t version,
                             std::initializer_list<v1::Tree> trees) {
  for (v1::Tree tree : trees) {
    LocalAnswerInfo info;
    std::vector<uint8_t> local = LocalAnswers(t, RoomRays(), tree, &info);
    auto [remote, remote_version] = ServerAnswers(c, id, RoomRays(), tree);
    EXPECT_EQ(info.version, version) << v1::Tree_Name(tree);
    EXPECT_EQ(remote_version, version) << v1::Tree_Name(tree);
    EXPECT_EQ(local, remote) << v1::Tree_Name(tree) << " at version " << version << ": attached answers are the server's";
  }
}

TEST(AttachedTest, AnswersAreTheServersVersionAfterVersionAndItsTrafficIsSeen) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--metrics-listen", "127.0.0.1:0", "--http-port-file", dir / "http-port"});
  ASSERT_TRUE(server.ok());
  client::Client c(server.Address());
  auto info = c.Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  auto t = AttachedTracer::Attach(server.Address(), id, *LoadScene(Room()), FastOptions());
  ASSERT_TRUE(t.ok()) << t.status();
  AttachedStats s = (*t)->Stats();
  EXPECT_TRUE(s.connected);
  EXPECT_EQ(s.local.version, 1u);
  EXPECT_GT(s.bytes_held, 0u);
  ExpectTheServersAnswers(**t, c, id, 1, {v1::TREE_AUTO, v1::TREE_SAH, v1::TREE_EMBREE});

  const uint64_t v2 = RebuildOnServer(c, id);
  ASSERT_GE(v2, 2u);
  ASSERT_TRUE((*t)->WaitForVersion(v2, 60s)) << "the new version arrives by itself; " << (*t)->Stats().last_error;
  ExpectTheServersAnswers(**t, c, id, v2, {v1::TREE_AUTO, v1::TREE_SRDH, v1::TREE_SAH, v1::TREE_EMBREE});
  s = (*t)->Stats();
  EXPECT_EQ(s.local.kind.empty(), false);
  EXPECT_EQ(s.versions_received, 2u);
  EXPECT_EQ(s.bundles_refused, 0u);

  ASSERT_TRUE((*t)->Flush().ok());
  s = (*t)->Stats();
  EXPECT_EQ(s.rays_reported, s.local.rays_answered) << "every answered ray reported";
  EXPECT_EQ(s.rays_reported, 7 * RoomRays().size());
  auto stats = c.Stats(id);
  ASSERT_TRUE(stats.ok()) << stats.status();
  ASSERT_EQ(stats->scenes_size(), 1);
  const v1::AttachedStats& a = stats->scenes(0).attached();
  EXPECT_EQ(a.rays_answered(), s.rays_reported) << "GetStats shows the attached client's traffic";
  EXPECT_EQ(a.watchers(), 1u);
  EXPECT_EQ(a.bundles_sent(), 2u);
  EXPECT_GT(a.rays_sampled(), 0u) << "its sampled rays went into the ray set";
  EXPECT_EQ(a.rays_sampled(), s.rays_sent);
  const int http = std::stoi(srdh::testing::ReadText(dir / "http-port"));
  const std::string metrics = srdh::testing::HttpGet(http, "/metrics");
  EXPECT_THAT(metrics, HasSubstr("srdh_attached_rays_total{scene=\"" + id + "\"} " + std::to_string(s.rays_reported)));
  EXPECT_THAT(metrics, HasSubstr("srdh_attached_watchers{scene=\"" + id + "\"} 1"));
  t->reset();
  EXPECT_TRUE(Eventually([&] { return c.Stats(id)->scenes(0).attached().watchers() == 0; }, 5s)) << "the watch ends with the tracer";
}

int FreePort() {
  int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t n = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &n);
  ::close(fd);
  return ntohs(a.sin_port);
}

TEST(AttachedTest, TheServerGoneItAnswersOnAndReconnectsWhenItIsBack) {
  TempDir dir;
  const std::string listen = "127.0.0.1:" + std::to_string(FreePort());
  ServerProcess server(dir / "data", {"--listen", listen, "--auto-rebuild", "false"});
  ASSERT_TRUE(server.ok());
  client::Client c(listen);
  auto info = c.Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  AttachOptions o = FastOptions();
  o.local.sample_share = 1.0;  // every ray sampled: the queue fills while the server is away
  o.max_queued_rays = 1000;
  auto t = AttachedTracer::Attach(listen, info->scene_id(), *LoadScene(Room()), o);
  ASSERT_TRUE(t.ok()) << t.status();
  const std::vector<uint8_t> before = LocalAnswers(**t, RoomRays(), v1::TREE_AUTO);

  server.Stop(SIGKILL);
  ASSERT_TRUE(Eventually([&] { return !(*t)->Stats().connected; }, 10s)) << "stats say disconnected";
  for (int i = 0; i < 3; ++i) EXPECT_EQ(LocalAnswers(**t, RoomRays(), v1::TREE_AUTO), before) << "answers continue on the last tree";
  EXPECT_FALSE((*t)->Flush().ok());
  AttachedStats away = (*t)->Stats();
  EXPECT_LE(away.queued_rays, 1000u) << "the queue is bounded";
  EXPECT_GT(away.dropped_rays, 0u);
  EXPECT_GT(away.reports_failed, 0u);
  EXPECT_THAT(away.last_error, ::testing::AnyOf(HasSubstr("watch"), HasSubstr("report")));
  EXPECT_GE(away.bytes_held, away.local.bytes_held + away.queued_rays * sizeof(Ray));

  server.Start();
  ASSERT_TRUE(server.ok());
  ASSERT_TRUE(Eventually([&] { return (*t)->Stats().connected; }, 30s)) << "reconnected; " << (*t)->Stats().last_error;
  EXPECT_GT((*t)->Stats().reconnects, 0u);
  ASSERT_TRUE((*t)->Flush().ok()) << (*t)->Stats().last_error;
  EXPECT_LT((*t)->Stats().queued_rays, away.queued_rays) << "the queue drains to the server";
  const uint64_t v2 = RebuildOnServer(c, info->scene_id());
  ASSERT_TRUE((*t)->WaitForVersion(v2, 60s)) << "the restarted server's new version arrives";
  ExpectTheServersAnswers(**t, c, info->scene_id(), v2, {v1::TREE_AUTO, v1::TREE_SRDH});
}

TEST(AttachedTest, AnotherCopyOfTheSceneOrNoSuchSceneIsRefusedAtAttach) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  auto info = c.Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  Scene moved = *LoadScene(Room());
  moved.positions[3].y += 0.25f;
  auto other = AttachedTracer::Attach(server.Address(), info->scene_id(), std::move(moved), FastOptions());
  EXPECT_EQ(other.status().code(), absl::StatusCode::kFailedPrecondition) << other.status();
  EXPECT_THAT(std::string(other.status().message()), HasSubstr("not the server's"));
  auto none = AttachedTracer::Attach(server.Address(), std::string(64, 'a'), *LoadScene(Room()), FastOptions());
  EXPECT_EQ(none.status().code(), absl::StatusCode::kNotFound) << none.status();
}

/// A server that sends WatchTree's `updates` in order, then holds the stream open.
class ScriptedWatch final : public v1::Srdh::Service {
 public:
  explicit ScriptedWatch(std::vector<v1::TreeUpdate> updates) : updates_(std::move(updates)) {}
  grpc::Status WatchTree(grpc::ServerContext* ctx, const v1::WatchTreeRequest*, grpc::ServerWriter<v1::TreeUpdate>* w) override {
    ctx->AddInitialMetadata("srdh-watch", "0");
    w->SendInitialMetadata();
    for (const v1::TreeUpdate& u : updates_)
      if (!w->Write(u)) return grpc::Status::OK;
    while (!ctx->IsCancelled()) std::this_thread::sleep_for(20ms);
    return grpc::Status::OK;
  }

 private:
  const std::vector<v1::TreeUpdate> updates_;
};

/// `bundle` as WatchTree's chunks of `chunk` bytes.
std::vector<v1::TreeUpdate> Chunks(const std::vector<uint8_t>& bundle, uint64_t version, size_t chunk = 65536) {
  std::vector<v1::TreeUpdate> out;
  for (size_t at = 0; at < bundle.size(); at += chunk) {
    v1::TreeUpdate m;
    m.set_version(version);
    m.set_bundle_bytes(bundle.size());
    m.set_offset(at);
    size_t n = std::min(chunk, bundle.size() - at);
    m.set_data(reinterpret_cast<const char*>(bundle.data()) + at, n);
    m.set_last(at + n == bundle.size());
    out.push_back(std::move(m));
  }
  return out;
}

TEST(AttachedTest, BadBundlesAreRefusedAndTheLastGoodVersionAnswers) {
  const std::string id(64, 'c');
  Scene prepared = *LoadScene(Room());
  ASSERT_TRUE(PrepareLocalScene(prepared).ok());
  auto scene = std::make_shared<const Scene>(std::move(prepared));
  std::shared_ptr<service::SceneSnapshot> first = *service::MakeFirstSnapshot(scene);
  auto second = service::BuildNextSnapshot(*first, RoomRays(), {.threads = 2}, nullptr);
  ASSERT_TRUE(second.ok()) << second.status();
  service::SetVersion(**second, 2);
  const std::vector<uint8_t> good1 = service::EncodeTreeBundle(*first, id), good2 = service::EncodeTreeBundle(**second, id);
  std::vector<uint8_t> flipped = good2;
  flipped[flipped.size() / 2] ^= 1;
  std::vector<v1::TreeUpdate> script = Chunks(good1, 1);
  for (auto& m : Chunks(flipped, 2)) script.push_back(m);           // a checksum mismatch
  std::vector<v1::TreeUpdate> gap = Chunks(good2, 2, 16384);
  ASSERT_GE(gap.size(), 3u);
  gap.erase(gap.begin() + 1);                                       // a chunk missing
  script.insert(script.end(), gap.begin(), gap.end());
  std::vector<v1::TreeUpdate> cut = Chunks(good2, 2, 16384);
  cut.pop_back();                                                   // no last chunk before the next version
  script.insert(script.end(), cut.begin(), cut.end());
  for (auto& m : Chunks(good1, 1)) script.push_back(m);             // a version going back

  ScriptedWatch service(script);
  int port = 0;
  grpc::ServerBuilder b;
  b.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  b.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = b.BuildAndStart();
  ASSERT_GT(port, 0);
  auto t = AttachedTracer::Attach("127.0.0.1:" + std::to_string(port), id, *LoadScene(Room()), FastOptions());
  ASSERT_TRUE(t.ok()) << t.status();
  ASSERT_TRUE(Eventually([&] { return (*t)->Stats().bundles_refused >= 4; }, 30s))
      << (*t)->Stats().bundles_refused << " refused; " << (*t)->Stats().last_error;
  AttachedStats s = (*t)->Stats();
  EXPECT_EQ(s.bundles_refused, 4u) << "damaged, a chunk missing, no last chunk, going back";
  EXPECT_EQ(s.versions_received, 1u);
  EXPECT_EQ(s.local.version, 1u) << "the last good version answers";
  EXPECT_EQ(s.server_version, 2u);
  EXPECT_THAT(s.last_error, HasSubstr("goes back"));
  std::vector<uint8_t> want(RoomRays().size());
  std::vector<Ray> local = RoomRays();
  ASSERT_TRUE(scene->frame.ToLocal(local).ok());
  service::QueryOptions q;
  q.threads = 1;
  want = service::AnswerOccluded(*first, local, q, std::chrono::steady_clock::now())->occluded;
  EXPECT_EQ(LocalAnswers(**t, RoomRays(), v1::TREE_AUTO), want) << "answers on version 1, as its server would";
  t->reset();
  server->Shutdown();
}

}  // namespace
}  // namespace srdh
