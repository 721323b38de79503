// The embedded library (client/local_tracer.h) on the bundled room: its answers are the
// engine's on the same snapshot and Embree's robust ones, before and after the background
// rebuild swaps; calls of many blocks, on the tracer's threads or a caller's pool (one that
// flushes denormals too), bad rays named or skipped; a rebuild by drift; queries from several
// threads across the swap; hostile input; and no thread left behind by a thousand tracers.
#include <gtest/gtest.h>

#include <dirent.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <fstream>
#include <functional>
#include <limits>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "client/local_tracer.h"
#include "core/bvh/sah_builder.h"
#include "core/device/embree_device.h"
#include "core/embree/embree_scene.h"
#include "core/scene/loaders.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "engine/intersect.h"
#include "engine/query_engine.h"
#include "test_env.h"

namespace srdh {
namespace {

using namespace std::chrono_literals;

struct Room {
  Scene scene;            ///< world coordinates, as loaded
  std::vector<Ray> rays;  ///< 32x32 view shadow rays
  std::vector<uint8_t> embree;  ///< Embree's robust answers
};

const Room& TheRoom() {
  static const Room room = [] {
    Room r;
    const std::string dir = testing::BundledScenes() + "/room";
    r.scene = *LoadScene(dir);
    Bvh sah = *BuildSahBvh(r.scene);
    r.rays = GenerateShadowRays(r.scene, sah, *LoadView(dir + "/view.json"), {.resolution = 32})->rays;
    r.embree.resize(r.rays.size());
    (*EmbreeScene::Create(r.scene, {.robust = true, .precision = Precision::kRobust}))
        ->Occluded(r.rays, EmbreeVariant::kOccluded1, r.embree.data());
    return r;
  }();
  return room;
}

std::vector<uint8_t> Answers(LocalTracer& t, std::span<const Ray> rays, const LocalQuery& q = {}) {
  std::vector<uint8_t> out(rays.size(), 7);
  absl::Status s = t.Occluded(rays, out.data(), q);
  EXPECT_TRUE(s.ok()) << s;
  return out;
}

/// The engine's own answers on `snap`, the rays moved into its frame as the server does.
std::vector<uint8_t> EngineAnswers(const service::SceneSnapshot& snap, std::vector<Ray> rays, service::TreeId tree) {
  EXPECT_TRUE(snap.scene->frame.ToLocal(rays).ok());
  auto r = service::AnswerOccluded(snap, rays, {.tree = tree}, std::chrono::steady_clock::now());
  EXPECT_TRUE(r.ok()) << r.status();
  return r.ok() ? r->occluded : std::vector<uint8_t>();
}

size_t Differ(const std::vector<uint8_t>& a, const std::vector<uint8_t>& b) {
  size_t n = 0;
  for (size_t i = 0; i < a.size(); ++i) n += a[i] != b[i];
  return n;
}

// Threads of this process; named: only those whose name (comm) is that.
size_t Threads(std::string_view named = {}) {
  size_t n = 0;
  DIR* d = opendir("/proc/self/task");
  while (dirent* e = readdir(d)) {
    if (e->d_name[0] == '.') continue;
    if (named.empty()) {
      ++n;
      continue;
    }
    std::ifstream comm(std::string("/proc/self/task/") + e->d_name + "/comm");
    std::string name;
    std::getline(comm, name);
    n += name == named;
  }
  closedir(d);
  return n;
}

TEST(LocalTracerTest, BeforeLearningAnswersAreEmbreesAndTheEngines) {
  const Room& room = TheRoom();
  auto t = LocalTracer::Create(room.scene, {.learn = false});
  ASSERT_TRUE(t.ok()) << t.status();
  ASSERT_GT(room.rays.size(), 1000u);
  std::vector<uint8_t> a = Answers(**t, room.rays);
  size_t occluded = 0;
  for (uint8_t x : a) occluded += x;
  EXPECT_GT(occluded, 0u);
  EXPECT_LT(occluded, a.size()) << "a room with both lit and shadowed points";
  EXPECT_EQ(a, room.embree) << "auto answers on Embree's robust scene until learning";
  EXPECT_EQ(a, EngineAnswers(*(*t)->Snapshot(), room.rays, service::TreeId::kAuto)) << "bit for bit the engine's";
  for (service::TreeId tree : {service::TreeId::kSah, service::TreeId::kEmbree})
    EXPECT_EQ(Answers(**t, room.rays, {.tree = tree}), EngineAnswers(*(*t)->Snapshot(), room.rays, tree));
  LocalTracerStats s = (*t)->Stats();
  EXPECT_EQ(s.version, 1u);
  EXPECT_EQ(s.tree, "embree");
  EXPECT_EQ(s.rays_answered, 3 * room.rays.size());
  EXPECT_EQ(s.rays_sampled, 0u) << "learn = false samples nothing";
  EXPECT_FALSE((*t)->Rebuild().ok()) << "nothing to rebuild from";
  EXPECT_GT(s.bytes_held, room.scene.MemoryBytes());
}

TEST(LocalTracerTest, LearnsInTheBackgroundAndAnswersTheSameAfterTheSwap) {
  const Room& room = TheRoom();
  auto t = LocalTracer::Create(room.scene, {.sample_share = 0.5, .max_sampled_rays = 8192, .min_rebuild_rays = 512, .build_threads = 2});
  ASSERT_TRUE(t.ok()) << t.status();
  std::vector<uint8_t> sah_before = Answers(**t, room.rays, {.tree = service::TreeId::kSah, .sample = false});
  EXPECT_EQ((*t)->Stats().rays_sampled, 0u) << "sample = false teaches nothing";
  std::vector<uint8_t> before = Answers(**t, room.rays);  // samples about half: more than 512, a rebuild starts
  EXPECT_EQ(before, room.embree);
  ASSERT_TRUE((*t)->WaitForRebuild(120s));
  LocalTracerStats s = (*t)->Stats();
  EXPECT_EQ(s.version, 2u);
  EXPECT_EQ(s.rebuilds_done, 1u) << s.last_error;
  EXPECT_EQ(s.rebuilds_failed, 0u);
  EXPECT_GE(s.rays_sampled, 512u);
  EXPECT_LT(s.rays_sampled, room.rays.size());
  EXPECT_GT(s.last_build_ms, 0);
  EXPECT_FALSE(s.rebuilding);
  std::shared_ptr<const service::SceneSnapshot> snap = (*t)->Snapshot();
  ASSERT_TRUE(snap->srdh && snap->srdh_wide) << "the swapped-in snapshot has the SRDH tree";
  EXPECT_NE(s.tree, "embree") << "the rebuild timed the trees: " << s.auto_reason;
  EXPECT_EQ(s.kind, service::AutoKind(*snap)->name);
  // Which of the trees wins is a timing (the SAH tree may, on a loaded machine); that it was timed is not.
  EXPECT_TRUE(s.tree == "srdh" || s.tree == "sah") << s.tree;
  EXPECT_FALSE(s.auto_reason.empty());
  // Our trees answer alike, whichever order and layout: the SRDH tree as the SAH tree did.
  EXPECT_EQ(Answers(**t, room.rays, {.tree = service::TreeId::kSrdh, .sample = false}), sah_before);
  EXPECT_EQ(Answers(**t, room.rays, {.tree = service::TreeId::kSah, .sample = false}), sah_before);
  std::vector<uint8_t> after = Answers(**t, room.rays, {.sample = false});
  EXPECT_EQ(after, EngineAnswers(*snap, room.rays, service::TreeId::kAuto)) << "bit for bit the engine's";
  // Embree's robust test and ours may disagree at a shared edge (docs/design.md), rarely.
  EXPECT_LE(Differ(after, room.embree), room.rays.size() / 500);
  EXPECT_GT(s.bytes_held, service::SnapshotBytes(*snap) - 1);
}

TEST(LocalTracerTest, TimesTheFirstSnapshotOnItsFirstSampledRaysBeforeAnyRebuild) {
  const Room& room = TheRoom();
  ASSERT_GT(room.rays.size(), 1536u);
  auto t = LocalTracer::Create(room.scene, {.sample_share = 1, .max_sampled_rays = 65536, .min_rebuild_rays = 65536, .build_threads = 1});
  ASSERT_TRUE(t.ok()) << t.status();
  std::span<const Ray> few(room.rays.data(), 512);
  EXPECT_EQ(Answers(**t, few), std::vector<uint8_t>(room.embree.begin(), room.embree.begin() + 512));
  std::this_thread::sleep_for(100ms);
  EXPECT_EQ((*t)->Stats().tree, "embree") << "512 sampled rays are too few to time on";
  Answers(**t, room.rays);  // more than 1,024 sampled: the kinds are timed in the background
  auto until = std::chrono::steady_clock::now() + 60s;
  while ((*t)->Stats().auto_reason.rfind("fastest on", 0) != 0 && std::chrono::steady_clock::now() < until) std::this_thread::sleep_for(10ms);
  LocalTracerStats s = (*t)->Stats();
  EXPECT_EQ(s.auto_reason.rfind("fastest on", 0), 0u) << s.auto_reason;
  EXPECT_EQ(s.version, 1u) << "timing swaps no trees";
  EXPECT_EQ(s.rebuilds_done, 0u);
  std::shared_ptr<const service::SceneSnapshot> snap = (*t)->Snapshot();
  EXPECT_FALSE(snap->srdh);
  EXPECT_EQ(snap->timings.size(), 3u) << "Embree and the SAH tree wide and streamed";
  EXPECT_EQ(Answers(**t, room.rays, {.sample = false}), EngineAnswers(*snap, room.rays, service::TreeId::kAuto)) << "bit for bit the engine's";
}

TEST(LocalTracerTest, CallsOfManyBlocksAnswerAsOneAndARefusedOneTeachesNothing) {
  const Room& room = TheRoom();
  auto t = LocalTracer::Create(room.scene, {.sample_share = 1, .max_sampled_rays = 65536, .min_rebuild_rays = 65536, .build_threads = 1});
  ASSERT_TRUE(t.ok()) << t.status();
  std::vector<Ray> many;
  while (many.size() < 150000) many.insert(many.end(), room.rays.begin(), room.rays.end());  // ten blocks of 16,384
  std::vector<uint8_t> expected;
  for (size_t i = 0; i < many.size(); ++i) expected.push_back(room.embree[i % room.rays.size()]);
  // Columns, every third ray inactive (answered 0), with steps: the engine's, ray for ray.
  std::vector<float> ox, oy, oz, dx, dy, dz, tmax;
  std::vector<uint8_t> active;
  for (size_t i = 0; i < many.size(); ++i) {
    const Ray& r = many[i];
    ox.push_back(r.org.x), oy.push_back(r.org.y), oz.push_back(r.org.z);
    dx.push_back(r.dir.x), dy.push_back(r.dir.y), dz.push_back(r.dir.z), tmax.push_back(r.tmax);
    active.push_back(i % 3 != 0);
  }
  RayColumns cols{ox, oy, oz, dx, dy, dz, {}, tmax, active};
  std::vector<uint8_t> out(many.size(), 7);
  std::vector<uint32_t> steps(many.size(), 7);
  LocalAnswerInfo info;
  ASSERT_TRUE((*t)->Occluded(cols, out.data(), {.tree = service::TreeId::kSah, .sample = false, .steps_out = steps.data(), .info = &info}).ok());
  std::vector<uint32_t> one_steps(room.rays.size());
  std::vector<uint8_t> one(room.rays.size());
  ASSERT_TRUE((*t)->Occluded(room.rays, one.data(), {.tree = service::TreeId::kSah, .sample = false, .steps_out = one_steps.data()}).ok());
  uint64_t total = 0;
  for (size_t i = 0; i < many.size(); ++i) {
    const size_t k = i % room.rays.size();
    ASSERT_EQ(out[i], active[i] ? one[k] : 0) << i;
    ASSERT_EQ(steps[i], active[i] ? one_steps[k] : 0u) << i;
    total += steps[i];
  }
  EXPECT_EQ(info.traversal_steps, total) << "summed over the blocks";
  // 32-byte rays: Embree's answers over every block; a call samples what all its blocks sampled.
  std::vector<uint8_t> whole(many.size());
  ASSERT_TRUE((*t)->Occluded(many, whole.data()).ok());
  EXPECT_EQ(whole, expected);
  const uint64_t sampled = (*t)->Stats().rays_sampled;
  EXPECT_EQ(sampled, many.size()) << "sample_share 1: every ray of every block";
  // A bad ray in the ninth block: named by the caller's index; nothing answered or learned.
  many[140001].dir = {0, 0, 0};
  EXPECT_NE((*t)->Occluded(many, whole.data()).message().find("ray 140001: direction is zero"), std::string::npos);
  dz[140002] = std::numeric_limits<float>::quiet_NaN();
  std::fill(out.begin(), out.end(), 7);
  absl::Status s = (*t)->Occluded(cols, out.data());
  EXPECT_NE(s.message().find("ray 140002: direction is NaN"), std::string::npos) << s;
  EXPECT_EQ(std::count(out.begin(), out.end(), 0), static_cast<long>(out.size())) << "a refused call answers nothing";
  EXPECT_EQ((*t)->Stats().rays_sampled, sampled) << "a refused call teaches nothing";
}

TEST(LocalTracerTest, BlocksRunOnTheCallersPoolAndBadRaysAreNamedOrSkipped) {
  const Room& room = TheRoom();
  // The renderer's pool: blocks run last to first, each counted.
  std::atomic<size_t> pool_calls{0}, tasks{0};
  ParallelFor pool = [&](size_t n, const std::function<void(size_t)>& body) {
    ++pool_calls;
    for (size_t i = n; i-- > 0;) {
      ++tasks;
      body(i);
    }
  };
  auto t = LocalTracer::Create(room.scene, {.threads = 2, .parallel_for = pool, .learn = false});
  ASSERT_TRUE(t.ok()) << t.status();
  std::vector<Ray> many;
  while (many.size() < 150000) many.insert(many.end(), room.rays.begin(), room.rays.end());
  std::vector<uint8_t> expected;
  for (size_t i = 0; i < many.size(); ++i) expected.push_back(room.embree[i % room.rays.size()]);
  EXPECT_EQ(Answers(**t, many, {.tree = service::TreeId::kEmbree}), expected);
  EXPECT_EQ(pool_calls.load(), 1u);
  EXPECT_EQ(tasks.load(), (many.size() + 16383) / 16384) << "blocks of 16,384 rays";
  // One thread asked: the caller's thread answers, the pool is not used.
  EXPECT_EQ(Answers(**t, many, {.tree = service::TreeId::kEmbree, .threads = 1}), expected);
  EXPECT_EQ(pool_calls.load(), 1u);
  // Two bad rays in different blocks: the call names the first, however the blocks ran.
  many[20000].dir = {0, 0, 0};
  many[140001].org.x = std::numeric_limits<float>::quiet_NaN();
  std::vector<uint8_t> out(many.size(), 7);
  absl::Status s = (*t)->Occluded(many, out.data(), {.tree = service::TreeId::kEmbree});
  EXPECT_NE(s.message().find("ray 20000: direction is zero"), std::string::npos) << s;
  EXPECT_EQ(std::count(out.begin(), out.end(), 0), static_cast<long>(out.size())) << "a refused call answers nothing";
  // skip_invalid: they answer 0 untraced, the rest as before, on 32-byte rays and on columns.
  const uint64_t before = (*t)->Stats().rays_answered;
  std::vector<uint8_t> want = expected;
  want[20000] = want[140001] = 0;
  EXPECT_EQ(Answers(**t, many, {.tree = service::TreeId::kEmbree, .skip_invalid = true}), want);
  EXPECT_EQ((*t)->Stats().rays_answered - before, many.size() - 2) << "the two bad rays were not traced";
  std::vector<float> ox, oy, oz, dx, dy, dz, tmax;
  for (const Ray& r : many) {
    ox.push_back(r.org.x), oy.push_back(r.org.y), oz.push_back(r.org.z);
    dx.push_back(r.dir.x), dy.push_back(r.dir.y), dz.push_back(r.dir.z), tmax.push_back(r.tmax);
  }
  tmax[7] = -1;  // a negative maxt: refused, or skipped
  want[7] = 0;
  RayColumns cols{ox, oy, oz, dx, dy, dz, {}, tmax, {}};
  s = (*t)->Occluded(cols, out.data(), {.tree = service::TreeId::kEmbree});
  EXPECT_NE(s.message().find("ray 7: tmin is greater than tmax"), std::string::npos) << s;
  ASSERT_TRUE((*t)->Occluded(cols, out.data(), {.tree = service::TreeId::kEmbree, .skip_invalid = true}).ok());
  EXPECT_EQ(out, want);
  // A pool whose threads flush denormals (Dr.Jit's do): a denormal direction still counts as
  // one, is rescaled and answered as on the caller's own thread.
  ParallelFor flushing = [](size_t n, const std::function<void(size_t)>& body) {
    for (size_t i = 0; i < n; ++i) {
      FlushToZeroScope ftz;
      body(i);
    }
  };
  std::vector<Ray> tiny(room.rays.begin(), room.rays.end());
  for (Ray& r : tiny) {
    for (int a = 0; a < 3; ++a) r.dir[a] = std::ldexp(r.dir[a], -135);  // below 2^-126: denormal
    r.tmax = std::numeric_limits<float>::infinity();
  }
  while (tiny.size() < 40000) tiny.insert(tiny.end(), tiny.begin(), tiny.begin() + room.rays.size());
  auto flushed = LocalTracer::Create(room.scene, {.threads = 2, .parallel_for = flushing, .learn = false});
  ASSERT_TRUE(flushed.ok()) << flushed.status();
  for (service::TreeId tree : {service::TreeId::kEmbree, service::TreeId::kSah}) {
    const std::vector<uint8_t> own = Answers(**t, tiny, {.tree = tree, .threads = 1});
    EXPECT_GT(std::count(own.begin(), own.end(), 1), 1000) << "a closed room: rays without an end hit a wall";
    EXPECT_EQ(Answers(**flushed, tiny, {.tree = tree}), own);
    EXPECT_EQ(Answers(**flushed, tiny, {.tree = tree, .skip_invalid = true}), own) << "no ray skipped: none is zero";
  }
  // The engine's own TBB threads give the same answers.
  auto tbb = LocalTracer::Create(room.scene, {.threads = 2, .learn = false});
  ASSERT_TRUE(tbb.ok()) << tbb.status();
  std::vector<uint8_t> theirs(many.size(), 7);
  ASSERT_TRUE((*tbb)->Occluded(cols, theirs.data(), {.tree = service::TreeId::kEmbree, .skip_invalid = true}).ok());
  EXPECT_EQ(theirs, want);
}

TEST(LocalTracerTest, ACameraThatMovesRebuildsByDriftOnAFewObservedRaysACall) {
  const Room& room = TheRoom();
  const std::string dir = testing::BundledScenes() + "/room";
  Bvh sah = *BuildSahBvh(room.scene);
  View a = *LoadView(dir + "/view.json"), b = a;
  const Vec3 centre = room.scene.ComputeBounds().Center();
  b.camera.eye = centre + 0.6f * (centre - a.camera.eye);
  b.camera.eye.y = a.camera.eye.y;
  b.camera.target = a.camera.eye;
  std::vector<Ray> rays_a = GenerateShadowRays(room.scene, sah, a, {.resolution = 48, .seed = 2})->rays;
  std::vector<Ray> rays_b = GenerateShadowRays(room.scene, sah, b, {.resolution = 48, .seed = 3})->rays;
  // Growth never rebuilds here (min_rebuild_rays is the reservoir's bound): only drift can.
  auto t = LocalTracer::Create(room.scene, {.sample_share = 1, .max_sampled_rays = 1 << 20, .min_rebuild_rays = 1 << 20,
                                            .rebuild_drift = 0.05, .build_threads = 1});
  ASSERT_TRUE(t.ok()) << t.status();
  ASSERT_TRUE((*t)->SubmitRays(rays_a).ok());
  ASSERT_TRUE((*t)->Rebuild().ok());
  ASSERT_TRUE((*t)->WaitForRebuild(120s));
  ASSERT_EQ((*t)->Stats().version, 2u);
  // View A's traffic: the first windows (4,096 observed rays each, at most 512 a call).
  const auto observed = [&] { return (*t)->Snapshot()->stats->observed.Rays(); };
  const uint64_t want = 12u * std::min<size_t>(512, rays_a.size());
  for (int i = 0; i < 12; ++i) Answers(**t, rays_a);
  for (auto until = std::chrono::steady_clock::now() + 60s; observed() < want && std::chrono::steady_clock::now() < until;)
    std::this_thread::sleep_for(10ms);
  EXPECT_EQ(observed(), want) << "at most 512 of a call's sampled rays, each observed once";
  EXPECT_EQ((*t)->Stats().version, 2u) << "no drift on the view it was trained on";
  EXPECT_GT((*t)->Snapshot()->stats->observed.Reduction(), 0.1) << "the SRDH tree's gain, seen on live rays";
  // View B's: the gain falls and a rebuild starts on its own.
  for (auto until = std::chrono::steady_clock::now() + 60s; (*t)->Stats().version < 3 && std::chrono::steady_clock::now() < until;) {
    Answers(**t, rays_b);
    std::this_thread::sleep_for(5ms);
  }
  EXPECT_EQ((*t)->Stats().version, 3u) << "drift rebuilt";
}

TEST(LocalTracerTest, QueriesFromSeveralThreadsAcrossTheSwap) {
  const Room& room = TheRoom();
  auto t = LocalTracer::Create(room.scene, {.learn = false, .build_threads = 1});
  ASSERT_TRUE(t.ok()) << t.status();
  const std::vector<uint8_t> sah = Answers(**t, room.rays, {.tree = service::TreeId::kSah});
  ASSERT_TRUE((*t)->SubmitRays(room.rays).ok());
  std::atomic<bool> stop{false};
  std::atomic<int> bad{0}, batches{0};
  std::vector<std::thread> threads;
  for (int i = 0; i < 4; ++i)
    threads.emplace_back([&] {
      uint64_t seen = 0;
      while (!stop) {
        // A call holds one snapshot: its batch is Embree's answers or our trees', whole.
        std::vector<uint8_t> out(room.rays.size());
        uint64_t v = (*t)->Stats().version;
        if (!(*t)->Occluded(room.rays, out.data()).ok() || (out != room.embree && out != sah) || v < seen) ++bad;
        seen = v;
        ++batches;
      }
    });
  ASSERT_TRUE((*t)->Rebuild().ok());
  EXPECT_TRUE((*t)->WaitForRebuild(120s));
  while (batches < 40) std::this_thread::sleep_for(5ms);
  stop = true;
  for (std::thread& th : threads) th.join();
  EXPECT_EQ(bad.load(), 0);
  EXPECT_EQ((*t)->Stats().version, 2u);
  EXPECT_EQ((*t)->Stats().rebuilds_done, 1u);
}

TEST(LocalTracerTest, ColumnsStepsAndHitsAreTheEngines) {
  const Room& room = TheRoom();
  auto t = LocalTracer::Create(room.scene, {.learn = false});
  ASSERT_TRUE(t.ok()) << t.status();
  std::shared_ptr<const service::SceneSnapshot> snap = (*t)->Snapshot();
  // Steps: the counted binary SAH traversal, as the engine counts it.
  std::vector<uint32_t> steps(room.rays.size());
  LocalAnswerInfo info;
  std::vector<uint8_t> a = Answers(**t, room.rays, {.steps_out = steps.data(), .info = &info});
  std::vector<Ray> local = room.rays;
  ASSERT_TRUE(snap->scene->frame.ToLocal(local).ok());
  auto r = service::AnswerOccluded(*snap, local, {.want_steps = true}, std::chrono::steady_clock::now());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(a, r->occluded);
  EXPECT_EQ(steps, r->steps);
  EXPECT_EQ(info.kind, "sah") << "auto counts on the SAH tree before learning";
  EXPECT_EQ(info.version, 1u);
  uint64_t sum = 0;
  for (uint32_t x : steps) sum += x;
  EXPECT_EQ(info.traversal_steps, sum);
  EXPECT_GT(sum, room.rays.size());
  // Columns, every other ray active: the active ones answer and count as in a batch of rays.
  std::vector<float> c[7];
  std::vector<uint8_t> active;
  for (size_t i = 0; i < room.rays.size(); ++i) {
    const Ray& ray = room.rays[i];
    for (int k = 0; k < 3; ++k) c[k].push_back(ray.org[k]), c[3 + k].push_back(ray.dir[k]);
    c[6].push_back(ray.tmax);
    active.push_back(i % 2);
  }
  std::vector<float> tmin(room.rays.size(), 0);
  for (size_t i = 0; i < room.rays.size(); ++i) tmin[i] = room.rays[i].tmin;
  std::vector<uint8_t> occ(room.rays.size(), 9);
  std::vector<uint32_t> col_steps(room.rays.size(), 9);
  ASSERT_TRUE((*t)->Occluded(RayColumns{c[0], c[1], c[2], c[3], c[4], c[5], tmin, c[6], active}, occ.data(), {.steps_out = col_steps.data()}).ok());
  for (size_t i = 0; i < room.rays.size(); ++i) {
    EXPECT_EQ(occ[i], i % 2 ? a[i] : 0) << i;
    EXPECT_EQ(col_steps[i], i % 2 ? steps[i] : 0) << i;
  }
  // Closest hits: the engine's on the wide SAH tree.
  std::vector<Hit> hits(room.rays.size());
  ASSERT_TRUE((*t)->Intersect(room.rays, hits.data()).ok());
  service::IntersectResult want = service::AnswerIntersect(*snap, local, 1);
  size_t hit = 0;
  for (size_t i = 0; i < room.rays.size(); ++i) {
    EXPECT_EQ(hits[i].triangle, want.triangle[i]);
    EXPECT_EQ(hits[i].t, want.t[i]);
    hit += hits[i].Valid();
    EXPECT_EQ(hits[i].Valid(), bool(a[i])) << "a shadow ray is occluded where it hits something within [tmin, tmax]";
  }
  EXPECT_GT(hit, 0u);
}

TEST(LocalTracerTest, HostileInputIsRefusedNamingIt) {
  const std::vector<float> pos = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  auto refused = [](const absl::StatusOr<std::unique_ptr<LocalTracer>>& t, const std::string& names) {
    EXPECT_FALSE(t.ok());
    if (t.ok()) return;
    EXPECT_EQ(t.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(t.status().message().find(names), std::string::npos) << t.status();
  };
  refused(LocalTracer::Create(std::vector<float>{0, 0, 0, 1}, std::vector<uint32_t>{0, 1, 2}), "positions");
  refused(LocalTracer::Create(pos, std::vector<uint32_t>{0, 1}), "indices");
  refused(LocalTracer::Create(pos, std::vector<uint32_t>{0, 1, 3}), "uses vertex 3");
  refused(LocalTracer::Create(pos, std::vector<uint32_t>{}), "no triangles");
  std::vector<float> nan = pos;
  nan[4] = std::nanf("");
  refused(LocalTracer::Create(nan, std::vector<uint32_t>{0, 1, 2}), "vertex 1 has a NaN");
  refused(LocalTracer::Create(pos, std::vector<uint32_t>{0, 1, 2}, {.sample_share = 2}), "sample_share");

  auto t = LocalTracer::Create(pos, std::vector<uint32_t>{0, 1, 2});
  ASSERT_TRUE(t.ok()) << t.status();
  // Four rays down the z axis onto the triangle at z = 0; two hit it.
  std::vector<Ray> rays(4, Ray{{0.2f, 0.2f, 1}, 0, {0, 0, -1}, 10});
  rays[1].org = {5, 5, 1};
  rays[3].org = {0.1f, 0.3f, 1};
  EXPECT_EQ(Answers(**t, rays), (std::vector<uint8_t>{1, 0, 1, 1}));
  auto ray_refused = [&](std::vector<Ray> bad, const std::string& names) {
    std::vector<uint8_t> out(bad.size());
    absl::Status s = (*t)->Occluded(bad, out.data());
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_NE(s.message().find(names), std::string::npos) << s;
  };
  std::vector<Ray> bad = rays;
  bad[2].org.x = std::nanf("");
  ray_refused(bad, "ray 2: origin is NaN");
  bad = rays;
  bad[3].dir = {0, 0, 0};
  ray_refused(bad, "ray 3: direction is zero");
  bad = rays;
  bad[1].tmax = std::nanf("");
  ray_refused(bad, "ray 1: tmin or tmax is NaN");

  // Columns: inactive rays answer 0 untraced (even a NaN one); an error names the caller's index.
  std::vector<float> ox, oy, oz, dx, dy, dz, tmax;
  for (const Ray& r : rays) {
    ox.push_back(r.org.x), oy.push_back(r.org.y), oz.push_back(r.org.z);
    dx.push_back(r.dir.x), dy.push_back(r.dir.y), dz.push_back(r.dir.z), tmax.push_back(r.tmax);
  }
  std::vector<uint8_t> active = {1, 1, 0, 1}, out(4, 9);
  ox[2] = std::nanf("");
  RayColumns cols{ox, oy, oz, dx, dy, dz, {}, tmax, active};
  ASSERT_TRUE((*t)->Occluded(cols, out.data()).ok());
  EXPECT_EQ(out, (std::vector<uint8_t>{1, 0, 0, 1}));
  active[2] = 1;
  dz[3] = 0, dx[3] = 0, dy[3] = 0;
  active[1] = 0;
  ox[2] = 0.2f;
  absl::Status s = (*t)->Occluded(cols, out.data());
  EXPECT_NE(s.message().find("ray 3: direction is zero"), std::string::npos) << s << " (the caller's index, not the gathered one)";
  cols.dir_y = std::span<const float>(dy).first(3);
  s = (*t)->Occluded(cols, out.data());
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("dir_y: 3 values for 4 rays"), std::string::npos) << s;
  std::vector<float> tmin = {0, 0, 0};
  cols.dir_y = dy;
  cols.tmin = tmin;
  EXPECT_NE((*t)->Occluded(cols, out.data()).message().find("tmin"), std::string::npos);
  EXPECT_FALSE((*t)->Occluded(rays, nullptr).ok());
}

TEST(LocalTracerTest, AThousandTracersLeaveNoThreadBehind) {
  const std::vector<float> pos = {0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1};
  const std::vector<uint32_t> idx = {0, 1, 2, 0, 1, 3, 0, 2, 3};
  std::vector<Ray> rays(64);
  for (size_t i = 0; i < rays.size(); ++i) rays[i] = Ray{{0.1f + 0.01f * i, 0.1f, 2}, 0, {0, 0, -1}, 10};
  auto cycle = [&](int i) {
    auto t = LocalTracer::Create(pos, idx, {.sample_share = 1, .max_sampled_rays = 64, .min_rebuild_rays = 32, .build_threads = 1});
    ASSERT_TRUE(t.ok()) << t.status();
    std::vector<uint8_t> out(rays.size());
    ASSERT_TRUE((*t)->Occluded(rays, out.data()).ok());
    EXPECT_EQ(out[0], 1);
    // Every cycle samples all 64 rays: a rebuild is asked; every tenth waits for it, the rest
    // are destroyed with it asked or running.
    if (i % 10 == 0) {
      EXPECT_TRUE((*t)->WaitForRebuild(30s));
      EXPECT_EQ((*t)->Stats().version, 2u) << (*t)->Stats().last_error;
      EXPECT_GE(Threads("srdh-learn"), 1u) << "the builder runs under its name (TBB workers it starts inherit the name)";
    }
  };
  for (int i = 0; i < 5; ++i) cycle(i);  // the thread pools Embree and TBB keep
  const size_t threads = Threads();
  for (int i = 0; i < 1000; ++i) cycle(i);
  // A thread left per tracer would leave hundreds; TBB's pool may grow late, up to the cores, and
  // its workers started from a builder carry the builder's name.
  EXPECT_LE(Threads(), threads + std::thread::hardware_concurrency()) << "every builder thread is joined";
}

TEST(LocalTracerTest, DestroyingCancelsARunningBuildPromptly) {
  const Room& room = TheRoom();
  auto t = LocalTracer::Create(room.scene, {.learn = false, .build_threads = 1});
  ASSERT_TRUE(t.ok()) << t.status();
  std::vector<Ray> many;
  for (int i = 0; i < 8; ++i) many.insert(many.end(), room.rays.begin(), room.rays.end());
  ASSERT_TRUE((*t)->SubmitRays(many).ok());
  ASSERT_TRUE((*t)->Rebuild().ok());
  std::this_thread::sleep_for(20ms);
  auto t0 = std::chrono::steady_clock::now();
  t->reset();
  EXPECT_LT(std::chrono::steady_clock::now() - t0, 5s);
}

}  // namespace
}  // namespace srdh
