// Replicas over one shared store: three srdh-server processes on loopback, one
// --data-dir, each its own --replica-name. A scene uploaded through one is answered by all
// within the poll interval; rays submitted through a second and a rebuild asked of a third
// make one tree that all three serve; a replica killed -9 while it holds a scene's rebuild
// lease leaves the rebuild to another, which takes the lease over and finishes it, while a
// client across the replicas sees no failed call. A small --memory-budget-mib evicts scenes
// and reloads them on demand.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <csignal>
#include <filesystem>
#include <fstream>
#include <map>
#include <thread>
#include <cstring>

#include "client/client.h"
#include "closed_meshes.h"
#include "ref_fixture.h"
#include "query_load.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

namespace fs = std::filesystem;
namespace v1 = srdh::v1;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;
using Clock = std::chrono::steady_clock;

std::vector<uint8_t> Unpack(const v1::OccludedResponse& r) {
  std::vector<uint8_t> out(r.ray_count());
  for (size_t i = 0; i < out.size(); ++i) out[i] = client::Bit(r.occluded(), i);
  return out;
}

/// Waits up to `seconds` for `ok`; returns the seconds it took, or -1.
template <class F>
double WaitFor(double seconds, F ok) {
  auto t0 = Clock::now();
  while (std::chrono::duration<double>(Clock::now() - t0).count() < seconds) {
    if (ok()) return std::chrono::duration<double>(Clock::now() - t0).count();
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return -1;
}

bool Lists(client::Client& c, const std::string& id) {
  auto l = c.ListScenes();
  if (!l.ok()) return false;
  for (const auto& s : *l)
    if (s.scene_id() == id) return true;
  return false;
}

uint64_t Version(client::Client& c, const std::string& id) {
  auto s = c.GetScene(id);
  return s.ok() ? s->version() : 0;
}

std::string Text(const std::string& path) {
  std::ifstream in(path);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

constexpr double kPoll = 0.3;  // --poll-seconds of the replicas

struct Replicas {
  TempDir dir;
  std::string data = dir / "data";
  std::vector<std::unique_ptr<ServerProcess>> r;
  std::vector<std::unique_ptr<client::Client>> c;
  explicit Replicas(int n, std::vector<std::string> extra = {}) {
    for (int i = 0; i < n; ++i) {
      std::vector<std::string> flags = {"--auto-rebuild", "false", "--poll-seconds", std::to_string(kPoll), "--replica-name", "r" + std::to_string(i),
                                        "--threads", "1", "--sample-traffic", "0"};  // ray sets counted exactly
      flags.insert(flags.end(), extra.begin(), extra.end());
      r.push_back(std::make_unique<ServerProcess>(data, flags, dir / ("r" + std::to_string(i))));
      c.push_back(std::make_unique<client::Client>(r.back()->Address()));
    }
  }
  std::string Target() const {
    std::string t;
    for (const auto& p : r) t += (t.empty() ? "" : ",") + p->Address();
    return t;
  }
};

TEST(SharedStoreTest, AnUploadThroughOneIsAnsweredByAllAndARebuildReachesAll) {
  Replicas rs(3);
  const testing::RefFixture& room = testing::LoadRefFixture("room");
  auto info = rs.c[0]->Upload(room.dir);
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  // Every replica lists and answers the scene within the poll interval (and a little).
  for (int i = 1; i < 3; ++i) {
    double t = WaitFor(10, [&] { return Lists(*rs.c[i], id); });
    ASSERT_GE(t, 0) << "replica r" << i << " never listed the scene\n" << rs.r[i]->Log();
    EXPECT_LT(t, kPoll + 2.0) << "r" << i << " took " << t << " s";
    auto r = rs.c[i]->Occluded(id, room.RayBytes(), v1::TREE_SAH);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(room.WrongAnswers(Unpack(*r)), 0u) << "r" << i;
  }
  // Rays through r1, a rebuild asked of r2: r2's job trains on r1's part of the ray set.
  const std::string rays = room.RayBytes().substr(0, 512 * 32);
  auto sub = rs.c[1]->SubmitRays(id, rays);
  ASSERT_TRUE(sub.ok()) << sub.status();
  EXPECT_TRUE(fs::exists(rs.data + "/scenes/" + id + "/rays/r1.rays"));
  auto job = rs.c[2]->Rebuild(id);
  ASSERT_TRUE(job.ok()) << job.status() << "\n" << rs.r[2]->Log();
  auto done = rs.c[2]->WatchRebuild(*job, nullptr);
  ASSERT_TRUE(done.ok()) << done.status();
  ASSERT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
  EXPECT_EQ(done->ray_set_size(), 512u) << "r1's rays, merged into r2's rebuild";
  EXPECT_EQ(done->replica(), "r2");
  EXPECT_EQ(done->version(), 2u);
  EXPECT_FALSE(fs::exists(rs.data + "/scenes/" + id + "/rebuild.wanted")) << "a finished rebuild is no longer wanted";
  // All three serve v2, from the stored tree, and answer right on it.
  for (int i = 0; i < 3; ++i) {
    double t = WaitFor(10, [&] { return Version(*rs.c[i], id) == 2; });
    EXPECT_GE(t, 0) << "r" << i << " never served v2\n" << rs.r[i]->Log();
    auto s = rs.c[i]->GetScene(id);
    ASSERT_TRUE(s.ok());
    EXPECT_TRUE(s->has_srdh());
    EXPECT_EQ(s->ray_set_size(), 512u) << "r" << i << " counts the merged ray set";
    auto r = rs.c[i]->Occluded(id, room.RayBytes(), v1::TREE_SRDH);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(room.WrongAnswers(Unpack(*r)), 0u) << "r" << i;
  }
  // Two rebuilds asked of two replicas at once: one at a time (the lease), versions strictly
  // increasing, and the later one either builds v4 or finds v3 built after its request.
  ASSERT_TRUE(rs.c[0]->SubmitRays(id, room.RayBytes().substr(512 * 32, 256 * 32)).ok());
  auto a = rs.c[0]->Rebuild(id), b = rs.c[1]->Rebuild(id);
  ASSERT_TRUE(a.ok() && b.ok());
  auto da = rs.c[0]->WatchRebuild(*a, nullptr), db = rs.c[1]->WatchRebuild(*b, nullptr);
  ASSERT_TRUE(da.ok() && db.ok());
  EXPECT_EQ(da->phase(), v1::PHASE_DONE) << da->error();
  EXPECT_EQ(db->phase(), v1::PHASE_DONE) << db->error();
  EXPECT_EQ(da->ray_set_size() + db->ray_set_size() > 0, true);
  std::set<uint64_t> versions = {da->version(), db->version()};
  EXPECT_TRUE(versions == std::set<uint64_t>({3, 4}) || versions == std::set<uint64_t>({3})) << da->version() << " " << db->version();
  for (int i = 0; i < 3; ++i) EXPECT_GE(WaitFor(10, [&] { return Version(*rs.c[i], id) == *versions.rbegin(); }), 0) << "r" << i;
  // A delete through one reaches the others at their next poll.
  ASSERT_TRUE(rs.c[1]->DeleteScene(id).ok());
  for (int i = 0; i < 3; ++i) {
    EXPECT_GE(WaitFor(10, [&] { return !Lists(*rs.c[i], id); }), 0) << "r" << i << " still lists the deleted scene";
    EXPECT_EQ(rs.c[i]->GetScene(id).status().code(), absl::StatusCode::kNotFound);
  }
}

TEST(SharedStoreTest, AReplicaKilledHoldingTheLeaseLeavesItsRebuildToAnother) {
  Replicas rs(3);
  const testing::RefFixture& room = testing::LoadRefFixture("room");
  auto small = rs.c[0]->Upload(room.dir);
  ASSERT_TRUE(small.ok()) << small.status();
  // A scene whose rebuild lasts long enough to be killed in: a cube of 6 x 90 x 90 quads,
  // and 65536 rays from inside it.
  TempDir obj;
  Scene cube = testing::Place(testing::TiledCube(90), 1.0, 0.0);
  testing::WriteText(obj / "cube.obj", testing::ObjText(cube));
  auto big = rs.c[0]->Upload(obj / "cube.obj");
  ASSERT_TRUE(big.ok()) << big.status();
  const std::string id = big->scene_id(), dir = rs.data + "/scenes/" + id;
  std::vector<Ray> inside = testing::RaysFromInside(cube, 1.0, 0.0, 7);
  inside.resize(std::min<size_t>(inside.size(), 65536));
  ASSERT_TRUE(rs.c[0]->SubmitRays(id, std::string(reinterpret_cast<const char*>(inside.data()), inside.size() * sizeof(Ray))).ok());
  for (int i = 1; i < 3; ++i) ASSERT_GE(WaitFor(20, [&] { return Lists(*rs.c[i], id); }), 0);

  // Queries across the three replicas throughout.
  client::Client many(rs.Target());
  testing::QueryLoad load(many, small->scene_id(), room.RayBytes().substr(0, 256 * 32));

  auto job = rs.c[0]->Rebuild(id);
  ASSERT_TRUE(job.ok()) << job.status();
  std::string holder_before;
  int phase_at_kill = -1;
  rs.c[0]->WatchRebuild(*job, [&](const v1::RebuildStatus& s) {
    if (phase_at_kill < 0 && s.phase() >= v1::PHASE_ALL_HITS && s.phase() < v1::PHASE_DONE) {
      holder_before = Text(dir + "/rebuild.lease");
      phase_at_kill = s.phase();
      rs.r[0]->Stop(SIGKILL);
    }
  }).IgnoreError();  // the stream ends with the replica
  ASSERT_GE(phase_at_kill, v1::PHASE_ALL_HITS) << "r0's rebuild ended before it could be killed; make the scene larger";
  EXPECT_THAT(holder_before, ::testing::HasSubstr("replica r0")) << "r0 held the lease while it built";
  EXPECT_TRUE(fs::exists(dir + "/rebuild.wanted")) << "r0 died before it answered its request";

  // Another replica takes the request over: v2 is built and served by both survivors.
  double t = WaitFor(120, [&] { return Version(*rs.c[1], id) == 2 && Version(*rs.c[2], id) == 2; });
  EXPECT_GE(t, 0) << "no replica took the rebuild over\nr1:\n" << rs.r[1]->Log() << "\nr2:\n" << rs.r[2]->Log();
  std::string holder_after = Text(dir + "/rebuild.lease");
  EXPECT_THAT(holder_after, ::testing::AnyOf(::testing::HasSubstr("replica r1"), ::testing::HasSubstr("replica r2")));
  EXPECT_FALSE(fs::exists(dir + "/rebuild.wanted"));
  EXPECT_THAT(rs.r[1]->Log() + rs.r[2]->Log(), ::testing::HasSubstr("taking over a rebuild"));
  auto r = rs.c[1]->Occluded(id, std::string(reinterpret_cast<const char*>(inside.data()), 4096 * sizeof(Ray)), v1::TREE_SRDH);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->occluded_count(), 4096u) << "rays from inside a closed cube are all occluded";

  load.Stop();
  EXPECT_GT(load.done(), 20);
  EXPECT_EQ(load.failed(), 0) << "retries on UNAVAILABLE hide the dead replica";
  std::printf("takeover after %.1f s; %d calls across the replicas, %d failed\n", t, load.done(), load.failed());
}

TEST(SharedStoreTest, TwoServersWithOneReplicaNameInOneDirectoryAreRefused) {
  TempDir dir;
  ServerProcess first(dir / "data", {"--replica-name", "same"});
  // A second server's output and exit status (it must exit, refusing).
  auto second = [&](const std::string& name, int* rc) {
    auto r = srdh::testing::Sh(std::string(std::getenv("SRDH_SERVER_BIN")) + " --listen 127.0.0.1:0 --data-dir " + dir / "data" + " --replica-name " + name);
    *rc = r.code;
    return r.all();
  };
  int rc = 0;
  EXPECT_THAT(second("same", &rc), ::testing::HasSubstr("replica name 'same' is in use"));
  EXPECT_NE(rc, 0);
  EXPECT_TRUE(client::Client(first.Address()).ListScenes().ok()) << "the first goes on";
  // A bad name is refused before it touches the directory.
  EXPECT_THAT(second("../x", &rc), ::testing::HasSubstr("--replica-name '../x'"));
  EXPECT_NE(rc, 0);
}

TEST(SharedStoreTest, ScenesPastTheMemoryBudgetAreEvictedAndReloadOnDemand) {
  TempDir dir;
  // Three scenes of 49,152 triangles each; a budget for two and a half, from what one holds.
  std::vector<Scene> cubes;
  for (int i = 0; i < 3; ++i) {
    cubes.push_back(testing::Place(testing::TiledCube(64), 1.0 + i, 0.0));
    testing::WriteText(dir / ("cube" + std::to_string(i) + ".obj"), testing::ObjText(cubes.back()));
  }
  uint64_t one = 0;
  {
    ServerProcess probe(dir / "probe", {"--poll-seconds", "0"});
    auto m = client::Client(probe.Address()).Upload(dir / "cube0.obj");
    ASSERT_TRUE(m.ok()) << m.status();
    one = m->memory_bytes();
    std::printf("one cube holds %llu bytes\n", (unsigned long long)one);
  }
  // Room for two held, not three, and for parsing one (the OBJ loader asks for 8 bytes per
  // byte of text before it parses).
  const double bytes = std::max(2.6 * double(one), 8.8 * double(fs::file_size(dir / "cube0.obj")));
  ASSERT_LT(bytes, 3.0 * double(one)) << "the cubes no longer fit the test's arithmetic";
  const std::string budget = std::to_string(static_cast<uint64_t>(std::ceil(bytes / (1 << 20))));
  ServerProcess server(dir / "data", {"--memory-budget-mib", budget, "--poll-seconds", "0", "--auto-rebuild", "false", "--sample-traffic", "0"});
  client::Client c(server.Address());
  std::vector<std::string> ids;
  for (int i = 0; i < 3; ++i) {
    auto info = c.Upload(dir / ("cube" + std::to_string(i) + ".obj"));
    ASSERT_TRUE(info.ok()) << info.status();
    ids.push_back(info->scene_id());
  }
  auto list = c.ListScenes();
  ASSERT_TRUE(list.ok());
  ASSERT_EQ(list->size(), 3u) << "every stored scene is listed, resident or not";
  int resident = 0;
  for (const auto& s : *list) resident += s.resident();
  EXPECT_LT(resident, 3) << "the budget holds fewer than three";
  EXPECT_THAT(server.Log(), ::testing::HasSubstr("evicted"));
  // Each answers when asked, in any order, reloading what was evicted.
  for (int round = 0; round < 2; ++round)
    for (int i : {0, 1, 2, 0}) {
      std::vector<Ray> rays = testing::RaysFromInside(cubes[i], 1.0 + i, 0.0, i);
      rays.resize(1024);
      auto r = c.Occluded(ids[i], std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray)), v1::TREE_SAH);
      ASSERT_TRUE(r.ok()) << r.status();
      EXPECT_EQ(r->occluded_count(), 1024u) << "scene " << i;
    }
  EXPECT_THAT(server.Log(), ::testing::HasSubstr("loaded in"));
  // Rays submitted to a scene survive its eviction.
  std::vector<Ray> rays = testing::RaysFromInside(cubes[0], 1.0, 0.0, 9);
  rays.resize(300);
  ASSERT_TRUE(c.SubmitRays(ids[0], std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray))).ok());
  for (int i : {1, 2}) ASSERT_TRUE(c.GetScene(ids[i]).ok());  // scene 0 is the least recently used now
  auto s = c.GetScene(ids[0]);
  ASSERT_TRUE(s.ok());
  EXPECT_EQ(s->ray_set_size(), 300u);
  // With --preload false, a restart loads nothing until asked.
  server.Stop(SIGTERM);
  ServerProcess lazy(dir / "data", {"--memory-budget-mib", budget, "--preload", "false", "--poll-seconds", "0"});
  client::Client cl(lazy.Address());
  auto l2 = cl.ListScenes();
  ASSERT_TRUE(l2.ok());
  EXPECT_EQ(l2->size(), 3u);
  for (const auto& x : *l2) EXPECT_FALSE(x.resident());
  EXPECT_TRUE(cl.GetScene(ids[2]).ok());
  EXPECT_THAT(lazy.Log(), ::testing::HasSubstr("0 of 3 stored scenes loaded"));
}


TEST(SharedStoreTest, ADeleteAndAReuploadWithinOnePollAreSeenByEveryReplicaAsBoth) {
  // Polls far apart: everything below happens between two polls of r1.
  TempDir dir;
  std::string data = dir / "data";
  auto flags = [](const char* name) {
    return std::vector<std::string>{"--auto-rebuild", "false", "--poll-seconds", "60", "--replica-name", name, "--threads", "1"};
  };
  ServerProcess r0(data, flags("r0"), dir / "r0"), r1(data, flags("r1"), dir / "r1");
  client::Client c0(r0.Address()), c1(r1.Address());
  const testing::RefFixture& room = testing::LoadRefFixture("room");
  auto info = c0.Upload(room.dir);
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id();
  // r1 loads it on its first query, takes 1024 rays, and builds v2.
  ASSERT_TRUE(c1.SubmitRays(id, room.RayBytes().substr(0, 1024 * 32)).ok());
  auto job = c1.Rebuild(id);
  ASSERT_TRUE(job.ok()) << job.status();
  auto done = c1.WatchRebuild(*job, nullptr);
  ASSERT_TRUE(done.ok() && done->phase() == v1::PHASE_DONE) << (done.ok() ? done->error() : done.status().ToString());
  ASSERT_EQ(Version(c1, id), 2u);
  // r0 deletes it and stores the same content again before r1 polls.
  ASSERT_TRUE(c0.DeleteScene(id).ok());
  auto again = c0.Upload(room.dir);
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_EQ(again->scene_id(), id);
  EXPECT_FALSE(again->already_stored());
  EXPECT_GT(again->version(), 2u) << "the new upload's first version must not name a tree the deleted one served";
  // r1 sees both: it serves the new upload (no tree, no rays), not the deleted scene's v2.
  auto s1 = c1.GetScene(id);
  ASSERT_TRUE(s1.ok()) << s1.status();
  EXPECT_EQ(s1->version(), again->version());
  EXPECT_FALSE(s1->has_srdh()) << "r1 still serves the deleted scene's SRDH tree";
  EXPECT_EQ(s1->ray_set_size(), 0u) << "r1 still holds the deleted scene's rays";
  // Rays sent through r1 go into the new scene alone.
  ASSERT_TRUE(c1.SubmitRays(id, room.RayBytes().substr(0, 16 * 32)).ok());
  EXPECT_EQ(fs::file_size(data + "/scenes/" + id + "/rays/r1.rays"), 16u * 32) << "the deleted scene's rays were written into the new one";
  // Versions only go up, and one version names one tree on every replica.
  auto job2 = c0.Rebuild(id);
  ASSERT_TRUE(job2.ok()) << job2.status();
  auto done2 = c0.WatchRebuild(*job2, nullptr);
  ASSERT_TRUE(done2.ok() && done2->phase() == v1::PHASE_DONE);
  EXPECT_GT(done2->version(), again->version());
  EXPECT_EQ(done2->ray_set_size(), 16u);
  // A restart keeps it so.
  r1.Restart();
  client::Client c1b(r1.Address());
  EXPECT_GE(WaitFor(10, [&] { return Version(c1b, id) == done2->version(); }), 0) << r1.Log();
  auto s1b = c1b.GetScene(id);
  ASSERT_TRUE(s1b.ok());
  EXPECT_EQ(s1b->ray_set_size(), 16u);
}

TEST(SharedStoreTest, RaysRacingADeleteOnAnotherReplicaAreAnsweredNotFound) {
  Replicas rs(2);
  std::string pos(12 * 4, '\0'), idx(12, '\0');
  float p[12] = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0};
  uint32_t t[3] = {0, 1, 2};
  std::memcpy(pos.data(), p, sizeof p);
  std::memcpy(idx.data(), t, sizeof t);
  std::string rays;
  for (int i = 0; i < 64; ++i) {
    float r[8] = {0.2f, 0.2f, 1, 0, 0, 0, -1, INFINITY};
    rays.append(reinterpret_cast<const char*>(r), 32);
  }
  std::map<int, int> codes;
  for (int cycle = 0; cycle < 60; ++cycle) {
    auto info = rs.c[0]->UploadRaw(pos, idx, "race");
    ASSERT_TRUE(info.ok()) << info.status();
    ASSERT_TRUE(rs.c[1]->SubmitRays(info->scene_id(), rays).ok());
    std::atomic<bool> stop{false};
    std::thread sender([&] {
      while (!stop) {
        auto r = rs.c[1]->SubmitRays(info->scene_id(), rays);
        ++codes[static_cast<int>(r.status().code())];
        if (r.status().code() == absl::StatusCode::kNotFound) break;
        EXPECT_TRUE(r.ok()) << r.status();
      }
    });
    std::this_thread::sleep_for(std::chrono::milliseconds(5 + cycle % 7));
    ASSERT_TRUE(rs.c[0]->DeleteScene(info->scene_id()).ok());
    stop = true;
    sender.join();
  }
  for (auto [code, n] : codes)
    EXPECT_TRUE(code == 0 || code == static_cast<int>(absl::StatusCode::kNotFound)) << n << " calls answered code " << code;
  std::printf("SubmitRays racing deletes: %d OK, %d NOT_FOUND\n", codes[0], codes[static_cast<int>(absl::StatusCode::kNotFound)]);
}

}  // namespace
}  // namespace srdh
