// The store's memory budget in process (no server): scenes past --memory-budget-mib are
// evicted least recently used first, never one a caller holds, and load again on demand
// with their rays. Raw-triangle uploads of the same size, so that the budget can be set to
// hold two of them and not three.
#include <gtest/gtest.h>

#include <chrono>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "store/scene_store.h"
#include "test_env.h"

namespace srdh::service {
namespace {

using srdh::testing::TempDir;

constexpr uint32_t kTriangles = 2000;

/// `kTriangles` small random triangles in the unit cube, as a raw upload's two files.
std::pair<std::string, std::string> Cloud(uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0, 1);
  std::string pos, idx;
  for (uint32_t t = 0; t < kTriangles; ++t) {
    float x = u(rng), y = u(rng), z = u(rng);
    for (uint32_t k = 0; k < 3; ++k) {
      float p[3] = {x + 0.05f * u(rng), y + 0.05f * u(rng), z + 0.05f * u(rng)};
      pos.append(reinterpret_cast<const char*>(p), 12);
      uint32_t i = 3 * t + k;
      idx.append(reinterpret_cast<const char*>(&i), 4);
    }
  }
  return {pos, idx};
}

absl::StatusOr<std::shared_ptr<SceneEntry>> Upload(SceneStore& store, uint32_t seed) {
  absl::StatusOr<std::unique_ptr<PendingUpload>> up = store.StartUpload();
  if (!up.ok()) return up.status();
  auto [pos, idx] = Cloud(seed);
  if (absl::Status s = (*up)->BeginRaw(pos, idx, "cloud" + std::to_string(seed)); !s.ok()) return s;
  bool already = false;
  return store.Commit(std::move(*up), &already);
}

/// An upload that must succeed; its id (the entry is not kept: a held entry is never evicted).
std::string UploadId(SceneStore& store, uint32_t seed) {
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = Upload(store, seed);
  EXPECT_TRUE(e.ok()) << e.status();
  return e.ok() ? (*e)->id() : "";
}

uint64_t Bytes(const SceneEntry& e) { return SnapshotBytes(*e.Snapshot()) + e.LocalRaySetSize() * sizeof(Ray); }

/// Marks a scene used now, a little after the last one (LastUsed is a clock reading).
void Use(SceneStore& store, const std::string& id) {
  std::this_thread::sleep_for(std::chrono::milliseconds(3));
  ASSERT_TRUE(store.Get(id).ok());
}

class EvictionTest : public ::testing::Test {
 protected:
  void SetUp() override {
    // What one scene holds, measured in a store without a budget; the test's budget holds
    // two and half of a third (a scene's first estimate included), never three.
    SceneStore probe(dir_ / "probe", ServerLimits{}, {.replica = "probe"});
    ASSERT_TRUE(probe.Open().ok());
    uint64_t most = 0;
    for (uint32_t seed : {1, 2, 3, 4}) {
      absl::StatusOr<std::shared_ptr<SceneEntry>> e = Upload(probe, seed);
      ASSERT_TRUE(e.ok()) << e.status();
      most = std::max({most, Bytes(**e), EstimateFirstSnapshotBytes(*(*e)->Snapshot()->scene)});
    }
    one_ = most;
    limits_.memory_budget_bytes = 2 * one_ + one_ / 2;
  }
  SceneStore& Store() {
    if (!store_) {
      store_ = std::make_unique<SceneStore>(dir_ / "data", limits_, StoreOptions{.replica = "t"});
      EXPECT_TRUE(store_->Open().ok());
    }
    return *store_;
  }
  bool Resident(const std::string& id) { return Store().Find(id) != nullptr; }

  TempDir dir_;
  ServerLimits limits_;
  uint64_t one_ = 0;
  std::unique_ptr<SceneStore> store_;
};

TEST_F(EvictionTest, TheLeastRecentlyUsedSceneGoesFirstAndTheBudgetHolds) {
  SceneStore& store = Store();
  std::string a = UploadId(store, 1), b = UploadId(store, 2);
  ASSERT_TRUE(Resident(a) && Resident(b));
  EXPECT_EQ(store.Evictions(), 0u);
  Use(store, b);
  Use(store, a);  // b is now the least recently used
  std::string c = UploadId(store, 3);
  EXPECT_FALSE(Resident(b)) << "the least recently used scene is evicted";
  EXPECT_TRUE(Resident(a));
  EXPECT_TRUE(Resident(c));
  EXPECT_EQ(store.Evictions(), 1u) << "one eviction makes room for one scene";
  EXPECT_LE(store.MemoryInUse(), limits_.memory_budget_bytes);
  // Evicted, not deleted: still stored and listed, just not in memory.
  EXPECT_EQ(store.Stored(), 3u);
  EXPECT_TRUE(store.Has(b));
  for (const SceneStore::Listed& l : store.Catalog()) EXPECT_EQ(l.loaded == nullptr, l.id == b) << l.id;

  // Now a is the least recently used: the next scene evicts it, not c.
  Use(store, c);
  std::string d = UploadId(store, 4);
  EXPECT_FALSE(Resident(a));
  EXPECT_TRUE(Resident(c));
  EXPECT_TRUE(Resident(d));
  EXPECT_EQ(store.Evictions(), 2u);
  EXPECT_LE(store.MemoryInUse(), limits_.memory_budget_bytes);
}

TEST_F(EvictionTest, ASceneACallHoldsIsNeverEvicted) {
  SceneStore& store = Store();
  std::string a = UploadId(store, 1), b = UploadId(store, 2);
  absl::StatusOr<std::shared_ptr<SceneEntry>> held_a = store.Get(a);  // the least recently used, held
  ASSERT_TRUE(held_a.ok());
  Use(store, b);
  std::string c = UploadId(store, 3);
  EXPECT_TRUE(Resident(a)) << "held by a call: not a victim, however old";
  EXPECT_FALSE(Resident(b)) << "the least recently used of those no call holds";
  EXPECT_TRUE(Resident(c));

  // Every scene in memory held: nothing can make room, and the upload is refused whole.
  absl::StatusOr<std::shared_ptr<SceneEntry>> held_c = store.Get(c);
  ASSERT_TRUE(held_c.ok());
  absl::StatusOr<std::shared_ptr<SceneEntry>> d = Upload(store, 4);
  EXPECT_EQ(d.status().code(), absl::StatusCode::kResourceExhausted) << d.status();
  EXPECT_TRUE(Resident(a));
  EXPECT_TRUE(Resident(c));
  EXPECT_EQ(store.Evictions(), 1u);
  EXPECT_EQ(store.Stored(), 3u) << "a refused upload stores nothing";
  EXPECT_LE(store.MemoryInUse(), limits_.memory_budget_bytes);
}

TEST_F(EvictionTest, AnEvictedSceneLoadsAgainOnItsNextCallWithItsRays) {
  SceneStore& store = Store();
  std::string a = UploadId(store, 1), b = UploadId(store, 2);
  std::vector<Ray> rays(100);
  for (size_t i = 0; i < rays.size(); ++i) rays[i] = {{0.5f, 0.5f, -1}, 0, {0.001f * float(i), 0, 1}, 10};
  uint64_t version;
  {
    absl::StatusOr<std::shared_ptr<SceneEntry>> e = store.Get(a);
    ASSERT_TRUE(e.ok());
    ASSERT_TRUE((*e)->AddRays(rays, limits_.ray_set_cap).ok());  // in memory only: written at eviction
    version = (*e)->Snapshot()->version;
  }
  Use(store, b);
  std::string c = UploadId(store, 3);
  ASSERT_FALSE(Resident(a));
  const uint64_t loads = store.Loads();

  absl::StatusOr<std::shared_ptr<SceneEntry>> back = store.Get(a);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(store.Loads(), loads + 1) << "loaded from the store, not found in memory";
  EXPECT_EQ((*back)->Snapshot()->scene->TriangleCount(), kTriangles);
  EXPECT_EQ((*back)->Snapshot()->version, version);
  ASSERT_EQ((*back)->LocalRaySetSize(), rays.size()) << "the ray set part was written when the scene was evicted";
  std::vector<Ray> kept = (*back)->RaySetCopy();
  for (size_t i = 0; i < rays.size(); ++i) EXPECT_EQ(kept[i].dir.x, rays[i].dir.x) << i;
  // Room for it: the least recently used of the others (b) went.
  EXPECT_FALSE(Resident(b));
  EXPECT_TRUE(Resident(c));
  EXPECT_EQ(store.Evictions(), 2u);
  EXPECT_LE(store.MemoryInUse(), limits_.memory_budget_bytes);
}

TEST_F(EvictionTest, WithoutPreloadNothingLoadsUntilAsked) {
  std::string a, b;
  {
    SceneStore& store = Store();
    a = UploadId(store, 1), b = UploadId(store, 2);
    store_.reset();  // the replica's name is free again
  }
  SceneStore store(dir_ / "data", limits_, {.replica = "t", .preload = false});
  absl::StatusOr<size_t> loaded = store.Open();
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  EXPECT_EQ(*loaded, 0u);
  EXPECT_EQ(store.Stored(), 2u);
  EXPECT_TRUE(store.List().empty());
  EXPECT_EQ(store.Find(a), nullptr);
  absl::StatusOr<std::shared_ptr<SceneEntry>> e = store.Get(b);
  ASSERT_TRUE(e.ok()) << e.status();
  EXPECT_EQ((*e)->Snapshot()->scene->TriangleCount(), kTriangles);
  EXPECT_EQ(store.Loads(), 1u);
  EXPECT_EQ(store.Find(a), nullptr) << "only what was asked for";
}

}  // namespace
}  // namespace srdh::service
