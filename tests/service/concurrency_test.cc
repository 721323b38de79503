// The store, the rebuild manager, the stats and the snapshot swap under many threads, without
// gRPC, so that ThreadSanitizer can see all of it (deploy/sanitize.sh --tsan runs this).
// Readers query while rebuilds publish, rays stream in, other scenes are uploaded and
// deleted, and stats are read; every answer is checked against the SAH tree of the same
// snapshot, and versions only grow.
#include <gtest/gtest.h>

#include <atomic>
#include <random>
#include <thread>

#include "core/trace/trace.h"
#include "rebuild/rebuild.h"
#include "rebuild/rebuild_stats.h"
#include "store/scene_store.h"
#include "rpc/convert.h"
#include "rpc/srdh_service.h"
#include "rebuild/store_poller.h"
#include "core/bvh/tree_file.h"
#include "test_env.h"

namespace srdh::service {
namespace {

using srdh::testing::TempDir;

/// A raw-triangle upload of `tris` small random triangles in the unit cube.
std::shared_ptr<SceneEntry> UploadCloud(SceneStore& store, uint32_t tris, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0, 1);
  std::string pos, idx;
  for (uint32_t t = 0; t < tris; ++t) {
    float x = u(rng), y = u(rng), z = u(rng);
    for (uint32_t k = 0; k < 3; ++k) {
      float p[3] = {x + 0.05f * u(rng), y + 0.05f * u(rng), z + 0.05f * u(rng)};
      pos.append(reinterpret_cast<const char*>(p), 12);
      uint32_t i = 3 * t + k;
      idx.append(reinterpret_cast<const char*>(&i), 4);
    }
  }
  auto up = store.StartUpload();
  EXPECT_TRUE(up.ok()) << up.status();
  EXPECT_TRUE((*up)->BeginRaw(pos, idx, "cloud").ok());
  bool already = false;
  auto e = store.Commit(std::move(*up), &already);
  EXPECT_TRUE(e.ok()) << e.status();
  return e.ok() ? *e : nullptr;
}

std::vector<Ray> RandomRays(size_t n, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0, 1);
  std::vector<Ray> rays(n);
  for (Ray& r : rays) {
    r.org = {u(rng), u(rng), -0.5f};
    r.dir = {u(rng) - 0.5f, u(rng) - 0.5f, 1};
    r.tmin = 0;
    r.tmax = INFINITY;
  }
  return rays;
}

TEST(ConcurrencyTest, QueriesRebuildsRaysUploadsDeletesAndStatsAtOnce) {
  TempDir dir;
  ServerLimits limits;
  limits.ray_set_cap = 4096;
  SceneStore store(dir / "data", limits);
  ASSERT_TRUE(store.Open().ok());
  RebuildManager rebuilds(store, {.workers = 2, .build_threads = 1, .min_rays = 16});
  StatsReporter stats;
  AddStoreStats(stats, store, rebuilds);
  SrdhService service(store, rebuilds, stats, {.threads = 1, .learning = {.rebuild = {.auto_rebuild = false}}});
  std::shared_ptr<SceneEntry> main = UploadCloud(store, 2000, 1);
  ASSERT_TRUE(main);
  ASSERT_TRUE(main->AddRaysDurably(RandomRays(1024, 2), limits.ray_set_cap).ok());

  std::atomic<bool> stop{false};
  std::atomic<uint64_t> queries{0}, wrong{0}, version_went_back{0}, published{0}, stats_reads{0}, churned{0};
  std::vector<std::thread> threads;
  for (int q = 0; q < 3; ++q) {
    threads.emplace_back([&, q] {
      std::vector<Ray> rays = RandomRays(256, 100 + q);
      std::vector<uint8_t> sah(rays.size()), srdh(rays.size());
      uint64_t last_version = 0;
      while (!stop) {
        std::shared_ptr<const SceneSnapshot> snap = main->Snapshot();
        if (snap->version < last_version) ++version_went_back;
        last_version = snap->version;
        TraceOccluded(*snap->sah, *snap->scene, rays, {.threads = 1}, sah.data());
        if (snap->srdh) {
          TraceOccluded(*snap->srdh, *snap->scene, rays, {.kernel = Kernel::kStored, .threads = 1}, srdh.data());
          wrong += sah != srdh;
        }
        snap->stats->of(TreeId::kSah).Record(rays.size(), 0, 0, 1000);
        main->AddRays({rays.data(), 8}, limits.ray_set_cap).IgnoreError();  // sampled traffic
        ++queries;
      }
    });
  }
  threads.emplace_back([&] {  // rebuilds, one after another and superseding each other
    while (!stop) {
      auto job = rebuilds.Start(main);
      if (!job.ok()) continue;
      for (uint64_t seen = UINT64_MAX;;) {
        auto s = rebuilds.Wait(*job, seen, std::chrono::steady_clock::now() + std::chrono::milliseconds(50));
        if (!s.ok() || s->Final()) {
          if (s.ok() && s->phase == 4) ++published;
          break;
        }
        seen = s->seq;
      }
    }
  });
  threads.emplace_back([&] {  // representative rays, durably, and the sampled set persisted
    uint32_t seed = 1000;
    while (!stop) {
      EXPECT_TRUE(main->AddRaysDurably(RandomRays(64, seed++), limits.ray_set_cap).ok());
      EXPECT_TRUE(main->PersistRaySet().ok());
    }
  });
  threads.emplace_back([&] {  // other scenes come and go, with rays and rebuilds of their own
    uint32_t seed = 5000;
    while (!stop) {
      std::shared_ptr<SceneEntry> e = UploadCloud(store, 300, seed++);
      if (!e) break;
      e->AddRaysDurably(RandomRays(64, seed), limits.ray_set_cap).IgnoreError();
      rebuilds.Start(e).IgnoreError();
      EXPECT_TRUE(store.Delete(e->id()).ok());
      rebuilds.CancelScene(e->id());
      EXPECT_FALSE(e->AddRays(RandomRays(4, seed), limits.ray_set_cap).ok());  // NOT_FOUND once deleted
      ++churned;
    }
  });
  threads.emplace_back([&] {  // dashboards
    while (!stop) {
      v1::GetStatsResponse r;
      ToProto(stats.Report(), &r);
      for (const auto& s : r.scenes()) EXPECT_LE(s.trees_size(), 3 * static_cast<int>(kStatsVersionsKept));
      store.MemoryInUse();
      ++stats_reads;
    }
  });
  std::this_thread::sleep_for(std::chrono::seconds(std::getenv("SRDH_STRESS_SECONDS") ? std::atoi(std::getenv("SRDH_STRESS_SECONDS")) : 4));
  stop = true;
  for (auto& t : threads) t.join();
  rebuilds.Stop();
  EXPECT_EQ(wrong.load(), 0u) << "SRDH answers differed from the SAH tree's on the same snapshot";
  EXPECT_EQ(version_went_back.load(), 0u);
  EXPECT_GT(queries.load(), 10u);
  EXPECT_GT(published.load(), 0u);
  EXPECT_GT(churned.load(), 0u);
  EXPECT_GT(stats_reads.load(), 0u);
  EXPECT_EQ(store.List().size(), 1u);
  std::printf("%llu queries, %llu rebuilds published, %llu scenes uploaded and deleted, %llu stats reads\n",
              (unsigned long long)queries, (unsigned long long)published, (unsigned long long)churned,
              (unsigned long long)stats_reads);
}

// Two replicas in one process over one data directory (each its own store, rebuild manager
// and poller), so that ThreadSanitizer sees the shared-store paths too: both rebuild the same
// scene at once (one at a time under the lease), both answer it, and the second, on a small
// memory budget, loads and evicts other scenes all the while. Answers are checked against
// the SAH tree of the same snapshot, and no reader sees a version go back.
TEST(ConcurrencyTest, TwoReplicasOverOneStoreRebuildAnswerLoadAndEvictAtOnce) {
  TempDir dir;
  ServerLimits limits;
  limits.ray_set_cap = 2048;
  SceneStore a(dir / "data", limits, {.replica = "a"});
  ASSERT_TRUE(a.Open().ok());
  std::shared_ptr<SceneEntry> main = UploadCloud(a, 2000, 1);
  ASSERT_TRUE(main);
  std::vector<std::string> others;
  for (uint32_t i = 0; i < 3; ++i) others.push_back(UploadCloud(a, 1500, 10 + i)->id());
  // b holds about two of the four scenes.
  ServerLimits small = limits;
  small.memory_budget_bytes = 5 * SnapshotBytes(*main->Snapshot()) / 2;
  SceneStore b(dir / "data", small, {.replica = "b"});
  ASSERT_TRUE(b.Open().ok());
  RebuildManager ra(a, {.workers = 1, .build_threads = 1, .min_rays = 16}), rb(b, {.workers = 1, .build_threads = 1, .min_rays = 16});
  StorePoller pa(a, ra, 0.05), pb(b, rb, 0.05);
  ASSERT_TRUE(main->AddRaysDurably(RandomRays(512, 2), limits.ray_set_cap).ok());

  std::atomic<bool> stop{false};
  std::atomic<uint64_t> queries{0}, wrong{0}, went_back{0}, published{0}, loads{0};
  std::vector<std::thread> threads;
  for (SceneStore* store : {&a, &b})
    threads.emplace_back([&, store] {  // a reader on each replica
      std::vector<Ray> rays = RandomRays(128, 7);
      std::vector<uint8_t> sah(rays.size()), srdh(rays.size());
      uint64_t last = 0;
      while (!stop) {
        auto e = store->Get(main->id());
        if (!e.ok()) continue;  // b may be between an eviction and a reload of it
        std::shared_ptr<const SceneSnapshot> snap = (*e)->Snapshot();
        went_back += snap->version < last;
        last = snap->version;
        TraceOccluded(*snap->sah, *snap->scene, rays, {.threads = 1}, sah.data());
        if (snap->srdh) {
          TraceOccluded(*snap->srdh, *snap->scene, rays, {.kernel = Kernel::kStored, .threads = 1}, srdh.data());
          wrong += sah != srdh;
        }
        (*e)->AddRays({rays.data(), 4}, limits.ray_set_cap).IgnoreError();
        ++queries;
      }
    });
  for (auto* pair : {&ra, &rb})
    threads.emplace_back([&, pair] {  // rebuilds asked of both replicas
      SceneStore& store = pair == &ra ? a : b;
      while (!stop) {
        auto e = store.Get(main->id());
        if (!e.ok()) continue;
        auto job = pair->Start(*e);
        if (!job.ok()) continue;
        for (uint64_t seen = UINT64_MAX;;) {
          auto st = pair->Wait(*job, seen, std::chrono::steady_clock::now() + std::chrono::milliseconds(50));
          if (!st.ok() || st->Final()) {
            if (st.ok() && st->phase == 4) ++published;
            break;
          }
          seen = st->seq;
        }
      }
    });
  for (size_t start : {0, 1})
    threads.emplace_back([&, start] {  // b's other scenes, two loaders at once, evicted under its budget
      for (size_t i = start; !stop; ++i) {
        auto e = b.Get(others[i % others.size()]);
        if (e.ok()) ++loads;
      }
    });
  std::this_thread::sleep_for(std::chrono::seconds(std::getenv("SRDH_STRESS_SECONDS") ? std::atoi(std::getenv("SRDH_STRESS_SECONDS")) : 4));
  stop = true;
  for (auto& t : threads) t.join();
  pa.Stop(), pb.Stop();
  ra.Stop(), rb.Stop();
  EXPECT_EQ(wrong.load(), 0u);
  EXPECT_EQ(went_back.load(), 0u);
  EXPECT_GT(published.load(), 1u);
  EXPECT_GT(b.Evictions(), 0u) << "b's budget holds fewer scenes than it was asked for";
  // Both serve the newest stored version once they have polled.
  pa.PollOnce(), pb.PollOnce();
  absl::StatusOr<uint64_t> stored = ReadTreeFileVersion(main->dir() + "/" + kTreeFile);
  ASSERT_TRUE(stored.ok());
  EXPECT_EQ((*a.Get(main->id()))->Snapshot()->version, *stored);
  EXPECT_EQ((*b.Get(main->id()))->Snapshot()->version, *stored);
  std::printf("%llu queries, %llu rebuilds published across two replicas, up to v%llu, %llu loads on b with %llu evictions\n",
              (unsigned long long)queries, (unsigned long long)published, (unsigned long long)*stored, (unsigned long long)loads,
              (unsigned long long)b.Evictions());
}

}  // namespace
}  // namespace srdh::service
