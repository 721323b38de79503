// srdh-server as a real process on loopback, driven through the client library.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <limits>
#include <map>
#include <thread>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <fstream>
#include <nlohmann/json.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_format.h"
#include "client/client.h"
#include "core/bvh/sah_builder.h"
#include "core/embree/embree_scene.h"
#include "core/rays/ray_io.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "core/scene/loaders.h"
#include "fixtures/server_process.h"
#include "closed_meshes.h"
#include "ref_fixture.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;

std::string Bytes(const std::vector<Ray>& rays) {
  return std::string(reinterpret_cast<const char*>(rays.data()), rays.size() * sizeof(Ray));
}

/// The shared scene `name` with its ref64 fixtures, or the bundled room without them.
const srdh::testing::RefFixture& SceneFixture(const std::string& name) { return srdh::testing::SharedOrBundled(name); }

/// The scene's directory: the shared one, or the bundled room without them.
std::string SceneDir(const std::string& name) { return SceneFixture(name).dir; }

std::string RefRays(const std::string& scene) { return SceneFixture(scene).RayBytes(); }

/// Answers that differ from the reference on rays not marked ambiguous.
size_t WrongAnswers(const std::string& scene, const std::vector<uint8_t>& occ) { return SceneFixture(scene).WrongAnswers(occ); }

std::vector<uint8_t> Unpack(const v1::OccludedResponse& r) {
  std::vector<uint8_t> out(r.ray_count());
  for (size_t i = 0; i < out.size(); ++i) out[i] = client::Bit(r.occluded(), i);
  return out;
}

TEST(ServerTest, EverySharedSceneOnEveryTreeMatchesTheReference) {
  SRDH_NEED_SHARED_SCENES();
  TempDir dir;
  ServerProcess server(dir / "data");
  client::Client c(server.Address());
  for (const std::string& scene : srdh::testing::SharedSceneNames()) {
    SCOPED_TRACE(scene);
    absl::StatusOr<v1::SceneInfo> info = c.Upload(srdh::testing::SharedScenes() + "/" + scene);
    ASSERT_TRUE(info.ok()) << info.status();
    EXPECT_EQ(info->scene_id().size(), 64u);
    EXPECT_GT(info->triangles(), 1000u);
    EXPECT_FALSE(info->already_stored());
    std::string rays = RefRays(scene);
    for (v1::Tree tree : {v1::TREE_AUTO, v1::TREE_SAH, v1::TREE_EMBREE}) {
      auto r = c.Occluded(info->scene_id(), rays, tree, v1::KERNEL_BACK_TO_FRONT);
      ASSERT_TRUE(r.ok()) << r.status();
      EXPECT_EQ(WrongAnswers(scene, Unpack(*r)), 0u) << "tree " << tree;
    }
    // Train on the reference rays themselves, then ask the SRDH tree, streamed.
    ASSERT_TRUE(c.SubmitRays(info->scene_id(), rays).ok());
    auto job = c.Rebuild(info->scene_id());
    ASSERT_TRUE(job.ok()) << job.status();
    auto done = c.WatchRebuild(*job, nullptr);
    ASSERT_TRUE(done.ok()) << done.status();
    // An automatic rebuild may have started first and been superseded by ours.
    ASSERT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
    auto s = c.OccludedStreamed(info->scene_id(), rays, 1000, 3, v1::TREE_SRDH);
    ASSERT_TRUE(s.ok()) << s.status();
    EXPECT_EQ(s->tree, v1::TREE_SRDH);
    EXPECT_EQ(WrongAnswers(scene, s->occluded), 0u);
  }
  auto list = c.ListScenes();
  ASSERT_TRUE(list.ok());
  EXPECT_EQ(list->size(), srdh::testing::SharedSceneNames().size());
  // Uploading the same scene again is idempotent.
  auto again = c.Upload(srdh::testing::SharedScenes() + "/sponza-dabrovic");
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(again->already_stored());
  EXPECT_EQ(c.ListScenes()->size(), list->size());
}

TEST(ServerTest, RebuildWhileAnotherClientQueries) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  std::string scene = "bedroom";
  auto info = c.Upload(SceneDir(scene));
  ASSERT_TRUE(info.ok()) << info.status();
  std::string rays = RefRays(scene);
  auto before = c.Occluded(info->scene_id(), rays, v1::TREE_AUTO, v1::KERNEL_FRONT_TO_BACK, true);
  ASSERT_TRUE(before.ok());
  EXPECT_EQ(before->version(), 1u);
  std::atomic<bool> stop{false};
  std::atomic<int> queries{0}, errors{0}, wrong{0};
  std::thread reader([&] {
    client::Client other(server.Address());
    while (!stop) {
      auto r = other.Occluded(info->scene_id(), rays, v1::TREE_AUTO);
      if (!r.ok()) { ++errors; continue; }
      if (WrongAnswers(scene, Unpack(*r)) != 0) ++wrong;
      ++queries;
    }
  });
  ASSERT_TRUE(c.SubmitRays(info->scene_id(), rays).ok());
  auto job = c.Rebuild(info->scene_id());
  ASSERT_TRUE(job.ok());
  std::vector<v1::Phase> phases;
  auto done = c.WatchRebuild(*job, [&](const v1::RebuildStatus& s) { phases.push_back(s.phase()); });
  while (queries < 5) std::this_thread::sleep_for(std::chrono::milliseconds(10));
  stop = true;
  reader.join();
  ASSERT_TRUE(done.ok()) << done.status();
  EXPECT_EQ(done->phase(), v1::PHASE_DONE);
  EXPECT_GT(done->predicted_step_reduction(), 0.0);
  EXPECT_THAT(phases, ::testing::Contains(v1::PHASE_BUILDING));
  EXPECT_EQ(errors, 0);
  EXPECT_EQ(wrong, 0);
  // What auto answers with after the rebuild is the fastest tree as measured on this machine
  // (timing, not asserted here); the SRDH tree is asked for by name.
  auto after = c.Occluded(info->scene_id(), rays, v1::TREE_SRDH, v1::KERNEL_FRONT_TO_BACK, true);
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->version(), 2u);
  EXPECT_EQ(after->tree(), v1::TREE_SRDH);
  auto chosen = c.Occluded(info->scene_id(), rays, v1::TREE_AUTO);
  ASSERT_TRUE(chosen.ok());
  EXPECT_EQ(chosen->version(), 2u);
  EXPECT_EQ(chosen->occluded(), before->occluded());
  EXPECT_EQ(after->occluded(), before->occluded());
  EXPECT_LT(after->traversal_steps(), before->traversal_steps()) << "steps per ray go down on the training rays";
  // Statistics know both versions and the rebuild.
  auto stats = c.Stats(info->scene_id());
  ASSERT_TRUE(stats.ok());
  ASSERT_EQ(stats->scenes_size(), 1);
  bool v1_seen = false, v2_seen = false;
  for (const auto& t : stats->scenes(0).trees()) {
    v1_seen |= t.version() == 1 && t.queries() > 0;
    v2_seen |= t.version() == 2 && t.queries() > 0;
    EXPECT_GT(t.latency().p50_ms(), 0.0);
    EXPECT_LE(t.latency().p50_ms(), t.latency().p99_ms());
  }
  EXPECT_TRUE(v1_seen && v2_seen);
  ASSERT_EQ(stats->scenes(0).rebuilds_size(), 1);
  EXPECT_EQ(stats->scenes(0).rebuilds(0).version(), 2u);
}

TEST(ServerTest, StreamLayoutAnswersAsWideAndAutoAnswersOnTheKindItTimedFastest) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--sample-traffic", "0"});
  client::Client c(server.Address());
  const std::string scene = "bedroom";
  auto info = c.Upload(SceneDir(scene));
  ASSERT_TRUE(info.ok()) << info.status();
  const std::string id = info->scene_id(), rays = RefRays(scene);
  const uint64_t batch = rays.size() / sizeof(Ray);
  auto ask = [&](v1::Tree tree, v1::Layout layout, bool want_steps = false, client::QueryModes modes = {}) {
    auto r = c.Occluded(id, rays, tree, v1::KERNEL_FRONT_TO_BACK, want_steps, layout, v1::PRECISION_DEFAULT, modes);
    EXPECT_TRUE(r.ok()) << "tree " << tree << " layout " << layout << ": " << r.status();
    return r.ok() ? *r : v1::OccludedResponse();
  };
  auto expect_error = [&](v1::Tree tree, v1::Kernel kernel, bool want_steps, v1::Layout layout, const std::string& text) {
    auto r = c.Occluded(id, rays.substr(0, 32 * 4), tree, kernel, want_steps, layout);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << text << ": " << r.status();
    EXPECT_THAT(std::string(r.status().message()), HasSubstr(text));
  };
  // Stream, wide and binary give the same answers on the SAH tree; each says which answered.
  v1::OccludedResponse binary = ask(v1::TREE_SAH, v1::LAYOUT_BINARY), wide = ask(v1::TREE_SAH, v1::LAYOUT_WIDE),
                       stream = ask(v1::TREE_SAH, v1::LAYOUT_STREAM);
  EXPECT_EQ(WrongAnswers(scene, Unpack(binary)), 0u);
  EXPECT_EQ(stream.occluded(), wide.occluded());
  EXPECT_EQ(stream.occluded(), binary.occluded());
  EXPECT_EQ(stream.occluded_count(), binary.occluded_count());
  EXPECT_EQ(stream.tree(), v1::TREE_SAH);
  EXPECT_EQ(stream.layout(), v1::LAYOUT_STREAM);
  EXPECT_EQ(wide.layout(), v1::LAYOUT_WIDE);
  EXPECT_EQ(stream.traversal_steps(), 0u) << "the stream path carries no step counter";
  EXPECT_EQ(ask(v1::TREE_SAH, v1::LAYOUT_DEFAULT).layout(), v1::LAYOUT_WIDE) << "a named tree's default stays wide";
  // STATS_EXACT counts the stream kernel's node visits, per ray, into the SAH tree's counters.
  auto wide_counted = [&](const char* tree) {
    auto st = c.Stats(id);
    EXPECT_TRUE(st.ok()) << st.status();
    uint64_t n = 0;
    if (st.ok())
      for (const v1::TreeStats& t : st->scenes(0).trees())
        if (t.tree() == tree) n += t.wide_counted_rays();
    return n;
  };
  const uint64_t counted_before = wide_counted("sah");
  v1::OccludedResponse exact = ask(v1::TREE_SAH, v1::LAYOUT_STREAM, false, {.stats = v1::STATS_EXACT});
  EXPECT_EQ(exact.layout(), v1::LAYOUT_STREAM);
  EXPECT_EQ(exact.occluded(), wide.occluded()) << "the counted stream kernel gives the same answers";
  EXPECT_GT(exact.wide_nodes(), 0u);
  EXPECT_EQ(wide_counted("sah"), counted_before + batch);
  // What the stream layout cannot serve is named, as for wide; an unknown layout names its value.
  expect_error(v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, true, v1::LAYOUT_STREAM, "want_steps counts the binary traversal's steps");
  expect_error(v1::TREE_SAH, v1::KERNEL_RANDOM, false, v1::LAYOUT_STREAM, "layout stream: the wide SAH tree keeps the order");
  expect_error(v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, static_cast<v1::Layout>(4), "layout: unknown value 4");
  expect_error(v1::TREE_AUTO, v1::KERNEL_FRONT_TO_BACK, false, static_cast<v1::Layout>(-1), "layout: unknown value -1");
  // Before a rebuild has timed the kinds, auto answers on Embree, with no layout of ours.
  auto stats0 = c.Stats(id);
  ASSERT_TRUE(stats0.ok()) << stats0.status();
  EXPECT_EQ(stats0->scenes(0).auto_tree(), "embree");
  EXPECT_EQ(stats0->scenes(0).auto_layout(), "");
  EXPECT_EQ(stats0->scenes(0).timings_size(), 0);

  ASSERT_TRUE(c.SubmitRays(id, rays).ok());
  auto job = c.Rebuild(id);
  ASSERT_TRUE(job.ok()) << job.status();
  auto done = c.WatchRebuild(*job, nullptr);
  ASSERT_TRUE(done.ok()) << done.status();
  ASSERT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
  // The SRDH tree: stream, wide and binary agree with each other and with the SAH tree.
  v1::OccludedResponse srdh_stream = ask(v1::TREE_SRDH, v1::LAYOUT_STREAM), srdh_wide = ask(v1::TREE_SRDH, v1::LAYOUT_WIDE),
                       srdh_binary = ask(v1::TREE_SRDH, v1::LAYOUT_BINARY);
  EXPECT_EQ(srdh_stream.tree(), v1::TREE_SRDH);
  EXPECT_EQ(srdh_stream.layout(), v1::LAYOUT_STREAM);
  EXPECT_EQ(srdh_stream.version(), 2u);
  EXPECT_EQ(srdh_stream.occluded(), srdh_wide.occluded());
  EXPECT_EQ(srdh_stream.occluded(), srdh_binary.occluded());
  EXPECT_EQ(srdh_stream.occluded(), binary.occluded());
  EXPECT_EQ(ask(v1::TREE_SRDH, v1::LAYOUT_DEFAULT).layout(), v1::LAYOUT_WIDE);
  // Every fast kind was timed, stream ones included; auto's tree and layout are one of them,
  // the fastest (which one wins is the machine's measurement, not asserted).
  auto stats = c.Stats(id);
  ASSERT_TRUE(stats.ok()) << stats.status();
  const v1::SceneStats& ss = stats->scenes(0);
  std::vector<std::pair<std::string, std::string>> timed;
  double best = 0, auto_rate = -1;
  for (const v1::TreeTiming& t : ss.timings()) {
    timed.push_back({t.tree(), t.layout()});
    best = std::max(best, t.rays_per_second());
    if (t.tree() == ss.auto_tree() && t.layout() == ss.auto_layout()) auto_rate = t.rays_per_second();
  }
  ASSERT_EQ(timed.size(), 5u) << "srdh and sah, wide and stream, and Embree";
  std::string wide_name;  // wide8 or wide4, by the server's CPU
  for (const auto& [tree, layout] : timed)
    if (tree == "sah" && !absl::EndsWith(layout, "-stream")) wide_name = layout;
  ASSERT_THAT(wide_name, ::testing::AnyOf("wide8", "wide4"));
  const std::vector<std::pair<std::string, std::string>> kinds = {
      {"srdh", wide_name}, {"srdh", wide_name + "-stream"}, {"sah", wide_name}, {"sah", wide_name + "-stream"}, {"embree", ""}};
  EXPECT_THAT(timed, ::testing::UnorderedElementsAreArray(kinds));
  EXPECT_EQ(auto_rate, best) << "auto answers on the fastest timed kind: " << ss.auto_tree() << " " << ss.auto_layout();
  EXPECT_THAT(ss.auto_reason(), HasSubstr(ss.auto_layout().empty() ? ss.auto_tree() + " " : ss.auto_tree() + " " + ss.auto_layout() + " "));
  // TREE_AUTO without a layout answers on exactly that kind; a layout asked for is honoured.
  v1::OccludedResponse chosen = ask(v1::TREE_AUTO, v1::LAYOUT_DEFAULT);
  EXPECT_EQ(client::TreeLabel(chosen.tree()), ss.auto_tree());
  const v1::Layout auto_layout = ss.auto_layout().empty()                    ? v1::LAYOUT_DEFAULT
                                 : absl::EndsWith(ss.auto_layout(), "-stream") ? v1::LAYOUT_STREAM
                                                                               : v1::LAYOUT_WIDE;
  EXPECT_EQ(chosen.layout(), auto_layout);
  EXPECT_EQ(chosen.version(), 2u);
  EXPECT_EQ(chosen.occluded(), binary.occluded());
  if (chosen.tree() != v1::TREE_EMBREE) {
    EXPECT_EQ(ask(v1::TREE_AUTO, v1::LAYOUT_STREAM).layout(), v1::LAYOUT_STREAM);
    EXPECT_EQ(ask(v1::TREE_AUTO, v1::LAYOUT_WIDE).layout(), v1::LAYOUT_WIDE);
  }
  v1::OccludedResponse steps = ask(v1::TREE_AUTO, v1::LAYOUT_DEFAULT, true);
  EXPECT_EQ(steps.layout(), v1::LAYOUT_BINARY) << "steps are counted on the binary layout only";
  EXPECT_EQ(steps.steps_size(), static_cast<int>(batch));
  EXPECT_EQ(steps.occluded(), binary.occluded());
}

/// Uploads `dir` to `server`, submits `rays` and rebuilds, waiting: the scene's id, or empty
/// (with the failure recorded); `done`, if given, receives the rebuild's final status.
std::string UploadAndRebuild(const ServerProcess& server, const std::string& dir, const std::string& rays,
                             v1::RebuildStatus* final_status = nullptr) {
  client::Client c(server.Address());
  auto info = c.Upload(dir);
  EXPECT_TRUE(info.ok()) << info.status();
  if (!info.ok()) return "";
  EXPECT_TRUE(c.SubmitRays(info->scene_id(), rays).ok());
  auto job = c.Rebuild(info->scene_id());
  EXPECT_TRUE(job.ok()) << job.status();
  if (!job.ok()) return "";
  auto done = c.WatchRebuild(*job, nullptr);
  EXPECT_TRUE(done.ok() && done->phase() == v1::PHASE_DONE) << done.status();
  if (done.ok() && final_status) *final_status = *done;
  return done.ok() && done->phase() == v1::PHASE_DONE ? info->scene_id() : "";
}

TEST(ServerTest, WideCollapseForTheRaysIsNeverCostlierThanGreedyAndARestartKeepsIt) {
  const std::string room = srdh::testing::BundledScenes() + "/room";
  Scene scene = *LoadScene(room);
  Bvh sah = *BuildSahBvh(scene);
  const std::string train = Bytes(GenerateShadowRays(scene, sah, *LoadView(room + "/view.json"), {.resolution = 16, .seed = 7})->rays);
  // Exact wide nodes the SRDH tree's wide layout visits for the training rays, and its answers.
  auto ask = [&](client::Client& c, const std::string& id) {
    client::QueryModes exact;
    exact.stats = v1::STATS_EXACT;
    auto r = c.Occluded(id, train, v1::TREE_SRDH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_WIDE, v1::PRECISION_DEFAULT, exact);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? std::pair{r->wide_nodes(), r->occluded()} : std::pair{uint64_t{0}, std::string()};
  };
  std::map<std::string, std::pair<uint64_t, std::string>> got;
  for (const std::string mode : {"greedy", "rays"}) {
    SCOPED_TRACE(mode);
    TempDir dir;
    ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--sample-traffic", "0", "--wide-collapse", mode});
    ASSERT_TRUE(server.ok()) << server.Log();
    const std::string id = UploadAndRebuild(server, room, train);
    ASSERT_FALSE(id.empty());
    client::Client c(server.Address());
    got[mode] = ask(c, id);
    EXPECT_GT(got[mode].first, 0u);
    // Restarted, the stored tree is collapsed again for the stored ray set: the same tree.
    ASSERT_EQ(server.Restart(), 0) << server.Log();
    client::Client again(server.Address());
    EXPECT_EQ(ask(again, id), got[mode]);
  }
  EXPECT_LT(got["rays"].first, got["greedy"].first) << "the collapse for the room's 16x16 rays visits fewer wide nodes on them";
  EXPECT_EQ(got["rays"].second, got["greedy"].second) << "the same answers";
  auto bad = srdh::testing::Sh(std::string(std::getenv("SRDH_SERVER_BIN")) + " --wide-collapse sideways");
  EXPECT_NE(bad.code, 0);
  EXPECT_THAT(bad.err + bad.out, HasSubstr("--wide-collapse"));
}

TEST(ServerTest, SilentSubtreesRestrictedAndTheOccluderSplitAnswerTheSame) {
  const std::string room = srdh::testing::BundledScenes() + "/room";
  Scene scene = *LoadScene(room);
  Bvh sah = *BuildSahBvh(scene);
  const View view = *LoadView(room + "/view.json");
  const std::string train = Bytes(GenerateShadowRays(scene, sah, view, {.resolution = 16, .seed = 7})->rays);
  const std::string eval = Bytes(GenerateShadowRays(scene, sah, view, {.resolution = 48, .seed = 2})->rays);
  std::map<std::string, std::string> got;
  for (const std::string mode : {"fresh", "restrict", "occluders"}) {  // occluders: fresh, with the occluder split
    SCOPED_TRACE(mode);
    TempDir dir;
    ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--sample-traffic", "0", "--srdh-silent", mode == "restrict" ? "restrict" : "fresh",
                                        "--srdh-occluders", mode == "occluders" ? "true" : "false"});
    ASSERT_TRUE(server.ok()) << server.Log();
    v1::RebuildStatus done;
    const std::string id = UploadAndRebuild(server, room, train, &done);
    ASSERT_FALSE(id.empty());
    if (mode == "restrict") EXPECT_GT(done.restricted_subtrees(), 0u) << "the room's silent subtrees come from its SAH tree";
    else EXPECT_EQ(done.restricted_subtrees(), 0u);
    client::Client c(server.Address());
    auto sah_answers = c.Occluded(id, eval, v1::TREE_SAH);
    ASSERT_TRUE(sah_answers.ok()) << sah_answers.status();
    for (v1::Layout layout : {v1::LAYOUT_BINARY, v1::LAYOUT_WIDE}) {
      auto r = c.Occluded(id, eval, v1::TREE_SRDH, v1::KERNEL_FRONT_TO_BACK, false, layout);
      ASSERT_TRUE(r.ok()) << r.status();
      EXPECT_EQ(r->occluded(), sah_answers->occluded()) << "the rebuilt tree answers as the SAH tree does";
      got[mode] = r->occluded();
    }
  }
  EXPECT_EQ(got["fresh"], got["restrict"]);
  EXPECT_EQ(got["fresh"], got["occluders"]);
  auto bad = srdh::testing::Sh(std::string(std::getenv("SRDH_SERVER_BIN")) + " --srdh-silent sometimes");
  EXPECT_NE(bad.code, 0);
  EXPECT_THAT(bad.err + bad.out, HasSubstr("--srdh-silent"));
}

TEST(ServerTest, NewerRebuildSupersedesOlder) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  auto info = c.Upload(SceneDir("bedroom"));
  ASSERT_TRUE(info.ok());
  // The bedroom's rebuild takes long enough by itself; the small room's needs many rays.
  std::string rays;
  for (int i = 0; i < (srdh::testing::HaveSharedScenes() ? 1 : 16); ++i) rays += RefRays("bedroom");
  ASSERT_TRUE(c.SubmitRays(info->scene_id(), rays).ok());
  auto first = c.Rebuild(info->scene_id());
  auto second = c.Rebuild(info->scene_id());
  ASSERT_TRUE(first.ok() && second.ok());
  auto a = c.WatchRebuild(*first, nullptr);
  auto b = c.WatchRebuild(*second, nullptr);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->phase(), v1::PHASE_CANCELLED);
  EXPECT_THAT(a->error(), HasSubstr("superseded"));
  EXPECT_EQ(b->phase(), v1::PHASE_DONE);
  EXPECT_EQ(c.GetScene(info->scene_id())->version(), 2u);
}

TEST(ServerTest, RestartKeepsFinishedScenesAndDropsTornUploads) {
  TempDir dir;
  ServerProcess server(dir / "data");
  std::string room_id, sponza_id;
  // The second scene: sponza with the shared scenes, else the bundled courtyard.
  const srdh::testing::RefFixture& second = srdh::testing::SharedOrBundled("sponza-dabrovic", "courtyard");
  {
    client::Client c(server.Address());
    room_id = c.Upload(srdh::testing::BundledScenes() + "/room")->scene_id();
    sponza_id = c.Upload(second.dir)->scene_id();
    ASSERT_NE(room_id, sponza_id);
    ASSERT_TRUE(c.SubmitRays(sponza_id, second.RayBytes()).ok());
  }
  EXPECT_EQ(server.Restart(), 0) << "SIGTERM exits cleanly";
  {
    client::Client c(server.Address());
    auto list = c.ListScenes();
    ASSERT_TRUE(list.ok());
    EXPECT_EQ(list->size(), 2u);
    auto sponza = c.GetScene(sponza_id);
    ASSERT_TRUE(sponza.ok());
    EXPECT_EQ(sponza->ray_set_size(), second.rays.size()) << "the ray set survives";
    auto r = c.Occluded(sponza_id, second.RayBytes(), v1::TREE_SAH);
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(second.WrongAnswers(Unpack(*r)), 0u);
    // Start uploading a 17 MB scene and kill -9 the server halfway.
    grpc::ClientContext ctx;
    v1::SceneInfo out;
    auto writer = c.stub().UploadScene(&ctx, &out);
    v1::UploadSceneChunk head;
    head.mutable_header()->set_main_file("scene.obj");
    auto* f = head.mutable_header()->add_files();
    f->set_path("scene.obj");
    f->set_size(17284391);
    ASSERT_TRUE(writer->Write(head));
    std::string data;
    while (data.size() < (8u << 20)) data += "v 0.25 0.5 0.75\n";
    v1::UploadSceneChunk chunk;
    chunk.mutable_data()->set_path("scene.obj");
    chunk.mutable_data()->set_data(data.substr(0, 8 << 20));
    ASSERT_TRUE(writer->Write(chunk));
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    EXPECT_EQ(server.Stop(SIGKILL), -SIGKILL);
    writer->WritesDone();
    EXPECT_FALSE(writer->Finish().ok());
  }
  server.Start();
  client::Client c(server.Address());
  auto list = c.ListScenes();
  ASSERT_TRUE(list.ok());
  std::vector<std::string> ids;
  for (const auto& s : *list) ids.push_back(s.scene_id());
  EXPECT_THAT(ids, ::testing::UnorderedElementsAre(room_id, sponza_id));
  size_t staged = 0;  // staging/<replica>/ holds each replica's uploads in progress
  for (const auto& r : std::filesystem::directory_iterator(dir.path() / "data" / "staging"))
    for ([[maybe_unused]] const auto& e : std::filesystem::directory_iterator(r.path())) ++staged;
  EXPECT_EQ(staged, 0u) << "torn upload cleaned away";
  // A corrupted stored file is detected by its content hash and not served.
  server.Stop(SIGTERM);
  std::string main_file = srdh::testing::HaveSharedScenes() ? "scene.obj" : "scene.bin";
  std::filesystem::path obj = dir.path() / "data" / "scenes" / sponza_id / "files" / main_file;
  {
    std::fstream f(obj, std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(1000);
    f.put('#');  // same size, different content
  }
  server.Start();
  client::Client c2(server.Address());
  auto damaged = c2.GetScene(sponza_id);
  EXPECT_EQ(damaged.status().code(), absl::StatusCode::kDataLoss);
  EXPECT_THAT(damaged.status().message(), HasSubstr("does not match"));
  auto listed = c2.ListScenes();
  ASSERT_TRUE(listed.ok());
  ASSERT_EQ(listed->size(), 1u) << "a damaged scene is not listed";
  EXPECT_EQ((*listed)[0].scene_id(), room_id);
  EXPECT_TRUE(c2.GetScene(room_id).ok());
  EXPECT_THAT(server.Log(), HasSubstr("does not match"));
}

class BadInputTest : public ::testing::Test {
 protected:
  void SetUp() override {
    server_ = std::make_unique<ServerProcess>(dir_ / "data", std::vector<std::string>{"--max-rays-per-batch", "5000", "--max-scene-mib", "8", "--auto-rebuild", "false"});
    c_ = std::make_unique<client::Client>(server_->Address());
    auto info = c_->Upload(SceneDir("sponza-dabrovic"));
    ASSERT_TRUE(info.ok()) << info.status();
    id_ = info->scene_id();
  }
  void ExpectError(const absl::Status& s, absl::StatusCode code, const std::string& text) {
    EXPECT_EQ(s.code(), code) << s;
    EXPECT_THAT(std::string(s.message()), HasSubstr(text));
  }
  /// Nothing stored was lost or changed by the bad calls.
  void TearDown() override {
    if (!c_) return;
    auto r = c_->Occluded(id_, RefRays("sponza-dabrovic"), v1::TREE_SAH);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(WrongAnswers("sponza-dabrovic", Unpack(*r)), 0u);
    EXPECT_EQ(c_->ListScenes()->size(), 1u);
    EXPECT_EQ(server_->pid() > 0 && kill(server_->pid(), 0) == 0, true) << "server still running";
  }
  TempDir dir_;
  std::unique_ptr<ServerProcess> server_;
  std::unique_ptr<client::Client> c_;
  std::string id_;
};

TEST_F(BadInputTest, Queries) {
  std::vector<Ray> rays(10, Ray{{0, 1, 0}, 0, {0, 1, 0}, 10});
  rays[3].dir.y = std::numeric_limits<float>::quiet_NaN();
  ExpectError(c_->Occluded(id_, Bytes(rays)).status(), absl::StatusCode::kInvalidArgument, "rays: ray 3: direction is NaN");
  rays[3].dir.y = 1;
  rays[7].tmin = 20;
  ExpectError(c_->Occluded(id_, Bytes(rays)).status(), absl::StatusCode::kInvalidArgument, "ray 7: tmin is greater than tmax");
  ExpectError(c_->Occluded(id_, std::string(33, '\0')).status(), absl::StatusCode::kInvalidArgument, "not a whole number of 32-byte rays");
  ExpectError(c_->Occluded("nope", Bytes({})).status(), absl::StatusCode::kNotFound, "scene 'nope' not found");
  std::vector<Ray> many(6000, Ray{{0, 1, 0}, 0, {0, 1, 0}, 10});
  ExpectError(c_->Occluded(id_, Bytes(many)).status(), absl::StatusCode::kResourceExhausted, "--max-rays-per-batch 5000");
  ExpectError(c_->Occluded(id_, Bytes({}), v1::TREE_SRDH).status(), absl::StatusCode::kFailedPrecondition, "no SRDH tree yet");
  ExpectError(c_->Occluded(id_, Bytes({}), v1::TREE_EMBREE, v1::KERNEL_FRONT_TO_BACK, true).status(),
              absl::StatusCode::kInvalidArgument, "want_steps");
  ExpectError(c_->Occluded(id_, Bytes({}), static_cast<v1::Tree>(9)).status(), absl::StatusCode::kInvalidArgument, "tree");
  // Layouts: unknown values, and combinations the wide tree cannot serve, are named.
  ExpectError(c_->Occluded(id_, Bytes({}), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, static_cast<v1::Layout>(7)).status(),
              absl::StatusCode::kInvalidArgument, "layout: unknown value 7");
  ExpectError(c_->Occluded(id_, Bytes({}), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, true, v1::LAYOUT_WIDE).status(),
              absl::StatusCode::kInvalidArgument, "want_steps counts the binary traversal's steps");
  ExpectError(c_->Occluded(id_, Bytes({}), v1::TREE_SAH, v1::KERNEL_RANDOM, false, v1::LAYOUT_WIDE).status(),
              absl::StatusCode::kInvalidArgument, "the wide SAH tree keeps the order front-to-back");
  {
    // Every tree and layout answers the reference rays alike; auto resolves to Embree before a
    // rebuild has timed the trees, and want_steps moves it to a counted tree.
    std::string ref = RefRays("sponza-dabrovic");
    auto wide = c_->Occluded(id_, ref, v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_WIDE);
    auto binary = c_->Occluded(id_, ref, v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_BINARY);
    auto deflt = c_->Occluded(id_, ref, v1::TREE_AUTO);
    auto counted = c_->Occluded(id_, ref, v1::TREE_AUTO, v1::KERNEL_FRONT_TO_BACK, true);
    ASSERT_TRUE(wide.ok() && binary.ok() && deflt.ok() && counted.ok());
    EXPECT_EQ(wide->layout(), v1::LAYOUT_WIDE);
    EXPECT_EQ(wide->traversal_steps(), 0u) << "the fast path carries no counter";
    EXPECT_EQ(binary->layout(), v1::LAYOUT_BINARY);
    EXPECT_GT(binary->traversal_steps(), 0u);
    EXPECT_EQ(deflt->tree(), v1::TREE_EMBREE);
    EXPECT_EQ(counted->tree(), v1::TREE_SAH);
    EXPECT_EQ(counted->steps_size(), static_cast<int>(ref.size() / 32));
    EXPECT_EQ(WrongAnswers("sponza-dabrovic", Unpack(*wide)), 0u);
    EXPECT_EQ(wide->occluded(), binary->occluded());
    EXPECT_EQ(wide->occluded(), deflt->occluded());
  }
  rays[7].tmin = 0;
  rays[2].org.x = std::numeric_limits<float>::infinity();
  std::string good = RefRays("sponza-dabrovic").substr(0, 32 * 3000);
  auto stream = c_->OccludedStreamed(id_, good + Bytes(rays), 3000, 2);
  ExpectError(stream.status(), absl::StatusCode::kInvalidArgument, "batch 1: rays: ray 2: origin is NaN or infinite");
  ExpectError(c_->Intersect(id_, Bytes(rays)).status(), absl::StatusCode::kInvalidArgument, "ray 2");
  ExpectError(c_->Intersect("nope", Bytes({})).status(), absl::StatusCode::kNotFound, "nope");
  // Deadlines are honoured: a stream of batches that would take far longer than its
  // deadline ends with DEADLINE_EXCEEDED. (A single 1 us call is no test: gRPC's deadline
  // timer is coarser than a fast batch, and such a call may well answer OK.)
  {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(50));
    auto stream = c_->stub().OccludedStream(&ctx);
    v1::OccludedRequest req;
    req.set_scene_id(id_);
    req.set_rays(good);
    req.set_tree(v1::TREE_SAH);
    req.set_layout(v1::LAYOUT_BINARY);
    req.set_kernel(v1::KERNEL_RANDOM);
    req.set_want_steps(true);
    v1::OccludedResponse resp;
    auto started = std::chrono::steady_clock::now();
    for (int i = 0; i < 2000; ++i) {  // 6M rays: seconds of work
      req.set_batch(i);
      if (!stream->Write(req) || !stream->Read(&resp)) break;
    }
    stream->WritesDone();
    EXPECT_EQ(stream->Finish().error_code(), grpc::StatusCode::DEADLINE_EXCEEDED);
    EXPECT_LT(std::chrono::steady_clock::now() - started, std::chrono::seconds(2)) << "the stream stopped at its deadline";
  }
}

TEST_F(BadInputTest, Uploads) {
  TempDir files;
  srdh::testing::WriteText(files / "bad.gltf", "{\"asset\": {\"version\": \"2.0\"}, \"buffers\": [{\"uri\": \"missing.bin\"");
  ExpectError(c_->Upload(files / "bad.gltf").status(), absl::StatusCode::kInvalidArgument, "bad.gltf");
  srdh::testing::WriteText(files / "nan.obj", "v 0 0 0\nv nan 1 0\nv 0 1 0\nf 1 2 3\n");
  ExpectError(c_->Upload(files / "nan.obj").status(), absl::StatusCode::kInvalidArgument, "nan.obj: line 2");
  if (srdh::testing::HaveSharedScenes()) {  // the bedroom is over --max-scene-mib 8
    ExpectError(c_->Upload(srdh::testing::SharedScenes() + "/bedroom").status(), absl::StatusCode::kResourceExhausted,
                "--max-scene-mib");
  }
  ExpectError(c_->Upload(files / "absent.obj").status(), absl::StatusCode::kNotFound, "absent.obj");
  // Headers that lie.
  auto raw = [&](const v1::UploadSceneChunk& head, const std::vector<v1::UploadSceneChunk>& rest) {
    grpc::ClientContext ctx;
    v1::SceneInfo out;
    auto w = c_->stub().UploadScene(&ctx, &out);
    w->Write(head);
    for (const auto& r : rest) w->Write(r);
    w->WritesDone();
    grpc::Status s = w->Finish();
    return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
  };
  v1::UploadSceneChunk head;
  head.mutable_header()->set_main_file("a.obj");
  auto* f = head.mutable_header()->add_files();
  f->set_path("../a.obj");
  f->set_size(3);
  ExpectError(raw(head, {}), absl::StatusCode::kInvalidArgument, "must be relative, without '..'");
  f->set_path("b.obj");
  ExpectError(raw(head, {}), absl::StatusCode::kInvalidArgument, "main_file: 'a.obj' is not among header.files");
  f->set_path("a.obj");
  v1::UploadSceneChunk data;
  data.mutable_data()->set_path("a.obj");
  data.mutable_data()->set_data("v 0 0 0\n");
  ExpectError(raw(head, {data}), absl::StatusCode::kInvalidArgument, "more bytes than the header's 3");
  data.mutable_data()->set_data("v ");
  ExpectError(raw(head, {data}), absl::StatusCode::kInvalidArgument, "2 bytes sent, header said 3");
  ExpectError(raw(data, {}), absl::StatusCode::kInvalidArgument, "first chunk must be the header");
  v1::UploadSceneChunk tri;
  float pos[9] = {0, 0, 0, 1, 0, 0, 0, 1, 0};
  uint32_t idx[3] = {0, 1, 5};
  tri.mutable_header()->set_positions(std::string(reinterpret_cast<char*>(pos), sizeof(pos)));
  tri.mutable_header()->set_indices(std::string(reinterpret_cast<char*>(idx), sizeof(idx)));
  ExpectError(raw(tri, {}), absl::StatusCode::kInvalidArgument, "uses vertex 5 but there are only 3");
  idx[2] = 2;
  tri.mutable_header()->set_indices(std::string(reinterpret_cast<char*>(idx), sizeof(idx)));
  EXPECT_TRUE(raw(tri, {}).ok()) << "raw triangles upload";
  EXPECT_EQ(c_->ListScenes()->size(), 2u);
  ASSERT_TRUE(c_->DeleteScene(c_->ListScenes()->at(0).scene_id() == id_ ? c_->ListScenes()->at(1).scene_id()
                                                                         : c_->ListScenes()->at(0).scene_id()).ok());
}

TEST_F(BadInputTest, ContentIdsDoNotDependOnFileOrder) {
  // The foliage is three files (glTF, its buffer, a texture): sent in reverse order, the id
  // is the same, and it is what the client computes without uploading.
  std::string foliage = srdh::testing::BundledScenes() + "/foliage";
  absl::StatusOr<std::string> local = client::Client::SceneIdOf(foliage);
  ASSERT_TRUE(local.ok()) << local.status();
  auto forward = c_->Upload(foliage);
  ASSERT_TRUE(forward.ok()) << forward.status();
  EXPECT_EQ(forward->scene_id(), *local);
  ASSERT_TRUE(c_->DeleteScene(forward->scene_id()).ok());
  std::vector<std::string> files;
  for (const auto& e : std::filesystem::recursive_directory_iterator(foliage))
    if (e.is_regular_file() && e.path().filename() != "view.json") files.push_back(std::filesystem::relative(e.path(), foliage).string());
  std::sort(files.rbegin(), files.rend());
  ASSERT_GE(files.size(), 3u);
  grpc::ClientContext ctx;
  v1::SceneInfo info;
  auto writer = c_->stub().UploadScene(&ctx, &info);
  v1::UploadSceneChunk head;
  head.mutable_header()->set_main_file("scene.gltf");
  for (const std::string& f : files) {
    auto* e = head.mutable_header()->add_files();
    e->set_path(f);
    e->set_size(std::filesystem::file_size(std::filesystem::path(foliage) / f));
  }
  ASSERT_TRUE(writer->Write(head));
  for (const std::string& f : files) {
    v1::UploadSceneChunk chunk;
    chunk.mutable_data()->set_path(f);
    chunk.mutable_data()->set_data(*client::ReadFile((std::filesystem::path(foliage) / f).string()));
    ASSERT_TRUE(writer->Write(chunk));
  }
  writer->WritesDone();
  ASSERT_TRUE(writer->Finish().ok());
  EXPECT_EQ(info.scene_id(), *local) << "reverse order, same id";
  ASSERT_TRUE(c_->DeleteScene(info.scene_id()).ok());  // TearDown counts the fixture's scene only
  // An empty scene id is a bad argument, not an unknown scene.
  ExpectError(c_->GetScene("").status(), absl::StatusCode::kInvalidArgument, "scene_id: empty");
  ExpectError(c_->Occluded("", Bytes({})).status(), absl::StatusCode::kInvalidArgument, "scene_id: empty");
  ExpectError(c_->DeleteScene(""), absl::StatusCode::kInvalidArgument, "scene_id: empty");
}

TEST_F(BadInputTest, IntersectCarriesPackedArrays) {
  std::string rays = RefRays("sponza-dabrovic").substr(0, 32 * 1000);
  for (Ray& r : *reinterpret_cast<std::array<Ray, 1000>*>(rays.data())) r.tmax = std::numeric_limits<float>::infinity();
  auto full = c_->Intersect(id_, rays);
  ASSERT_TRUE(full.ok()) << full.status();
  ASSERT_EQ(full->hits_size(), 1000);
  ASSERT_EQ(full->t().size(), 4u * 1000);
  ASSERT_EQ(full->triangle().size(), 4u * 1000);
  ASSERT_EQ(full->uv().size(), 8u * 1000);
  ASSERT_EQ(full->normal().size(), 12u * 1000);
  const float* t = reinterpret_cast<const float*>(full->t().data());
  const uint32_t* tri = reinterpret_cast<const uint32_t*>(full->triangle().data());
  const float* uv = reinterpret_cast<const float*>(full->uv().data());
  size_t hits = 0;
  for (int i = 0; i < 1000; ++i) {
    EXPECT_EQ(t[i], full->hits(i).t());
    EXPECT_EQ(tri[i], full->hits(i).triangle());
    if (tri[i] == Hit::kNone) continue;
    ++hits;
    EXPECT_EQ(uv[2 * i], full->hits(i).u());
    EXPECT_EQ(uv[2 * i + 1], full->hits(i).v());
  }
  EXPECT_GT(hits, 0u);
  grpc::ClientContext ctx;
  v1::IntersectRequest req;
  req.set_scene_id(id_);
  req.set_rays(rays);
  req.set_packed_only(true);
  v1::IntersectResponse packed;
  ASSERT_TRUE(c_->stub().Intersect(&ctx, req, &packed).ok());
  EXPECT_EQ(packed.hits_size(), 0) << "packed_only: no per-hit messages";
  EXPECT_EQ(packed.t(), full->t());
  EXPECT_EQ(packed.normal(), full->normal());
  auto streamed = c_->IntersectStreamed(id_, rays, 300, 2);
  ASSERT_TRUE(streamed.ok()) << streamed.status();
  for (int i = 0; i < 1000; ++i) EXPECT_EQ((*streamed)[i].triangle, tri[i]) << i;
}

TEST_F(BadInputTest, WarningsComeOnceAndNameNoServerPath) {
  TempDir files;
  srdh::testing::WriteText(files / "w.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nusemtl nothere\nf 1 2 3\nusemtl nothere\nf 2 4 3\n"
                                            "usemtl other\nf 1 2 4\n");
  auto info = c_->Upload(files / "w.obj");
  ASSERT_TRUE(info.ok()) << info.status();
  std::vector<std::string> w(info->warnings().begin(), info->warnings().end());
  EXPECT_EQ(std::count_if(w.begin(), w.end(), [](const std::string& s) { return s.find("nothere") != std::string::npos; }), 1) << "once each";
  EXPECT_EQ(std::count_if(w.begin(), w.end(), [](const std::string& s) { return s.find("'other'") != std::string::npos; }), 1) << ::testing::PrintToString(w);
  for (const std::string& s : w) {
    EXPECT_EQ(s.find("staging"), std::string::npos) << s;
    EXPECT_EQ(s.find(std::string(dir_ / "data")), std::string::npos) << s;
  }
  ASSERT_TRUE(c_->DeleteScene(info->scene_id()).ok());
}

TEST_F(BadInputTest, ScenesRaysRebuildsStats) {
  ExpectError(c_->GetScene("nope").status(), absl::StatusCode::kNotFound, "scene 'nope' not found");
  ExpectError(c_->DeleteScene("nope"), absl::StatusCode::kNotFound, "nope");
  ExpectError(c_->Rebuild(id_).status(), absl::StatusCode::kFailedPrecondition, "representative rays");
  ExpectError(c_->Rebuild("nope").status(), absl::StatusCode::kNotFound, "nope");
  ExpectError(c_->WatchRebuild("rb-404", nullptr).status(), absl::StatusCode::kNotFound, "rb-404");
  ExpectError(c_->Stats("nope").status(), absl::StatusCode::kNotFound, "nope");
  std::vector<Ray> rays(4, Ray{{0, 1, 0}, 0, {0, 1, 0}, 10});
  rays[1].dir = {0, 0, 0};
  ExpectError(c_->SubmitRays(id_, Bytes(rays)).status(), absl::StatusCode::kInvalidArgument, "message 0 rays: ray 1: direction is zero");
  EXPECT_EQ(c_->GetScene(id_)->ray_set_size(), 0u) << "a bad batch is not half-applied";
  ExpectError(c_->SubmitRays("nope", Bytes(rays)).status(), absl::StatusCode::kNotFound, "nope");
}

}  // namespace
}  // namespace srdh

namespace srdh {
namespace {

TEST(ServerTest, IntersectFindsTheNearestHit) {
  TempDir dir;
  ServerProcess server(dir / "data");
  client::Client c(server.Address());
  // The living room (alpha-masked leaves) with the shared scenes; the closed bundled room without.
  std::string scene_dir = srdh::testing::HaveSharedScenes() ? srdh::testing::SharedScenes() + "/living-room"
                                                            : srdh::testing::BundledScenes() + "/room";
  auto info = c.Upload(scene_dir);
  ASSERT_TRUE(info.ok()) << info.status();
  // Rays from the view's camera through a grid of pixels (off the bundled room's integer grid,
  // whose edges a grid-aligned ray would graze).
  std::ifstream view(scene_dir + "/view.json");
  nlohmann::json v = nlohmann::json::parse(view);
  Vec3 eye{v["camera"]["eye"][0], v["camera"]["eye"][1], v["camera"]["eye"][2]};
  Vec3 target{v["camera"]["target"][0], v["camera"]["target"][1], v["camera"]["target"][2]};
  std::vector<Ray> rays;
  for (int i = 0; i < 20; ++i)
    for (int j = 0; j < 20; ++j)
      rays.push_back({eye, 0, Normalize(target - eye + Vec3{(i - 10) * 0.2f + 0.0137f, (j - 10) * 0.2f + 0.0071f, 0}), std::numeric_limits<float>::infinity()});
  auto r = c.Intersect(info->scene_id(), Bytes(rays));
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->hits_size(), 400);
  // Shadow rays from each hit back to the eye are not occluded by the hit surface itself,
  // and a ray stopped just short of each hit is not occluded at all.
  std::vector<Ray> shorter;
  int hits = 0;
  for (int k = 0; k < 400; ++k) {
    const auto& h = r->hits(k);
    if (h.triangle() == 0xffffffffu) continue;
    ++hits;
    EXPECT_GT(h.t(), 0);
    EXPECT_EQ(h.normal_size(), 3);
    EXPECT_NEAR(h.normal(0) * h.normal(0) + h.normal(1) * h.normal(1) + h.normal(2) * h.normal(2), 1.0, 1e-4);
    shorter.push_back({rays[k].org, 0, rays[k].dir, h.t() * 0.999f});
  }
  EXPECT_GT(hits, 300);
  auto occ = c.Occluded(info->scene_id(), Bytes(shorter), v1::TREE_EMBREE);
  ASSERT_TRUE(occ.ok());
  EXPECT_EQ(occ->occluded_count(), 0u) << "nothing lies before the closest hit";
}

TEST(ServerTest, SampledTrafficFillsTheRaySet) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  auto info = c.Upload(SceneDir("sponza-dabrovic"));
  ASSERT_TRUE(info.ok());
  grpc::ClientContext ctx;
  v1::OccludedRequest req;
  req.set_scene_id(info->scene_id());
  req.set_rays(RefRays("sponza-dabrovic"));
  req.set_sample_fraction(0.25f);
  v1::OccludedResponse resp;
  ASSERT_TRUE(c.stub().Occluded(&ctx, req, &resp).ok());
  // Each ray with probability 1/4: about a quarter of them (5 standard deviations).
  size_t rays = RefRays("sponza-dabrovic").size() / 32;
  uint64_t sampled = c.GetScene(info->scene_id())->ray_set_size();
  EXPECT_NEAR(double(sampled), rays / 4.0, 5 * std::sqrt(rays * 0.25 * 0.75));
  // Sampled rays are kept in memory and written at shutdown: they survive a restart.
  EXPECT_EQ(server.Restart(), 0);
  client::Client after(server.Address());
  EXPECT_EQ(after.GetScene(info->scene_id())->ray_set_size(), sampled);
}

TEST(ServerTest, AServerThatIsOnlyQueriedLearnsByDefault) {
  // Default flags, no SubmitRays, no Rebuild: the server samples 1% of the queries' rays into
  // the ray set, rebuilds on its own, and auto moves to a tree it timed.
  const std::string room = srdh::testing::BundledScenes() + "/room";
  Scene scene = *LoadScene(room);
  Bvh sah = *BuildSahBvh(scene);
  const std::string rays = Bytes(GenerateShadowRays(scene, sah, *LoadView(room + "/view.json"), {.resolution = 64, .seed = 3})->rays);
  TempDir dir;
  ServerProcess server(dir / "data");
  client::Client c(server.Address());
  auto info = c.Upload(room);
  ASSERT_TRUE(info.ok()) << info.status();
  auto first = c.Occluded(info->scene_id(), rays);
  ASSERT_TRUE(first.ok()) << first.status();
  uint64_t version = 1;
  for (int pass = 0; pass < 200 && version < 2; ++pass) {
    auto r = c.Occluded(info->scene_id(), rays);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(r->occluded(), first->occluded()) << "pass " << pass << ": the same answers on every tree";
    version = r->version();
    if (version < 2) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  EXPECT_EQ(version, 2u) << "no rebuild from sampled queries";
  auto stats = c.Stats(info->scene_id());
  ASSERT_TRUE(stats.ok()) << stats.status();
  ASSERT_EQ(stats->scenes_size(), 1);
  EXPECT_GE(stats->scenes(0).ray_set_size(), 256u) << "the ray set grew from the queries alone";
  EXPECT_NE(stats->scenes(0).auto_reason(), "") << "auto says what it answers with";
}

TEST(ServerTest, LimitsNameThemselves) {
  TempDir dir;
  bool shared = srdh::testing::HaveSharedScenes();
  // The staircase (262,661 triangles) over 100,000; without the shared scenes, the foliage
  // (824) over 500.
  std::string limit = shared ? "100000" : "500";
  ServerProcess server(dir / "data", {"--max-scenes", "1", "--max-triangles", limit});
  client::Client c(server.Address());
  auto big = c.Upload(shared ? srdh::testing::SharedScenes() + "/staircase" : srdh::testing::BundledScenes() + "/foliage");
  EXPECT_EQ(big.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(std::string(big.status().message()), HasSubstr("--max-triangles " + limit));
  ASSERT_TRUE(c.Upload(srdh::testing::BundledScenes() + "/room").ok());
  auto second = c.Upload(srdh::testing::BundledScenes() + "/courtyard");
  EXPECT_EQ(second.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(std::string(second.status().message()), HasSubstr("--max-scenes is 1"));
  if (!shared) return;  // the memory budget needs a scene bigger than 1 MiB
  TempDir dir2;
  ServerProcess tight(dir2 / "data", {"--memory-budget-mib", "1"});
  client::Client c2(tight.Address());
  auto mem = c2.Upload(srdh::testing::SharedScenes() + "/sponza-dabrovic");
  EXPECT_EQ(mem.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(std::string(mem.status().message()), HasSubstr("--memory-budget-mib"));
  EXPECT_TRUE(c2.ListScenes()->empty());
}

TEST(ServerTest, ClientSetsDeadlinesAndMetadataPerCall) {
  TempDir dir;
  srdh::testing::WriteText(dir / "tokens", "query-token-for-the-test-0001 write\n");
  ServerProcess server(dir / "data", {"--auth-tokens", dir / "tokens"});
  client::Client plain(server.Address());
  EXPECT_EQ(plain.ListScenes().status().code(), absl::StatusCode::kUnauthenticated);
  plain.SetCallOptions({.metadata = {{"authorization", "Bearer query-token-for-the-test-0001"}}});
  ASSERT_TRUE(plain.ListScenes().ok()) << "the metadata goes with every call";
  auto info = plain.Upload(SceneDir("sponza-dabrovic"));
  ASSERT_TRUE(info.ok()) << info.status();
  std::string rays;
  for (int i = 0; i < 150; ++i) rays += RefRays("sponza-dabrovic");  // 600k rays: far more than 50 ms counted
  client::CallOptions short_deadline = plain.call_options();
  short_deadline.timeout_seconds = 0.05;
  plain.SetCallOptions(short_deadline);
  auto t0 = std::chrono::steady_clock::now();
  auto r = plain.OccludedStreamed(info->scene_id(), rays, 4096, 2, v1::TREE_SAH, v1::KERNEL_RANDOM, true, v1::LAYOUT_BINARY);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kDeadlineExceeded) << r.status();
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(5));
}

TEST(ServerTest, SigtermDrainsInFlightCalls) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--threads", "1"});
  client::Client c(server.Address());
  const srdh::testing::RefFixture& f = srdh::testing::SharedOrBundled("bedroom", "room");
  auto info = c.Upload(f.dir);
  ASSERT_TRUE(info.ok());
  // A stream known to be open on the server (its first answer came back) when SIGTERM comes;
  // then more batches, each counted on the binary path so that the drain has work to wait for.
  grpc::ClientContext ctx;
  auto stream = c.stub().OccludedStream(&ctx);
  auto request = [&](uint64_t batch, int copies) {
    v1::OccludedRequest r;
    r.set_scene_id(info->scene_id());
    std::string rays;
    for (int i = 0; i < copies; ++i) rays += f.RayBytes();
    r.set_rays(rays);
    r.set_tree(v1::TREE_SAH);
    r.set_kernel(v1::KERNEL_FRONT_TO_BACK);
    r.set_layout(v1::LAYOUT_BINARY);
    r.set_want_steps(true);
    r.set_batch(batch);
    return r;
  };
  ASSERT_TRUE(stream->Write(request(0, 1)));
  v1::OccludedResponse first;
  ASSERT_TRUE(stream->Read(&first));
  EXPECT_EQ(first.ray_count(), f.rays.size());
  int code = -1;
  std::thread term([&] { code = server.Stop(SIGTERM); });  // returns when the server has exited
  std::this_thread::sleep_for(std::chrono::milliseconds(100));
  constexpr int kBatches = 6, kCopies = 16;
  for (int b = 1; b <= kBatches; ++b) ASSERT_TRUE(stream->Write(request(b, kCopies))) << "batch " << b;
  stream->WritesDone();
  for (int b = 1; b <= kBatches; ++b) {
    v1::OccludedResponse r;
    ASSERT_TRUE(stream->Read(&r)) << "batch " << b;
    EXPECT_EQ(r.batch(), static_cast<uint64_t>(b));
    ASSERT_EQ(r.ray_count(), kCopies * f.rays.size());
    std::vector<uint8_t> copy(f.rays.size());
    for (size_t i = 0; i < copy.size(); ++i) copy[i] = client::Bit(r.occluded(), (kCopies - 1) * f.rays.size() + i);
    EXPECT_EQ(f.WrongAnswers(copy), 0u) << "batch " << b;
  }
  grpc::Status done = stream->Finish();
  EXPECT_TRUE(done.ok()) << done.error_message();
  term.join();
  EXPECT_EQ(code, 0);
  EXPECT_THAT(server.Log(), HasSubstr("SIGTERM: draining"));
  // A call that starts after SIGTERM is refused, not hung: the server is gone.
  EXPECT_FALSE(c.ListScenes().ok());
}

/// One Occluded call whose rays are sampled into the ray set at `fraction`.
v1::OccludedResponse Query(client::Client& c, const std::string& id, const std::vector<Ray>& rays, v1::Tree tree, float fraction,
                           bool counted = false) {
  grpc::ClientContext ctx;
  v1::OccludedRequest req;
  req.set_scene_id(id);
  req.set_rays(Bytes(rays));
  req.set_tree(tree);
  req.set_sample_fraction(fraction);
  if (counted) req.set_layout(v1::LAYOUT_BINARY), req.set_want_steps(true);
  v1::OccludedResponse out;
  grpc::Status s = c.stub().Occluded(&ctx, req, &out);
  EXPECT_TRUE(s.ok()) << s.error_message();
  return out;
}

TEST(ServerTest, DriftOnLiveTrafficStartsARebuildAndStepsThenFall) {
  // Train on the room's view A; then the camera moves to B, across the room looking back.
  std::string room = srdh::testing::BundledScenes() + "/room";
  Scene scene = *LoadScene(room);
  Bvh sah = *BuildSahBvh(scene);
  View a = *LoadView(room + "/view.json"), b = a;
  Vec3 centre = scene.ComputeBounds().Center();
  b.camera.eye = centre + 0.6f * (centre - a.camera.eye);
  b.camera.eye.y = a.camera.eye.y;
  b.camera.target = a.camera.eye;
  std::vector<Ray> rays_a = GenerateShadowRays(scene, sah, a, {.resolution = 48, .seed = 2})->rays;
  std::vector<Ray> rays_b = GenerateShadowRays(scene, sah, b, {.resolution = 48, .seed = 3})->rays;
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "true", "--auto-rebuild-min-rays", "100000000", "--rebuild-drift", "0.05",
                                      "--drift-window-rays", "1024"});
  client::Client c(server.Address());
  std::string id = c.Upload(room)->scene_id();
  ASSERT_TRUE(c.SubmitRays(id, Bytes(rays_a)).ok());
  auto job = c.Rebuild(id);
  ASSERT_TRUE(job.ok());
  ASSERT_EQ(c.WatchRebuild(*job, nullptr)->phase(), v1::PHASE_DONE);
  ASSERT_EQ(c.GetScene(id)->version(), 2u);
  uint64_t b_before = Query(c, id, rays_b, v1::TREE_SRDH, 0, true).traversal_steps();
  // Traffic from A: the first windows of sampled rays; the gain holds, nothing rebuilds.
  for (int i = 0; i < 4; ++i) Query(c, id, rays_a, v1::TREE_AUTO, 0.25f);
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  EXPECT_EQ(c.GetScene(id)->version(), 2u) << "no drift on the view it was trained on";
  auto stats = c.Stats(id);
  ASSERT_TRUE(stats.ok());
  ASSERT_GE(stats->scenes(0).rebuilds_size(), 1);
  const v1::RebuildRecord& rec = stats->scenes(0).rebuilds(stats->scenes(0).rebuilds_size() - 1);
  EXPECT_GT(rec.observed_rays(), 2000u);
  EXPECT_GT(rec.observed_step_reduction(), 0.1) << "the SRDH tree's gain, seen on live rays";
  std::printf("on view A: predicted %.1f%%, observed %.1f%% on %llu live rays\n", 100 * rec.predicted_step_reduction(),
              100 * rec.observed_step_reduction(), (unsigned long long)rec.observed_rays());
  // Traffic from B: the gain falls, a rebuild starts on its own, and B then takes fewer steps.
  auto t0 = std::chrono::steady_clock::now();
  while (c.GetScene(id)->version() < 3 && std::chrono::steady_clock::now() - t0 < std::chrono::seconds(30)) {
    Query(c, id, rays_b, v1::TREE_AUTO, 0.25f);
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  auto after = c.Stats(id);
  for (const auto& r : after->scenes(0).rebuilds())
    std::printf("rebuild to v%llu: predicted %.1f%%, observed %.1f%% on %llu live rays\n", (unsigned long long)r.version(),
                100 * r.predicted_step_reduction(), 100 * r.observed_step_reduction(), (unsigned long long)r.observed_rays());
  ASSERT_EQ(c.GetScene(id)->version(), 3u) << server.Log();
  EXPECT_THAT(server.Log(), HasSubstr("the step reduction on live rays fell from"));
  uint64_t b_after = Query(c, id, rays_b, v1::TREE_SRDH, 0, true).traversal_steps();
  std::printf("view B: %llu steps on the tree trained on A, %llu after the drift rebuild\n", (unsigned long long)b_before,
              (unsigned long long)b_after);
  EXPECT_LT(b_after, b_before);
}

TEST(ServerTest, ARestartLoadsTheStoredSrdhTreeAndContinuesItsVersion) {
  TempDir dir;
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture("room");
  std::string rays = f.RayBytes(), id;
  auto srdh_answers = [&](client::Client& c) {
    auto r = c.Occluded(id, rays, v1::TREE_SRDH);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? Unpack(*r) : std::vector<uint8_t>();
  };
  std::vector<uint8_t> before;
  {
    ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
    client::Client c(server.Address());
    auto info = c.Upload(f.dir);
    ASSERT_TRUE(info.ok()) << info.status();
    id = info->scene_id();
    ASSERT_TRUE(c.SubmitRays(id, rays.substr(0, 600 * 32)).ok());
    auto job = c.Rebuild(id);
    ASSERT_TRUE(job.ok());
    auto done = c.WatchRebuild(*job, nullptr);
    ASSERT_TRUE(done.ok());
    ASSERT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
    EXPECT_EQ(done->version(), 2u);
    before = srdh_answers(c);
    EXPECT_EQ(f.WrongAnswers(before), 0u);
  }
  std::string tree = dir / ("data/scenes/" + id + "/srdh.tree");
  ASSERT_TRUE(std::filesystem::exists(tree)) << "the rebuild stored its tree";
  {
    // Auto-rebuild on: with the tree loaded there is nothing to rebuild at start.
    ServerProcess server(dir / "data");
    client::Client c(server.Address());
    auto info = c.GetScene(id);
    ASSERT_TRUE(info.ok());
    EXPECT_TRUE(info->has_srdh()) << "the SRDH tree is there at once, loaded, not rebuilt";
    EXPECT_EQ(info->version(), 2u) << "its version continues";
    EXPECT_EQ(srdh_answers(c), before) << "the same tree";
    auto stats = c.Stats(id);
    ASSERT_TRUE(stats.ok());
    EXPECT_EQ(stats->scenes(0).rebuilds_size(), 0) << "no rebuild ran at start";
    EXPECT_EQ(stats->scenes(0).version(), 2u) << "GetStats (and srdh_tree_version) name the loaded version";
    auto job = c.Rebuild(id);
    ASSERT_TRUE(job.ok());
    auto done = c.WatchRebuild(*job, nullptr);
    ASSERT_TRUE(done.ok());
    EXPECT_EQ(done->version(), 3u) << "versions stay strictly increasing across restarts";
  }
  {
    // A damaged tree file is refused, logged and left for a rebuild; the scene still serves.
    std::string bytes = srdh::testing::ReadText(tree);
    bytes[bytes.size() / 2] ^= 0x5a;
    srdh::testing::WriteText(tree, bytes);
    ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
    client::Client c(server.Address());
    auto info = c.GetScene(id);
    ASSERT_TRUE(info.ok());
    EXPECT_FALSE(info->has_srdh());
    EXPECT_THAT(server.Log(), HasSubstr("stored SRDH tree not used"));
    auto r = c.Occluded(id, rays, v1::TREE_SAH);
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(f.WrongAnswers(Unpack(*r)), 0u);
  }
}

TEST(ServerTest, ASceneKeepsItsDefaultPrecisionAcrossRestarts) {
  TempDir dir;
  std::string room = srdh::testing::BundledScenes() + "/room";
  std::string rays = srdh::testing::LoadRefFixture("room").RayBytes().substr(0, 64 * 32);
  std::string id;
  {
    ServerProcess server(dir / "data", {"--auto-rebuild", "false"});  // the server's default: fast
    client::Client c(server.Address());
    auto info = c.Upload(room, "", nullptr, v1::PRECISION_ROBUST);
    ASSERT_TRUE(info.ok()) << info.status();
    id = info->scene_id();
    EXPECT_EQ(info->default_precision(), v1::PRECISION_ROBUST);
    auto r = c.Occluded(id, rays, v1::TREE_SAH);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(r->precision(), v1::PRECISION_ROBUST) << "the scene's default, not the server's";
    auto f = c.Occluded(id, rays, v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_DEFAULT, v1::PRECISION_FAST);
    ASSERT_TRUE(f.ok());
    EXPECT_EQ(f->precision(), v1::PRECISION_FAST) << "a query that says wins";
  }
  {
    ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
    client::Client c(server.Address());
    auto info = c.GetScene(id);
    ASSERT_TRUE(info.ok()) << info.status();
    EXPECT_EQ(info->default_precision(), v1::PRECISION_ROBUST) << "kept in the manifest";
    bool said = false;
    for (const std::string& ch : info->choices()) said |= absl::StrContains(ch, "precision: robust");
    EXPECT_TRUE(said);
    // The same content again with another default replaces it; without one, it stays.
    auto again = c.Upload(room, "", nullptr, v1::PRECISION_FAST);
    ASSERT_TRUE(again.ok());
    EXPECT_TRUE(again->already_stored());
    EXPECT_EQ(again->default_precision(), v1::PRECISION_FAST);
    auto plain = c.Upload(room);
    ASSERT_TRUE(plain.ok());
    EXPECT_EQ(plain->default_precision(), v1::PRECISION_FAST);
    auto r = c.Occluded(id, rays, v1::TREE_SAH);
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(r->precision(), v1::PRECISION_FAST);
    auto bad = c.Upload(room, "", nullptr, static_cast<v1::Precision>(7));
    EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(bad.status().message()), HasSubstr("default_precision: unknown value 7"));
    auto still = c.GetScene(id);
    ASSERT_TRUE(still.ok());
    EXPECT_EQ(still->default_precision(), v1::PRECISION_FAST) << "a refused upload changes nothing";
  }
}

TEST(ServerTest, AlphaOpaqueAndStatsModes) {
  // The bundled foliage: alpha-tested leaves over a ground.
  const srdh::testing::RefFixture& f = srdh::testing::LoadRefFixture("foliage");
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--sample-traffic", "0"});
  client::Client c(server.Address());
  auto info = c.Upload(f.dir);
  ASSERT_TRUE(info.ok()) << info.status();
  std::string rays = f.RayBytes();
  auto ask = [&](v1::Tree tree, client::QueryModes modes, v1::Layout layout = v1::LAYOUT_DEFAULT) {
    auto r = c.Occluded(info->scene_id(), rays, tree, v1::KERNEL_FRONT_TO_BACK, false, layout, v1::PRECISION_DEFAULT, modes);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? *r : v1::OccludedResponse();
  };
  for (v1::Tree tree : {v1::TREE_SAH, v1::TREE_EMBREE}) {
    v1::OccludedResponse exact = ask(tree, {.alpha = v1::ALPHA_EXACT}), opaque = ask(tree, {.alpha = v1::ALPHA_OPAQUE});
    EXPECT_EQ(exact.alpha(), v1::ALPHA_EXACT);
    EXPECT_EQ(opaque.alpha(), v1::ALPHA_OPAQUE);
    EXPECT_EQ(f.WrongAnswers(Unpack(exact)), 0u) << "tree " << tree << ": exact is the reference";
    std::vector<uint8_t> e = Unpack(exact), o = Unpack(opaque);
    size_t flipped = 0;
    for (size_t i = 0; i < e.size(); ++i) {
      ASSERT_GE(o[i], e[i]) << "tree " << tree << " ray " << i << ": solid leaves never free a ray";
      flipped += o[i] != e[i];
    }
    EXPECT_GT(flipped, e.size() / 100) << "tree " << tree << ": the leaves' cutouts let light through";
    std::printf("foliage, tree %d: opaque flips %zu of %zu answers\n", tree, flipped, e.size());
  }
  // The server's default is exact, unless told otherwise.
  EXPECT_EQ(ask(v1::TREE_SAH, {}).alpha(), v1::ALPHA_EXACT);

  auto rays_counted = [&](const char* tree) {
    auto st = c.Stats(info->scene_id());
    EXPECT_TRUE(st.ok());
    uint64_t n = 0, wide = 0;
    for (const v1::TreeStats& t : st->scenes(0).trees())
      if (t.tree() == tree) n += t.rays(), wide += t.wide_counted_rays();
    return std::make_pair(n, wide);
  };
  const uint64_t batch = rays.size() / sizeof(Ray);
  auto before = rays_counted("sah");
  v1::OccludedResponse off = ask(v1::TREE_SAH, {.stats = v1::STATS_OFF});
  EXPECT_EQ(off.stats(), v1::STATS_OFF);
  EXPECT_EQ(rays_counted("sah"), before) << "stats off: nothing recorded";
  ask(v1::TREE_SAH, {.stats = v1::STATS_SAMPLED});
  EXPECT_EQ(rays_counted("sah").first, before.first + batch);
  EXPECT_EQ(rays_counted("sah").second, before.second) << "sampled counts no wide nodes";
  v1::OccludedResponse exact = ask(v1::TREE_SAH, {.stats = v1::STATS_EXACT}, v1::LAYOUT_WIDE);
  EXPECT_EQ(exact.stats(), v1::STATS_EXACT);
  EXPECT_GE(exact.wide_nodes(), batch) << "every ray visits the root at least";
  EXPECT_EQ(rays_counted("sah").second, before.second + batch);
  EXPECT_EQ(Unpack(exact), Unpack(off)) << "the counted kernel gives the same answers";

  for (auto [field, value] : {std::pair<int, int>{10, 9}, {11, 9}}) {
    auto bad = c.Occluded(info->scene_id(), rays.substr(0, 32), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_DEFAULT,
                          v1::PRECISION_DEFAULT,
                          {.alpha = field == 10 ? static_cast<v1::Alpha>(value) : v1::ALPHA_DEFAULT,
                           .stats = field == 11 ? static_cast<v1::StatsMode>(value) : v1::STATS_DEFAULT});
    EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(std::string(bad.status().message()), HasSubstr(field == 10 ? "alpha: unknown value 9" : "stats: unknown value 9"));
  }
}

TEST(ServerTest, ATinySceneIsScaledIntoFloatsRange) {
  // The tiled cube at 1e-25: the products of its coordinates underflow float. The server
  // stores it scaled by a power of two and says so; answers and hit distances are those of
  // the world scene, on every tree, and after a rebuild.
  TempDir dir;
  const double scale = 1e-25;
  Scene cube = srdh::testing::Place(srdh::testing::TiledCube(4), scale, 0);
  std::filesystem::create_directories(dir / "tiny");
  srdh::testing::WriteText(dir / "tiny/tiny.obj", srdh::testing::ObjText(cube));
  // From the centre to the middle of every triangle (t = 1 there), and twice as far.
  std::vector<Ray> rays;
  for (size_t f = 0; f < cube.indices.size(); f += 3) {
    Vec3 a = cube.positions[cube.indices[f]], b = cube.positions[cube.indices[f + 1]], c = cube.positions[cube.indices[f + 2]];
    rays.push_back({{0, 0, 0}, 0, (1.0f / 3) * (a + b + c), 2});
  }
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  auto info = c.Upload(dir / "tiny");
  ASSERT_TRUE(info.ok()) << info.status();
  bool scaled = false;
  for (const std::string& ch : info->choices()) scaled |= absl::StrContains(ch, "scaled by 2^");
  EXPECT_TRUE(scaled) << "GetScene says what was chosen";
  EXPECT_NEAR(info->bounds().max(0), scale, scale * 1e-6) << "bounds are reported in world coordinates";
  auto all_occluded = [&](v1::Tree tree) {
    auto r = c.Occluded(info->scene_id(), Bytes(rays), tree);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(r->occluded_count(), rays.size()) << "tree " << tree;
  };
  all_occluded(v1::TREE_SAH);
  all_occluded(v1::TREE_EMBREE);
  auto hits = c.Intersect(info->scene_id(), Bytes(rays));
  ASSERT_TRUE(hits.ok()) << hits.status();
  ASSERT_EQ(hits->t().size(), rays.size() * sizeof(float));
  const float* t = reinterpret_cast<const float*>(hits->t().data());
  for (size_t i = 0; i < rays.size(); ++i) ASSERT_NEAR(t[i], 1.0f, 1e-5f) << "ray " << i << ": t is that of the world ray";
  ASSERT_TRUE(c.SubmitRays(info->scene_id(), Bytes(rays)).ok());
  auto job = c.Rebuild(info->scene_id());
  ASSERT_TRUE(job.ok()) << job.status();
  auto done = c.WatchRebuild(*job, nullptr);
  ASSERT_TRUE(done.ok()) << done.status();
  ASSERT_EQ(done->phase(), v1::PHASE_DONE) << done->error();
  all_occluded(v1::TREE_SRDH);
  // A direction beyond float's range once scaled is rescaled by a power of two (its t
  // inversely): the ray from the centre along x still meets the face at x = 1e-25.
  std::vector<Ray> huge = {{{0, 0, 0}, 0, {1e17f, 0, 0}, 1}, {{0, 0, 0}, 0, {1e17f, 0, 0}, 1e-43f}};
  for (v1::Tree tree : {v1::TREE_SAH, v1::TREE_SRDH, v1::TREE_EMBREE}) {
    auto far = c.Occluded(info->scene_id(), Bytes(huge), tree);
    ASSERT_TRUE(far.ok()) << far.status();
    EXPECT_TRUE(client::Bit(far->occluded(), 0)) << "tree " << tree << ": the long ray reaches the face";
    EXPECT_FALSE(client::Bit(far->occluded(), 1)) << "tree " << tree << ": the ray that stops at 1e-26 does not";
  }
}

TEST(ServerTest, RobustPrecisionLetsNoRayOutOfAClosedMesh) {
  // The leak test's tiled cube (tests/closed_meshes.h), 6x6 quads per face, written as OBJ;
  // rays from its centre aimed exactly at every vertex and edge midpoint.
  TempDir dir;
  Scene cube = srdh::testing::Place(srdh::testing::TiledCube(6), 1, 0);
  std::filesystem::create_directories(dir / "cube");
  srdh::testing::WriteText(dir / "cube/cube.obj", srdh::testing::ObjText(cube));
  std::vector<Ray> rays;
  for (const Vec3& v : cube.positions) rays.push_back({{0, 0, 0}, 0, v, 2});
  for (size_t f = 0; f < cube.indices.size(); f += 3)
    for (int e = 0; e < 3; ++e) {
      Vec3 a = cube.positions[cube.indices[f + e]], b = cube.positions[cube.indices[f + (e + 1) % 3]];
      rays.push_back({{0, 0, 0}, 0, 0.5f * (a + b), 2});
    }
  ServerProcess server(dir / "data", {"--precision", "robust", "--auto-rebuild", "false"});
  client::Client c(server.Address());
  auto info = c.Upload(dir / "cube");
  ASSERT_TRUE(info.ok()) << info.status();
  for (v1::Tree tree : {v1::TREE_SAH, v1::TREE_EMBREE, v1::TREE_AUTO})
    for (v1::Layout layout : {v1::LAYOUT_DEFAULT, v1::LAYOUT_BINARY}) {
      if (tree == v1::TREE_EMBREE && layout == v1::LAYOUT_BINARY) continue;
      auto r = c.Occluded(info->scene_id(), Bytes(rays), tree, v1::KERNEL_FRONT_TO_BACK, false, layout, v1::PRECISION_ROBUST);
      ASSERT_TRUE(r.ok()) << r.status();
      EXPECT_EQ(r->occluded_count(), rays.size()) << "tree " << tree << " layout " << layout << ": no ray leaves";
      EXPECT_EQ(r->precision(), v1::PRECISION_ROBUST);
    }
  // The server's default (--precision robust) answers a query that does not say.
  auto d = c.Occluded(info->scene_id(), Bytes(rays), v1::TREE_SAH);
  ASSERT_TRUE(d.ok());
  EXPECT_EQ(d->precision(), v1::PRECISION_ROBUST);
  EXPECT_EQ(d->occluded_count(), rays.size());
  auto f = c.Occluded(info->scene_id(), Bytes(rays), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_DEFAULT, v1::PRECISION_FAST);
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(f->precision(), v1::PRECISION_FAST);
  std::printf("%zu rays at the vertices and edge midpoints of a tiled cube: FAST lets %llu out, ROBUST none\n", rays.size(),
              (unsigned long long)(rays.size() - f->occluded_count()));
  auto bad = c.Occluded(info->scene_id(), Bytes(rays), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_DEFAULT,
                        static_cast<v1::Precision>(7));
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(bad.status().message()), HasSubstr("precision: unknown value 7"));
}

TEST(ServerTest, MetricsEndpointHasTheSameFiguresAsGetStats) {
  TempDir dir;
  int port = 20000 + getpid() % 20000;
  ServerProcess server(dir / "data", {"--metrics-listen", "127.0.0.1:" + std::to_string(port)});
  client::Client c(server.Address());
  auto info = c.Upload(srdh::testing::BundledScenes() + "/room");
  ASSERT_TRUE(info.ok());
  std::string rays = RefRays("sponza-dabrovic");
  ASSERT_TRUE(c.Occluded(info->scene_id(), rays, v1::TREE_SAH).ok());
  const std::string body = srdh::testing::HttpGet(port, "/metrics");
  ASSERT_THAT(body, HasSubstr("200")) << "GET /metrics on 127.0.0.1:" << port;
  std::string line = "srdh_rays_total{scene=\"" + info->scene_id() + "\",tree=\"sah\"} 4096";
  EXPECT_THAT(body, HasSubstr(line));
  auto stats = c.Stats(info->scene_id());
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->scenes(0).trees(0).rays(), 4096u);
  EXPECT_THAT(body, HasSubstr("srdh_batch_latency_seconds{scene=\"" + info->scene_id() + "\",tree=\"sah\",batch_rays=\"+Inf\",quantile=\"0.99\"}"));
  EXPECT_THAT(body, HasSubstr("srdh_tree_version{scene=\"" + info->scene_id() + "\"} 1"));
  EXPECT_THAT(body, Not(HasSubstr("version=\""))) << "no label per tree version: it would grow with every rebuild";
}

}  // namespace
}  // namespace srdh
