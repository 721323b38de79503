// srdh-tool as users run it: a real process, real files.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cstdio>
#include <nlohmann/json.hpp>

#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;

using Result = srdh::testing::CommandResult;

Result RunTool(const std::string& args) {
  const char* tool = std::getenv("SRDH_TOOL");
  EXPECT_TRUE(tool) << "SRDH_TOOL not set (run through ctest)";
  return srdh::testing::Sh(std::string(tool ? tool : "srdh-tool") + " " + args);
}

std::string Room() { return srdh::testing::BundledScenes() + "/room"; }

TEST(SrdhToolTest, InfoJsonHasTheTriangleCount) {
  Result r = RunTool("info " + Room() + " --json");
  ASSERT_EQ(r.code, 0) << r.err;
  nlohmann::json j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["triangles"], 204);
  EXPECT_GT(j["tree_depth"].get<int>(), 1);
  EXPECT_GT(j["sah_cost"].get<double>(), 1.0);
  EXPECT_GT(j["scene_bytes_per_triangle"].get<double>(), 12.0);  // 12 bytes of indices at least
  EXPECT_GE(j["sah_build_ms"].get<double>(), 0.0);
  Result text = RunTool("info " + Room());
  EXPECT_THAT(text.out, HasSubstr("triangles        204"));
  EXPECT_THAT(text.out, HasSubstr("bytes/triangle"));
}

TEST(SrdhToolTest, RaysThenTraceOnEveryTreeAndKernel) {
  srdh::testing::TempDir dir;
  Result rays = RunTool("rays " + Room() + " --view " + Room() + "/view.json --res 32 --out " + (dir / "r.rays"));
  ASSERT_EQ(rays.code, 0) << rays.err;
  size_t bytes = std::filesystem::file_size(dir / "r.rays");
  ASSERT_GT(bytes, 0u);
  ASSERT_EQ(bytes % 32, 0u);
  std::string reference;
  for (std::string tree_kernel : {"--tree embree", "--tree sah --kernel left", "--tree sah --kernel right",
                                  "--tree sah --kernel random", "--tree sah --kernel front-to-back",
                                  "--tree sah --kernel back-to-front", "--tree sah --kernel right --layout binary",
                                  "--tree sah --kernel right --layout wide4", "--tree sah --kernel right --layout wide8",
                                  "--tree sah --layout wide8 --simd sse2"}) {
    Result t = RunTool("trace " + Room() + " --rays " + (dir / "r.rays") + " --out " + (dir / "o.occ") + " " +
                   tree_kernel + " --stats-json " + (dir / "s.json"));
    ASSERT_EQ(t.code, 0) << tree_kernel << ": " << t.err;
    std::string occ = srdh::testing::ReadText(dir / "o.occ");
    EXPECT_EQ(occ.size(), bytes / 32);
    if (reference.empty()) reference = occ;
    EXPECT_EQ(occ, reference) << tree_kernel << " answers differently from Embree";
    nlohmann::json s = nlohmann::json::parse(srdh::testing::ReadText(dir / "s.json"));
    EXPECT_EQ(s["rays"], bytes / 32);
    EXPECT_EQ(s["occluded"], std::count(occ.begin(), occ.end(), '\1'));
    EXPECT_GT(s["seconds"].get<double>(), 0.0);
    if (tree_kernel == "--tree embree") {
      EXPECT_TRUE(s["traversal_steps"].is_null());
    }
    else EXPECT_GE(s["traversal_steps"].get<uint64_t>(), bytes / 32);
    if (tree_kernel.find("--layout wide") != std::string::npos) {
      EXPECT_EQ(s["layout"], tree_kernel.find("wide4") != std::string::npos ? "wide4" : "wide8") << tree_kernel;
      EXPECT_GE(s["wide"]["nodes_visited"].get<uint64_t>(), bytes / 32) << "the counted wide variant";
      if (tree_kernel.find("sse2") != std::string::npos) {
        EXPECT_EQ(s["wide"]["simd"], "sse2");
      }
    }
    if (tree_kernel.find("random") != std::string::npos) {
      EXPECT_EQ(s["layout"], "binary") << "random has no wide layout";
    }
  }
  // A SIMD path the name of which is unknown is refused, naming it.
  Result bad = RunTool("--simd avx9 trace " + Room() + " --rays " + (dir / "r.rays") + " --out " + (dir / "o.occ"));
  EXPECT_EQ(bad.code, 2);
  EXPECT_THAT(bad.err, HasSubstr("unknown SIMD path 'avx9'"));
  Result info = RunTool("info " + Room());
  EXPECT_THAT(info.out, HasSubstr("cpu supports: sse2"));
  // SRDH_SIMD naming no path is ignored, and the line says so.
  setenv("SRDH_SIMD", "bogus", 1);
  Result ignored = RunTool("info " + Room());
  unsetenv("SRDH_SIMD");
  EXPECT_THAT(ignored.out, HasSubstr("SRDH_SIMD=bogus ignored: unknown"));
  setenv("SRDH_SIMD", "sse2", 1);
  Result forced = RunTool("info " + Room() + " --json");
  unsetenv("SRDH_SIMD");
  EXPECT_THAT(forced.out, HasSubstr("\"simd\": \"sse2\""));
}

TEST(SrdhToolTest, StreamLayoutsAnswerAsWideAndReportTheirCounters) {
  srdh::testing::TempDir dir;
  ASSERT_EQ(RunTool("rays " + Room() + " --view " + Room() + "/view.json --res 48 --out " + (dir / "r.rays")).code, 0);
  const uint64_t n = std::filesystem::file_size(dir / "r.rays") / 32;
  auto trace = [&](const std::string& name, const std::string& args) {
    Result t = RunTool("trace " + Room() + " --rays " + (dir / "r.rays") + " --out " + (dir / (name + ".occ")) + " " + args +
                       " --stats-json " + (dir / (name + ".json")));
    EXPECT_EQ(t.code, 0) << args << ": " << t.err;
    return t.code == 0 ? nlohmann::json::parse(srdh::testing::ReadText(dir / (name + ".json"))) : nlohmann::json::object();
  };
  auto occ = [&](const std::string& name) { return srdh::testing::ReadText(dir / (name + ".occ")); };
  nlohmann::json wide = trace("wide", "--layout wide8"), stream = trace("stream", "--layout wide8-stream");
  ASSERT_TRUE(stream.contains("stream")) << stream.dump();
  EXPECT_EQ(stream["layout"], "wide8-stream");
  EXPECT_EQ(stream["occluded"], wide["occluded"]);
  EXPECT_GT(stream["occluded"].get<uint64_t>(), 0u);
  EXPECT_EQ(occ("stream"), occ("wide")) << "the same answer for every ray";
  EXPECT_EQ(stream["traversal_steps"], wide["traversal_steps"]) << "the binary tree's steps, from the same order";
  EXPECT_FALSE(wide.contains("stream"));
  // The defaults (StreamParams): groups of 64, one cached occluder per octant, one by one at 2 rays or fewer.
  const nlohmann::json& sc = stream["stream"];
  EXPECT_EQ(sc["width"], 64);
  EXPECT_EQ(sc["cache"], 1);
  EXPECT_EQ(sc["single_below"], 2);
  EXPECT_GE(sc["groups"].get<uint64_t>(), (n + 63) / 64);
  EXPECT_GT(sc["group_nodes"].get<uint64_t>(), 0u);
  EXPECT_DOUBLE_EQ(sc["group_nodes_per_ray"].get<double>(), sc["group_nodes"].get<double>() / n);
  EXPECT_EQ(sc["cache_probes"], n) << "every ray asks the cache first";
  // The room's shadow rays are mostly blocked by the same walls: the cache answers many.
  EXPECT_GT(sc["cache_hits"].get<uint64_t>(), 0u);
  EXPECT_LE(sc["cache_hits"].get<uint64_t>(), sc["cache_probes"].get<uint64_t>());
  EXPECT_DOUBLE_EQ(sc["cache_hit_rate"].get<double>(), sc["cache_hits"].get<double>() / sc["cache_probes"].get<double>());
  EXPECT_GT(stream["wide"]["nodes_visited"].get<uint64_t>(), 0u);
  // Other settings walk differently, never answer differently.
  nlohmann::json single = trace("single", "--layout wide8-stream --stream-width 1 --stream-cache 0 --stream-single-below 0");
  EXPECT_EQ(occ("single"), occ("wide"));
  EXPECT_EQ(single["stream"]["width"], 1);
  EXPECT_EQ(single["stream"]["groups"], n) << "groups of one ray";
  EXPECT_EQ(single["stream"]["cache_probes"], 0) << "no cache, no probe";
  EXPECT_EQ(single["wide"]["nodes_visited"], wide["wide"]["nodes_visited"]) << "no cache: each ray's own walk";
  nlohmann::json narrow = trace("narrow", "--layout wide4-stream --stream-width 16 --stream-cache 16 --stream-single-below 64 --precision robust");
  nlohmann::json robust = trace("robust", "--layout wide4 --precision robust");
  EXPECT_EQ(narrow["layout"], "wide4-stream");
  EXPECT_EQ(occ("narrow"), occ("robust"));
  // `stream` is the wide tree of this CPU's width, as a stream.
  Result info = RunTool("info " + Room() + " --json");
  ASSERT_EQ(info.code, 0) << info.err;
  nlohmann::json deflt = trace("default", "--layout stream");
  EXPECT_EQ(deflt["layout"], nlohmann::json::parse(info.out)["wide_layout"].get<std::string>() + "-stream");
  EXPECT_EQ(occ("default"), occ("wide"));
  // Settings out of range, or for a walk that does not read them, are refused, naming the option.
  for (const char* bad : {"--stream-width 0", "--stream-width 65", "--stream-cache 17", "--stream-single-below -1"}) {
    Result r = RunTool("trace " + Room() + " --rays " + (dir / "r.rays") + " --out " + (dir / "x.occ") + " --layout wide8-stream " + bad);
    EXPECT_NE(r.code, 0) << bad;
    EXPECT_THAT(r.err, HasSubstr(std::string(bad).substr(0, std::string(bad).find(' ')) + ": Value")) << bad;
    EXPECT_THAT(r.err, HasSubstr("not in range")) << bad;
  }
  Result unread = RunTool("trace " + Room() + " --rays " + (dir / "r.rays") + " --out " + (dir / "x.occ") + " --layout wide8 --stream-cache 4");
  EXPECT_EQ(unread.code, 1);
  EXPECT_THAT(unread.err, HasSubstr("layout wide8 is walked one ray at a time"));
  Result help = RunTool("trace --help");
  for (const char* word : {"wide8-stream", "--stream-width", "--stream-cache", "--stream-single-below"}) EXPECT_THAT(help.out, HasSubstr(word));
}

TEST(SrdhToolTest, TraceWithAnSrdhTreeTrainedOnAPreRender) {
  srdh::testing::TempDir dir;
  ASSERT_EQ(RunTool("rays " + Room() + " --view " + Room() + "/view.json --res 16 --out " + (dir / "t.rays")).code, 0);
  ASSERT_EQ(RunTool("rays " + Room() + " --view " + Room() + "/view.json --res 64 --out " + (dir / "e.rays")).code, 0);
  Result embree = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --out " + (dir / "ref.occ") + " --tree embree");
  ASSERT_EQ(embree.code, 0) << embree.err;
  Result sah = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --out " + (dir / "sah.occ") +
                       " --kernel right --stats-json " + (dir / "sah.json"));
  ASSERT_EQ(sah.code, 0) << sah.err;
  Result srdh = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --train " + (dir / "t.rays") +
                        " --out " + (dir / "srdh.occ") + " --stats-json " + (dir / "srdh.json"));
  ASSERT_EQ(srdh.code, 0) << srdh.err;
  EXPECT_EQ(srdh::testing::ReadText(dir / "srdh.occ"), srdh::testing::ReadText(dir / "ref.occ"));
  nlohmann::json j = nlohmann::json::parse(srdh::testing::ReadText(dir / "srdh.json"));
  for (const char* stage : {"sah", "all_hits", "srdh"}) EXPECT_GE(j["build_ms"][stage].get<double>(), 0.0) << stage;
  EXPECT_EQ(j["kernel"], "stored");
  nlohmann::json base = nlohmann::json::parse(srdh::testing::ReadText(dir / "sah.json"));
  // The room's best SAH order is right-first; SRDH from a 16x16 pre-render beats it.
  EXPECT_LT(j["traversal_steps"].get<uint64_t>(), base["traversal_steps"].get<uint64_t>());
  EXPECT_EQ(j["srdh_silent"], "fresh");
  EXPECT_EQ(j["srdh_restricted_subtrees"].get<uint64_t>(), 0u);
  EXPECT_EQ(j["srdh"]["occluders"]["on"], false);
  EXPECT_EQ(j["srdh"]["occluders"]["nodes"].get<uint64_t>(), 0u);
  // The occluder split: the same answers, and what it did said.
  Result occ = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --train " + (dir / "t.rays") +
                       " --srdh-occluders true --out " + (dir / "o.occ") + " --stats-json " + (dir / "o.json"));
  ASSERT_EQ(occ.code, 0) << occ.err;
  EXPECT_EQ(srdh::testing::ReadText(dir / "o.occ"), srdh::testing::ReadText(dir / "ref.occ"));
  nlohmann::json oj = nlohmann::json::parse(srdh::testing::ReadText(dir / "o.json"));
  EXPECT_EQ(oj["srdh"]["occluders"]["on"], true);
  EXPECT_GE(oj["srdh"]["occluders"]["triangles"].get<uint64_t>(), oj["srdh"]["occluders"]["nodes"].get<uint64_t>());
  // Silent subtrees restricted from the SAH tree: the same answers, and said so; with spatial
  // splits the SAH tree cannot be restricted, and the tool says what it did instead.
  Result restricted = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --train " + (dir / "t.rays") +
                              " --srdh-silent restrict --out " + (dir / "r.occ") + " --stats-json " + (dir / "r.json"));
  ASSERT_EQ(restricted.code, 0) << restricted.err;
  EXPECT_EQ(srdh::testing::ReadText(dir / "r.occ"), srdh::testing::ReadText(dir / "ref.occ"));
  nlohmann::json r = nlohmann::json::parse(srdh::testing::ReadText(dir / "r.json"));
  EXPECT_EQ(r["srdh_silent"], "restrict");
  EXPECT_GT(r["srdh_restricted_subtrees"].get<uint64_t>(), 0u);
  Result split = RunTool("--spatial-splits trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --train " + (dir / "t.rays") +
                         " --srdh-silent restrict --out " + (dir / "s.occ") + " --stats-json " + (dir / "s.json"));
  ASSERT_EQ(split.code, 0) << split.err;
  nlohmann::json sj = nlohmann::json::parse(srdh::testing::ReadText(dir / "s.json"));
  if (sj["srdh_silent"] == "fresh") EXPECT_THAT(split.err, HasSubstr("cannot be restricted"));
  Result bad = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --train " + (dir / "t.rays") +
                       " --srdh-silent sometimes --out " + (dir / "b.occ"));
  EXPECT_NE(bad.code, 0);
  EXPECT_THAT(bad.err + bad.out, HasSubstr("--srdh-silent"));
  Result no_train = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --out " + (dir / "x.occ"));
  EXPECT_EQ(no_train.code, 1);
  EXPECT_THAT(no_train.err, HasSubstr("--train"));
}

TEST(SrdhToolTest, TheSrdhTreesWideLayoutIsCollapsedForItsTrainingRaysAsTheServers) {
  // The tree the server serves: the wide collapse chosen for the ray set by default; greedy
  // on request. Same answers; on the training rays the collapse for them is never dearer.
  srdh::testing::TempDir dir;
  ASSERT_EQ(RunTool("rays " + Room() + " --view " + Room() + "/view.json --res 16 --out " + (dir / "t.rays")).code, 0);
  auto trace = [&](const std::string& rays, const std::string& extra, const std::string& name) {
    Result r = RunTool("trace " + Room() + " --rays " + rays + " --tree srdh --train " + (dir / "t.rays") + " --layout wide8 --out " +
                       (dir / (name + ".occ")) + " --stats-json " + (dir / (name + ".json")) + extra);
    EXPECT_EQ(r.code, 0) << r.err;
    return nlohmann::json::parse(srdh::testing::ReadText(dir / (name + ".json")));
  };
  nlohmann::json rays = trace(dir / "t.rays", "", "rays"), greedy = trace(dir / "t.rays", " --wide-collapse greedy", "greedy");
  EXPECT_EQ(rays["wide"]["collapse"], "rays");
  EXPECT_EQ(greedy["wide"]["collapse"], "greedy");
  EXPECT_EQ(srdh::testing::ReadText(dir / "rays.occ"), srdh::testing::ReadText(dir / "greedy.occ"));
  EXPECT_LE(rays["wide"]["nodes_visited"].get<uint64_t>() + rays["wide"]["leaves_visited"].get<uint64_t>(),
            greedy["wide"]["nodes_visited"].get<uint64_t>() + greedy["wide"]["leaves_visited"].get<uint64_t>());
  Result bad = RunTool("trace " + Room() + " --rays " + (dir / "t.rays") + " --tree srdh --train " + (dir / "t.rays") +
                       " --wide-collapse sometimes --out " + (dir / "b.occ"));
  EXPECT_NE(bad.code, 0);
  EXPECT_THAT(bad.err + bad.out, HasSubstr("--wide-collapse"));
}

TEST(SrdhToolTest, ErrorsAreClearAndExitNonZero) {
  srdh::testing::TempDir dir;
  Result missing = RunTool("info " + (dir / "nothing.obj"));
  EXPECT_EQ(missing.code, 1);
  EXPECT_THAT(missing.err, HasSubstr("nothing.obj: no such file or directory"));
  srdh::testing::WriteText(dir / "bad.rays", std::string(40, '\0'));
  Result bad = RunTool("trace " + Room() + " --rays " + (dir / "bad.rays") + " --out " + (dir / "o.occ"));
  EXPECT_EQ(bad.code, 1);
  EXPECT_THAT(bad.err, HasSubstr("not a whole number of 32-byte rays"));
  Result kernel = RunTool("trace " + Room() + " --rays x --out y --kernel sideways");
  EXPECT_NE(kernel.code, 0);
  EXPECT_THAT(kernel.err, HasSubstr("sideways"));
  Result none = RunTool("");
  EXPECT_NE(none.code, 0);
}

TEST(SrdhToolTest, HelpTeachesEachCommand) {
  Result help = RunTool("--help");
  EXPECT_EQ(help.code, 0);
  for (const char* word : {"info", "rays", "trace", "Examples"}) EXPECT_THAT(help.out, HasSubstr(word));
  Result trace = RunTool("trace --help");
  for (const char* word : {"--kernel", "--tree", "--stats-json", "front-to-back"}) EXPECT_THAT(trace.out, HasSubstr(word));
}

}  // namespace
}  // namespace srdh
