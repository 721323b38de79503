// srdh-tool as users run it: a real process, real files.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <sys/wait.h>

#include <cstdio>
#include <nlohmann/json.hpp>

#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;

struct Result {
  int code;
  std::string out;  ///< stdout
  std::string err;  ///< stderr
};

Result RunTool(const std::string& args) {
  srdh::testing::TempDir dir;
  const char* tool = std::getenv("SRDH_TOOL");
  EXPECT_TRUE(tool) << "SRDH_TOOL not set (run through ctest)";
  std::string cmd = std::string(tool ? tool : "srdh-tool") + " " + args + " >" + (dir / "out") + " 2>" + (dir / "err");
  int status = std::system(cmd.c_str());
  return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, srdh::testing::ReadText(dir / "out"),
          srdh::testing::ReadText(dir / "err")};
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
  Result no_train = RunTool("trace " + Room() + " --rays " + (dir / "e.rays") + " --tree srdh --out " + (dir / "x.occ"));
  EXPECT_EQ(no_train.code, 1);
  EXPECT_THAT(no_train.err, HasSubstr("--train"));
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
