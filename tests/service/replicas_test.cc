// Clients across replicas: one client target naming three srdh-server replicas on loopback
// spreads its calls over all of them (gRPC's round_robin), and when one replica is killed -9
// during a stream of queries, the client goes on with no failed call (the service config's
// retry policy for UNAVAILABLE). Each replica has its own data directory here: the scene is
// uploaded to each (the same content id); a shared store is shared_store_test's.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <atomic>
#include <set>
#include <csignal>
#include <thread>

#include "client/client.h"
#include "ref_fixture.h"
#include "query_load.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

using srdh::testing::ServerProcess;
using srdh::testing::TempDir;
namespace v1 = srdh::v1;

uint64_t Queries(client::Client& c, const std::string& id) {
  auto st = c.Stats(id);
  EXPECT_TRUE(st.ok()) << st.status();
  uint64_t n = 0;
  if (st.ok())
    for (const auto& t : st->scenes(0).trees()) n += t.queries();
  return n;
}

TEST(ReplicasTest, RoundRobinOverThreeAndNoFailedCallWhenOneDies) {
  TempDir dir;
  std::vector<std::unique_ptr<ServerProcess>> replicas;
  for (int i = 0; i < 3; ++i)
    replicas.push_back(std::make_unique<ServerProcess>(dir / ("r" + std::to_string(i)), std::vector<std::string>{"--auto-rebuild", "false"}));
  std::string room = srdh::testing::BundledScenes() + "/room", id;
  std::string target;
  for (auto& r : replicas) {
    client::Client one(r->Address());
    auto info = one.Upload(room);
    ASSERT_TRUE(info.ok()) << info.status();
    id = info->scene_id();
    target += (target.empty() ? "" : ",") + r->Address();
  }
  EXPECT_EQ(client::ChannelTarget(target), "ipv4:" + target);
  // Rebuild ids never collide across replicas: each replica's first job is rb-<its tag>-1.
  std::set<std::string> jobs;
  for (int i = 0; i < 2; ++i) {
    client::Client one(replicas[i]->Address());
    ASSERT_TRUE(one.SubmitRays(id, srdh::testing::LoadRefFixture("room").RayBytes().substr(0, 64 * 32)).ok());
    auto job = one.Rebuild(id);
    ASSERT_TRUE(job.ok()) << job.status();
    EXPECT_THAT(*job, ::testing::MatchesRegex("rb-[0-9a-f]{12}-1"));
    jobs.insert(*job);
    ASSERT_TRUE(one.WatchRebuild(*job, nullptr).ok());
  }
  EXPECT_EQ(jobs.size(), 2u) << "two replicas, two different job ids";
  const std::string rays = srdh::testing::LoadRefFixture("room").RayBytes().substr(0, 256 * 32);
  client::Client many(target);
  for (int i = 0; i < 30; ++i) ASSERT_TRUE(many.Occluded(id, rays, v1::TREE_SAH).ok());
  for (auto& r : replicas) {
    client::Client one(r->Address());
    EXPECT_GE(Queries(one, id), 5u) << r->Address() << ": round_robin reaches every replica";
  }
  // Queries from two threads while replica 1 is killed -9.
  srdh::testing::QueryLoad load(many, id, rays);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  int before = load.done();
  replicas[1]->Stop(SIGKILL);
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));
  load.Stop();
  EXPECT_GT(load.done(), before + 20) << "the load went on after the kill";
  EXPECT_EQ(load.failed(), 0) << "retries on UNAVAILABLE hide the dead replica";
  std::printf("%d calls across 3 replicas, one killed -9 mid-stream: %d failed\n", load.done(), load.failed());
}

}  // namespace
}  // namespace srdh
