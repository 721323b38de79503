// The local transports from C++, the srdh CLI and srdh-render, against real servers: a unix
// socket (its mode, its flag, a path that is not a socket, removal at shutdown, a stale
// socket replaced) and shared-memory batches (answers identical to the bytes path, the region
// unmapped when the client lets go, a forced shm refused where the server has none; the
// doorbell's answers, errors, counts in GetStats and /metrics, and a server that dies), and a
// victim's region that a process of another user, or a caller with another token, tries to
// take over. More hostile cases are in client/python/tests/test_local_transports.py.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <arpa/inet.h>
#include <fcntl.h>
#include <sys/mman.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "client/client.h"
#include "client/shm.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::Sh;
using srdh::testing::TempDir;

std::string Cli() { return std::getenv("SRDH_CLI"); }
std::string Render() {
  const char* r = std::getenv("SRDH_RENDER");
  return r ? r : "";
}
std::string Room() { return srdh::testing::BundledScenes() + "/room"; }

/// Rays from the middle of the scene's bounds in every direction, ending at the bounds' size.
std::string RoomRays(const v1::SceneInfo& info, size_t n, uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> g;
  float c[3], extent = 0;
  for (int k = 0; k < 3; ++k) {
    c[k] = 0.5f * (info.bounds().min(k) + info.bounds().max(k));
    extent = std::max(extent, info.bounds().max(k) - info.bounds().min(k));
  }
  std::vector<float> r(n * 8);
  for (size_t i = 0; i < n; ++i) {
    float d[3] = {g(rng), g(rng), g(rng)};
    float len = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) + 1e-6f;
    float* p = &r[i * 8];
    p[0] = c[0], p[1] = c[1], p[2] = c[2], p[3] = 0;
    p[4] = d[0] / len, p[5] = d[1] / len, p[6] = d[2] / len, p[7] = 0.4f * extent;
  }
  return std::string(reinterpret_cast<const char*>(r.data()), r.size() * 4);
}

mode_t ModeOf(const std::string& path) {
  struct stat st {};
  if (::lstat(path.c_str(), &st) != 0) return 0;
  return S_ISSOCK(st.st_mode) ? (st.st_mode & 0777) : 01000;
}

std::string Maps(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/maps");
  return std::string(std::istreambuf_iterator<char>(in), {});
}

/// GET /metrics from 127.0.0.1:port.
std::string Metrics(int port) { return srdh::testing::HttpGet(port, "/metrics"); }

std::unique_ptr<client::Client> Connect(const std::string& target, client::Transport t) {
  auto c = client::Client::Connect(target, {.transport = t});
  EXPECT_TRUE(c.ok()) << c.status();
  return std::move(*c);
}

TEST(LocalTransportTest, UnixSocketServesTheClientTheCliAndTheRendererThroughSharedMemory) {
  TempDir dir;
  const std::string sock = dir / "srdh.sock";
  ServerProcess server(dir / "data", {"--listen", "unix:" + sock, "--auto-rebuild", "false"});
  ASSERT_TRUE(server.ok()) << server.Log();
  EXPECT_EQ(server.Address(), "unix:" + sock);
  EXPECT_EQ(ModeOf(sock), 0600u);
  EXPECT_THAT(server.Log(), HasSubstr("listening on unix:" + sock));

  auto bytes = Connect(server.Address(), client::Transport::kBytes);
  auto shm = Connect(server.Address(), client::Transport::kShm);
  auto info = bytes->Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  std::string rays = RoomRays(*info, 5000, 1);

  // One batch: the same response, answers in the region instead of the message.
  auto want = bytes->Occluded(id, rays);
  ASSERT_TRUE(want.ok()) << want.status();
  EXPECT_EQ(bytes->last_transport(), client::Transport::kBytes);
  auto got = shm->Occluded(id, rays);
  ASSERT_TRUE(got.ok()) << got.status();
  EXPECT_EQ(shm->last_transport(), client::Transport::kShm);
  EXPECT_EQ(got->occluded(), want->occluded());
  EXPECT_EQ(got->occluded_count(), want->occluded_count());
  EXPECT_GT(want->occluded_count(), 0u);
  EXPECT_LT(want->occluded_count(), 5000u);

  // Streamed: three slots in flight, a partial last batch, and a region grown for it.
  std::string many = RoomRays(*info, 70000, 2);
  auto sb = bytes->OccludedStreamed(id, many, 16384, 3);
  auto ss = shm->OccludedStreamed(id, many, 16384, 3);
  ASSERT_TRUE(sb.ok() && ss.ok()) << sb.status() << ss.status();
  EXPECT_EQ(ss->occluded, sb->occluded);
  EXPECT_EQ(shm->last_transport(), client::Transport::kShm);
  auto stats = shm->Stats();
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->shm().regions(), 1u);
  EXPECT_GE(stats->shm().bytes(), 3u * 16384 * 32);
  EXPECT_THAT(Maps(server.pid()), HasSubstr("/memfd:srdh-shm-" + std::to_string(::getpid()) + "-"));
  shm.reset();  // the region's stream ends: the server unmaps it
  bool gone = false;
  for (int i = 0; i < 40 && !gone; ++i) {
    gone = Maps(server.pid()).find("/memfd:srdh-shm-" + std::to_string(::getpid()) + "-") == std::string::npos;
    if (!gone) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  EXPECT_TRUE(gone) << "the region is still mapped after its client let go";

  // The CLI over the socket, each transport: the same answers.
  std::ofstream(dir / "q.rays", std::ios::binary) << rays;
  auto query = [&](const std::string& transport, const std::string& out) {
    return Sh(Cli() + " --server unix:" + sock + " --transport " + transport + " query " + id + " --rays " + (dir / "q.rays") + " --out " + out);
  };
  auto r1 = query("shm", dir / "shm.occ");
  ASSERT_EQ(r1.code, 0) << r1.err;
  EXPECT_THAT(r1.out, HasSubstr("shared memory"));
  auto r2 = query("bytes", dir / "bytes.occ");
  ASSERT_EQ(r2.code, 0) << r2.err;
  EXPECT_THAT(r2.out, HasSubstr("in messages"));
  EXPECT_EQ(client::ReadFile(dir / "shm.occ").value(), client::ReadFile(dir / "bytes.occ").value());
  auto bad = query("carrier-pigeon", dir / "x.occ");
  EXPECT_NE(bad.code, 0) << "an unknown transport is a usage error";
  EXPECT_THAT(bad.err, HasSubstr("--transport"));

  // srdh-render over the socket: the same image either way.
  ASSERT_FALSE(Render().empty()) << "SRDH_RENDER not set (run through ctest)";
  std::string render = Render() + " " + Room() + " --server unix:" + sock + " --res 48 --spp 2 -q";
  auto i1 = Sh(render + " --transport shm --out " + (dir / "shm.png"));
  ASSERT_EQ(i1.code, 0) << i1.err;
  EXPECT_THAT(i1.out, HasSubstr("shadow rays through shared memory"));
  auto i2 = Sh(render + " --transport bytes --out " + (dir / "bytes.png"));
  ASSERT_EQ(i2.code, 0) << i2.err;
  EXPECT_THAT(i2.out, HasSubstr("shadow rays in messages"));
  EXPECT_EQ(client::ReadFile(dir / "shm.png").value(), client::ReadFile(dir / "bytes.png").value());
  auto i3 = Sh(render + " --out " + (dir / "auto.png"));  // auto on a unix socket: shared memory
  ASSERT_EQ(i3.code, 0) << i3.err;
  EXPECT_THAT(i3.out, HasSubstr("shadow rays through shared memory"));

  // Shutdown removes the socket.
  EXPECT_EQ(server.Stop(SIGTERM), 0);
  EXPECT_EQ(ModeOf(sock), 0u) << "the socket is still there after shutdown";
}

TEST(LocalTransportTest, SocketModeFlagAPathThatIsNotASocketAndAStaleSocket) {
  TempDir dir;
  {
    ServerProcess server(dir / "data", {"--listen", "unix:" + (dir / "g.sock"), "--unix-socket-mode", "0660"});
    ASSERT_TRUE(server.ok()) << server.Log();
    EXPECT_EQ(ModeOf(dir / "g.sock"), 0660u);
    // A second server on a socket a live one answers on is refused.
    auto r = Sh(std::string(std::getenv("SRDH_SERVER_BIN")) + " --listen unix:" + (dir / "g.sock") + " --data-dir " + (dir / "d2"));
    EXPECT_EQ(r.code, 2);
    EXPECT_THAT(r.err, HasSubstr("another server listens on this socket"));
    // Killed: it cannot remove its socket, which stays behind, stale.
    server.Stop(SIGKILL);
    EXPECT_EQ(ModeOf(dir / "g.sock"), 0660u);
  }
  {
    ServerProcess server(dir / "data", {"--listen", "unix:" + (dir / "g.sock")});  // the stale socket is replaced
    ASSERT_TRUE(server.ok()) << server.Log();
    EXPECT_EQ(ModeOf(dir / "g.sock"), 0600u);
  }
  std::ofstream(dir / "plain") << "not a socket";
  std::string bin = std::getenv("SRDH_SERVER_BIN");
  auto r = Sh(bin + " --listen unix:" + (dir / "plain") + " --data-dir " + (dir / "d3"));
  EXPECT_EQ(r.code, 2);
  EXPECT_THAT(r.err, HasSubstr("exists and is not a socket"));
  EXPECT_EQ(client::ReadFile(dir / "plain").value(), "not a socket");
  auto m = Sh(bin + " --listen unix:" + (dir / "m.sock") + " --unix-socket-mode 999 --data-dir " + (dir / "d4"));
  EXPECT_EQ(m.code, 2);
  EXPECT_THAT(m.err, HasSubstr("--unix-socket-mode '999'"));
}

TEST(LocalTransportTest, LoopbackAutoUsesSharedMemoryAndAForcedShmIsAnErrorWhereThereIsNone) {
  TempDir dir;
  {
    ServerProcess server(dir / "on", {"--auto-rebuild", "false"});
    auto c = Connect(server.Address(), client::Transport::kAuto);
    auto info = c->Upload(Room());
    ASSERT_TRUE(info.ok()) << info.status();
    std::string rays = RoomRays(*info, 3000, 3);
    auto a = c->Occluded(info->scene_id(), rays);
    ASSERT_TRUE(a.ok()) << a.status();
    EXPECT_EQ(c->last_transport(), client::Transport::kShm);
    c->SetTransport(client::Transport::kBytes);
    auto b = c->Occluded(info->scene_id(), rays);
    ASSERT_TRUE(b.ok());
    EXPECT_EQ(c->last_transport(), client::Transport::kBytes);
    EXPECT_EQ(a->occluded(), b->occluded());
  }
  ServerProcess server(dir / "off", {"--auto-rebuild", "false", "--shared-memory", "false"});
  auto c = Connect(server.Address(), client::Transport::kAuto);
  auto info = c->Upload(Room());
  ASSERT_TRUE(info.ok());
  std::string rays = RoomRays(*info, 1000, 4);
  auto a = c->Occluded(info->scene_id(), rays);
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(c->last_transport(), client::Transport::kBytes);  // auto fell back
  auto forced = Connect(server.Address(), client::Transport::kShm);
  auto f = forced->Occluded(info->scene_id(), rays);
  ASSERT_FALSE(f.ok());
  EXPECT_EQ(f.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_THAT(std::string(f.status().message()), HasSubstr("transport shm"));
  auto fs = forced->OccludedStreamed(info->scene_id(), rays, 512, 2);
  EXPECT_FALSE(fs.ok());
}

TEST(LocalTransportTest, ALargeBatchAnsweredInBlocksAnswersAsSmallOnesAndNamesItsFirstBadRay) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--threads", "2"});
  auto c = Connect(server.Address(), client::Transport::kAuto);
  auto info = c->Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  // 50,000 rays: past --parallel-batch-rays' 16,384, so answered in blocks on two threads;
  // the same rays 5,000 at a time are answered whole on the handler's thread.
  const std::string rays = RoomRays(*info, 50000, 9);
  for (client::Transport t : {client::Transport::kShm, client::Transport::kBytes}) {
    c->SetTransport(t);
    for (bool steps : {false, true}) {
      const v1::Layout layout = steps ? v1::LAYOUT_BINARY : v1::LAYOUT_DEFAULT;
      auto whole = c->Occluded(info->scene_id(), rays, v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, steps, layout);
      ASSERT_TRUE(whole.ok()) << whole.status();
      EXPECT_EQ(c->last_transport(), t);
      EXPECT_EQ(whole->ray_count(), 50000u);
      std::string bits;
      uint64_t total_steps = 0;
      for (size_t b = 0; b < 50000; b += 5000) {
        auto part = c->Occluded(info->scene_id(), rays.substr(b * 32, 5000 * 32), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, steps, layout);
        ASSERT_TRUE(part.ok()) << part.status();
        bits += part->occluded();
        total_steps += part->traversal_steps();
        for (int i = 0; steps && i < 5000; ++i) ASSERT_EQ(part->steps(i), whole->steps(static_cast<int>(b) + i)) << b + i;
      }
      EXPECT_EQ(whole->occluded(), bits) << client::TransportName(t);
      EXPECT_EQ(whole->traversal_steps(), total_steps);
      EXPECT_GT(whole->occluded_count(), 1000u);
    }
    // Two bad rays in different blocks: the first is named by its index in the batch.
    std::string bad = rays;
    float nan = std::numeric_limits<float>::quiet_NaN(), zero = 0;
    std::memcpy(&bad[45001 * 32 + 20], &nan, 4);  // dir.y
    for (int k = 0; k < 3; ++k) std::memcpy(&bad[20002 * 32 + 16 + 4 * k], &zero, 4);  // dir
    auto refused = c->Occluded(info->scene_id(), bad, v1::TREE_SAH);
    ASSERT_FALSE(refused.ok());
    EXPECT_EQ(refused.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(refused.status().message()), HasSubstr("rays: ray 20002: direction is zero")) << client::TransportName(t);
  }
  // The statistics count a batch answered in blocks as one batch: per transport and steps
  // setting, one of 50,000 rays and ten of 5,000.
  auto stats = c->Stats(info->scene_id());
  ASSERT_TRUE(stats.ok()) << stats.status();
  uint64_t queries = 0, counted_rays = 0;
  for (const v1::TreeStats& t : stats->scenes(0).trees())
    if (t.tree() == "sah") queries += t.queries(), counted_rays += t.rays();
  EXPECT_EQ(queries, 4u * 11u);
  EXPECT_EQ(counted_rays, 4u * 100000u);
}

TEST(LocalTransportTest, TheDoorbellAnswersAsOccludedCountsItsBatchesAndGivesUpOnADeadServer) {
  TempDir dir;
  const int port = 20000 + (::getpid() + 7) % 20000;
  ServerProcess server(dir / "data", {"--listen", "unix:" + (dir / "s.sock"), "--auto-rebuild", "false", "--metrics-listen",
                                      "127.0.0.1:" + std::to_string(port)});
  ASSERT_TRUE(server.ok()) << server.Log();
  auto bytes = Connect(server.Address(), client::Transport::kBytes);
  auto shm = Connect(server.Address(), client::Transport::kShm);
  auto info = bytes->Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  std::string rays = RoomRays(*info, 3000, 3);
  // Two queries (a rebind between them), each the bytes path's answer.
  for (v1::Tree tree : {v1::TREE_SAH, v1::TREE_EMBREE}) {
    auto want = bytes->Occluded(id, rays, tree);
    auto got = shm->Occluded(id, rays, tree);
    ASSERT_TRUE(want.ok() && got.ok()) << want.status() << got.status();
    EXPECT_EQ(got->occluded(), want->occluded());
    EXPECT_EQ(got->occluded_count(), want->occluded_count());
    EXPECT_EQ(got->tree(), tree);
    EXPECT_EQ(shm->last_transport(), client::Transport::kShm);
  }
  // Steps go by call (they do not fit the control block), through the region all the same.
  auto steps = shm->Occluded(id, rays, v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, true);
  ASSERT_TRUE(steps.ok()) << steps.status();
  EXPECT_EQ(steps->steps_size(), 3000);
  // A NaN ray: Occluded's error, word for word.
  std::string bad = rays;
  float nan = std::nanf("");
  std::memcpy(&bad[32 * 11 + 16], &nan, 4);
  auto eb = bytes->Occluded(id, bad), es = shm->Occluded(id, bad);
  EXPECT_EQ(es.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(es.status().message(), eb.status().message());
  auto stats = bytes->Stats();
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->shm().doorbell_batches(), 2u);
  EXPECT_EQ(stats->shm().batches(), 1u);
  EXPECT_EQ(stats->shm().doorbells(), 1u);
  std::string m = Metrics(port);
  EXPECT_THAT(m, HasSubstr("srdh_shm_batches_total{path=\"doorbell\"} 2"));
  EXPECT_THAT(m, HasSubstr("srdh_shm_batches_total{path=\"call\"} 1"));
  EXPECT_THAT(m, HasSubstr("srdh_shm_doorbells 1"));
  EXPECT_THAT(m, HasSubstr("srdh_shm_regions 1"));

  // The server killed: the next batch is an error naming it, in bounded time, not a hang.
  EXPECT_NE(server.Stop(SIGKILL), 0);
  auto t0 = std::chrono::steady_clock::now();
  auto gone = shm->Occluded(id, rays);  // the query the doorbell is bound to (the NaN batch's): rung, not rebound
  double waited = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  EXPECT_EQ(gone.status().code(), absl::StatusCode::kUnavailable) << gone.status();
  EXPECT_THAT(std::string(gone.status().message()), HasSubstr("is gone"));
  EXPECT_LT(waited, 5.0) << "a doorbell whose server died must not wait for it";
}

/// Writes tokens for two write callers and returns the file's path.
std::string TwoWriteTokens(const TempDir& dir) {
  std::string path = dir / "tokens";
  srdh::testing::WriteText(path, "victim-token-0123456789 write\nattacker-token-0123456789 write\n");
  return path;
}

client::CallOptions Bearer(const std::string& token) { return {.metadata = {{"authorization", "Bearer " + token}}}; }

/// Occluded through `region` (its batch at kBatchOffset) as the caller of `call`.
absl::StatusOr<std::string> OccludedInRegion(client::Client& c, client::SharedRegion& region, const client::CallOptions& call,
                                             const std::string& id, const std::string& rays) {
  v1::OccludedRequest req;
  req.set_scene_id(id);
  const size_t n = rays.size() / 32;
  region.Fill(client::SharedRegion::kBatchOffset, rays.data(), n, &req);
  grpc::ClientContext ctx;
  for (const auto& [k, v] : call.metadata) ctx.AddMetadata(k, v);
  v1::OccludedResponse resp;
  grpc::Status s = c.stub().Occluded(&ctx, req, &resp);
  if (!s.ok()) return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
  return std::string(region.Answers(client::SharedRegion::kBatchOffset, n), (n + 7) / 8);
}

/// RegisterRegion by hand: `first` sent, and `fd` (when >= 0) handed over as the offer says.
/// The status the call ends with, or OK with the region's id in `*id`.
absl::Status RegisterByHand(client::Client& c, const client::CallOptions& call, const v1::RegisterRegionRequest& first, int fd,
                            std::string* id = nullptr) {
  grpc::ClientContext ctx;
  for (const auto& [k, v] : call.metadata) ctx.AddMetadata(k, v);
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
  auto stream = c.stub().RegisterRegion(&ctx);
  v1::RegisterRegionResponse offer, resp;
  absl::Status handed = absl::OkStatus();
  if (stream->Write(first) && stream->Read(&offer) && fd >= 0) {
    handed = client::HandOverMemfd(offer.handoff_socket(), offer.handoff_nonce(), fd);
    if (handed.ok() && stream->Read(&resp) && !resp.region_id().empty()) {
      if (id) *id = resp.region_id();
      ctx.TryCancel();
      (void)stream->Finish();
      return absl::OkStatus();
    }
  }
  stream->WritesDone();
  if (!handed.ok()) ctx.TryCancel();
  grpc::Status s = stream->Finish();
  if (!handed.ok()) return handed;
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

TEST(LocalTransportTest, ARegionCannotBeTakenOverByAnotherTokenOrByNamingAPidAndDescriptor) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--auth-tokens", TwoWriteTokens(dir)});  // TCP loopback
  ASSERT_TRUE(server.ok()) << server.Log();
  const auto victim_call = Bearer("victim-token-0123456789"), attacker_call = Bearer("attacker-token-0123456789");
  auto c = client::Client::Connect(server.Address(), {.token = "victim-token-0123456789", .transport = client::Transport::kBytes});
  ASSERT_TRUE(c.ok());
  auto info = (*c)->Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  std::string rays = RoomRays(*info, 3000, 8);
  auto want = (*c)->Occluded(id, rays);
  ASSERT_TRUE(want.ok()) << want.status();
  auto victim = client::SharedRegion::Create((*c)->stub(), victim_call, 1 << 20);
  ASSERT_TRUE(victim.ok()) << victim.status();

  // Naming a pid and descriptor, the victim's or one's own, is refused before anything is opened.
  v1::RegisterRegionRequest named;
  named.set_pid(static_cast<uint32_t>(::getpid()));
  named.set_fd((*victim)->fd());
  named.set_size(1 << 20);
  absl::Status s = RegisterByHand(**c, attacker_call, named, -1);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr("pid and fd are not accepted"));

  // The same memory object, opened anew by a second token's caller and handed over: refused.
  int again = ::open(("/proc/self/fd/" + std::to_string((*victim)->fd())).c_str(), O_RDWR | O_CLOEXEC);
  ASSERT_GE(again, 0);
  v1::RegisterRegionRequest first;
  first.set_size(1 << 20);
  s = RegisterByHand(**c, attacker_call, first, again);
  EXPECT_EQ(s.code(), absl::StatusCode::kAlreadyExists) << s;
  // The victim's own caller cannot register it twice either (two doorbells on one block).
  s = RegisterByHand(**c, victim_call, first, again);
  EXPECT_EQ(s.code(), absl::StatusCode::kAlreadyExists) << s;
  // Read-only, or a file that is not a memfd: refused by name.
  int read_only = ::open(("/proc/self/fd/" + std::to_string((*victim)->fd())).c_str(), O_RDONLY | O_CLOEXEC);
  ASSERT_GE(read_only, 0);
  int fresh = ::memfd_create("ro", MFD_CLOEXEC | MFD_ALLOW_SEALING);
  ASSERT_EQ(::ftruncate(fresh, 4096), 0);
  ASSERT_EQ(::fcntl(fresh, F_ADD_SEALS, F_SEAL_SHRINK), 0);
  int fresh_ro = ::open(("/proc/self/fd/" + std::to_string(fresh)).c_str(), O_RDONLY | O_CLOEXEC);
  first.set_size(4096);
  s = RegisterByHand(**c, attacker_call, first, fresh_ro);
  EXPECT_EQ(s.code(), absl::StatusCode::kFailedPrecondition) << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr("read-only"));
  int plain = ::open((Room() + "/view.json").c_str(), O_RDWR | O_CLOEXEC);
  s = RegisterByHand(**c, attacker_call, first, plain >= 0 ? plain : read_only);
  EXPECT_EQ(s.code(), absl::StatusCode::kFailedPrecondition) << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr("not a memfd"));
  for (int f : {again, read_only, fresh, fresh_ro, plain})
    if (f >= 0) ::close(f);

  // The attacker's token does not reach the victim's region; the victim's answers stay right.
  auto theirs = OccludedInRegion(**c, **victim, attacker_call, id, rays);
  EXPECT_EQ(theirs.status().code(), absl::StatusCode::kPermissionDenied) << theirs.status();
  auto mine = OccludedInRegion(**c, **victim, victim_call, id, rays);
  ASSERT_TRUE(mine.ok()) << mine.status();
  EXPECT_EQ(*mine, want->occluded());
  auto stats = (*c)->Stats();
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->shm().regions(), 1u) << "only the victim's region is mapped";
}

TEST(LocalTransportTest, AProcessOfAnotherUserCannotRegisterAVictimsRegion) {
  if (::geteuid() != 0) GTEST_SKIP() << "needs root to run the attacker as another user (uid 65534)";
  const char* attacker = std::getenv("SRDH_SHM_ATTACKER");
  ASSERT_TRUE(attacker) << "SRDH_SHM_ATTACKER not set (run through ctest)";
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});  // TCP loopback: nothing ties a caller to a pid
  ASSERT_TRUE(server.ok()) << server.Log();
  auto c = Connect(server.Address(), client::Transport::kBytes);
  auto info = c->Upload(Room());
  ASSERT_TRUE(info.ok()) << info.status();
  std::string rays = RoomRays(*info, 2000, 9);
  auto want = c->Occluded(info->scene_id(), rays);
  ASSERT_TRUE(want.ok());
  auto victim = client::SharedRegion::Create(c->stub(), {}, 1 << 20);
  ASSERT_TRUE(victim.ok()) << victim.status();
  std::memset((*victim)->data(), 0x5a, (*victim)->size());
  // The attacker binary must be reachable by uid 65534: copy it to a directory it can read.
  std::string copy = "/tmp/srdh-shm-attacker-" + std::to_string(::getpid());
  ASSERT_EQ(Sh("cp " + std::string(attacker) + " " + copy + " && chmod 755 " + copy).code, 0);
  auto r = Sh("setpriv --reuid=65534 --regid=65534 --clear-groups " + copy + " " + server.Address() + " " + std::to_string(::getpid()) + " " +
              std::to_string((*victim)->fd()) + " " + std::to_string((*victim)->size()));
  ::unlink(copy.c_str());
  ASSERT_EQ(r.code, 0) << r.err << r.out;
  // The kernel refuses the attacker the victim's descriptor, and so does the server now.
  EXPECT_THAT(r.out, HasSubstr("open=Permission denied"));
  EXPECT_THAT(r.out, HasSubstr("named=3:RegisterRegion: pid and fd are not accepted"));  // INVALID_ARGUMENT
  EXPECT_THAT(r.out, HasSubstr("handoff=shm: the server refused the memfd: error: shared memory is only for processes of the server's user"));
  EXPECT_THAT(r.out, ::testing::Not(HasSubstr("registered r")));
  // Nothing of the victim's was written; its region answers as before.
  for (size_t i = client::SharedRegion::kBatchOffset; i < (*victim)->size(); i += 4093) ASSERT_EQ((*victim)->data()[i], 0x5a) << i;
  auto mine = OccludedInRegion(*c, **victim, {}, info->scene_id(), rays);
  ASSERT_TRUE(mine.ok()) << mine.status();
  EXPECT_EQ(*mine, want->occluded());
  auto stats = c->Stats();
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->shm().regions(), 1u);
}

}  // namespace
}  // namespace srdh
