// The service as outside tools see it: the srdh CLI, grpcurl (reflection), the health
// check, and a ghz load run. The tools come from deploy/install-go-tools.sh.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <sys/wait.h>

#include <nlohmann/json.hpp>

#include "fixtures/server_process.h"
#include "ref_fixture.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;

using Result = srdh::testing::CommandResult;
using srdh::testing::Sh;

std::string Tool(const std::string& name) {
  const char* dir = std::getenv("SRDH_TOOLS_DIR");
  std::string path = std::string(dir ? dir : "") + "/" + name;
  EXPECT_TRUE(std::filesystem::exists(path)) << path << " missing: run deploy/install-go-tools.sh (deploy/test.sh does)";
  return path;
}

std::string Cli() { return std::getenv("SRDH_CLI"); }

std::string LastLine(const std::string& s) {
  std::string t = s;
  while (!t.empty() && t.back() == '\n') t.pop_back();
  return t.substr(t.rfind('\n') + 1);
}

TEST(CliTest, UploadQuerySubmitRebuildStats) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  std::string srv = " --server " + server.Address() + " ";
  // Sponza and its ref64 files, or the bundled courtyard with the same files made here.
  const srdh::testing::RefFixture& fixture = srdh::testing::SharedOrBundled("sponza-dabrovic", "courtyard");
  std::string scene = fixture.dir, refs = scene;
  if (!srdh::testing::HaveSharedScenes()) {
    refs = dir / "refs";
    std::filesystem::create_directories(refs);
    fixture.WriteFiles(refs);
  }
  Result up = Sh(Cli() + srv + "upload " + scene);
  ASSERT_EQ(up.code, 0) << up.err;
  std::string id = LastLine(up.out);
  ASSERT_EQ(id.size(), 64u) << up.out;
  Result list = Sh("SRDH_SERVER=" + server.Address() + " " + Cli() + " scenes");  // the server from the environment
  ASSERT_EQ(list.code, 0) << list.err;
  EXPECT_EQ(LastLine(list.out), id);
  Result q = Sh(Cli() + srv + "query " + id + " --rays " + refs + "/ref64.rays --out " + (dir / "o.occ") + " --tree sah --stats-json " + (dir / "q.json"));
  ASSERT_EQ(q.code, 0) << q.err;
  std::string ref = srdh::testing::ReadText(refs + "/ref64.occ"), dc = srdh::testing::ReadText(refs + "/ref64.dc");
  std::string got = srdh::testing::ReadText(dir / "o.occ");
  ASSERT_EQ(got.size(), ref.size());
  for (size_t i = 0; i < ref.size(); ++i)
    if (!dc[i]) {
      ASSERT_EQ(got[i], ref[i]) << "ray " << i;
    }
  nlohmann::json qj = nlohmann::json::parse(srdh::testing::ReadText(dir / "q.json"));
  EXPECT_EQ(qj["rays"], ref.size());
  Result sub = Sh(Cli() + srv + "rays submit " + id + " --rays " + refs + "/ref64.rays");
  ASSERT_EQ(sub.code, 0) << sub.err;
  EXPECT_THAT(sub.out, HasSubstr("ray set holds " + std::to_string(fixture.rays.size())));
  Result rb = Sh(Cli() + srv + "rebuild " + id + " --wait");  // not a terminal: plain lines
  ASSERT_EQ(rb.code, 0) << rb.err;
  EXPECT_THAT(rb.out, HasSubstr("BUILDING"));
  EXPECT_THAT(rb.out, HasSubstr("done: version 2"));
  // After the rebuild, auto answers with the tree the server timed fastest, and says why.
  Result st0 = Sh(Cli() + srv + "stats " + id + " --json");
  ASSERT_EQ(st0.code, 0) << st0.err;
  nlohmann::json sj0 = nlohmann::json::parse(st0.out);
  std::string auto_tree = sj0[0]["auto_tree"], auto_layout = sj0[0]["auto_layout"];
  EXPECT_THAT(std::vector<std::string>({"srdh", "sah", "embree"}), ::testing::Contains(auto_tree));
  ASSERT_EQ(sj0[0]["timings"].size(), 5u) << "srdh and sah, wide and stream, and Embree";
  double best = 0;
  int auto_rows = 0;
  for (const auto& t : sj0[0]["timings"]) best = std::max(best, t["rays_per_second"].get<double>());
  for (const auto& t : sj0[0]["timings"])
    if (t["tree"] == auto_tree && t["layout"] == auto_layout) {
      ++auto_rows;
      EXPECT_EQ(t["rays_per_second"].get<double>(), best) << "auto is the fastest measured";
    }
  EXPECT_EQ(auto_rows, 1) << "auto's tree and layout are one timed kind: " << auto_tree << " " << auto_layout;
  EXPECT_THAT(sj0[0]["auto_reason"].get<std::string>(), HasSubstr("fastest on"));
  Result q2 = Sh(Cli() + srv + "query " + id + " --rays " + refs + "/ref64.rays --out " + (dir / "o2.occ"));
  ASSERT_EQ(q2.code, 0) << q2.err;
  EXPECT_THAT(q2.out, HasSubstr("tree " + auto_tree + " v2"));
  EXPECT_EQ(srdh::testing::ReadText(dir / "o2.occ"), got);
  // Every tree and layout gives the same answers.
  for (std::string args : {"--tree srdh --layout wide", "--tree srdh --layout stream", "--tree srdh --layout binary",
                           "--tree sah --layout binary", "--tree embree"}) {
    Result q3 = Sh(Cli() + srv + "query " + id + " --rays " + refs + "/ref64.rays --out " + (dir / "o3.occ") + " " + args);
    ASSERT_EQ(q3.code, 0) << args << ": " << q3.err;
    EXPECT_EQ(srdh::testing::ReadText(dir / "o3.occ"), got) << args;
    if (args.find("binary") != std::string::npos) {
      EXPECT_THAT(q3.out, HasSubstr("steps/ray")) << args;
    }
    if (args.find("stream") != std::string::npos) {
      EXPECT_THAT(q3.out, HasSubstr("(stream layout")) << args;
    }
  }
  Result st = Sh(Cli() + srv + "stats " + id + " --json");
  ASSERT_EQ(st.code, 0) << st.err;
  nlohmann::json sj = nlohmann::json::parse(st.out);
  ASSERT_EQ(sj.size(), 1u);
  EXPECT_GE(sj[0]["trees"].size(), 3u);  // SAH at v1; SRDH, SAH and Embree at v2
  EXPECT_EQ(sj[0]["rebuilds"][0]["phase"], "PHASE_DONE");
  Result table = Sh(Cli() + srv + "stats");
  EXPECT_THAT(table.out, HasSubstr("steps/ray"));
  EXPECT_THAT(table.out, HasSubstr("auto answers with " + auto_tree + (auto_layout.empty() ? ": " : " " + auto_layout + ": ")));
  EXPECT_THAT(table.out, HasSubstr("-stream"));
  EXPECT_THAT(table.out, HasSubstr("<- auto"));
  Result bad = Sh(Cli() + srv + "query nope --rays " + scene + "/ref64.rays --out " + (dir / "x.occ"));
  EXPECT_EQ(bad.code, 1);
  EXPECT_THAT(bad.err, HasSubstr("NOT_FOUND"));
  EXPECT_EQ(Sh(Cli() + " --help").code, 0);
}

TEST(CliTest, DryRunIdEqualsTheServersAndANewNameIsNotKept) {
  TempDir dir;
  ServerProcess server(dir / "data");
  std::string srv = " --server " + server.Address() + " ";
  std::string room = srdh::testing::BundledScenes() + "/room";
  Result dry = Sh(Cli() + " upload --dry-run " + room);  // no server needed
  ASSERT_EQ(dry.code, 0) << dry.err;
  Result up = Sh(Cli() + srv + "upload " + room + " --name first");
  ASSERT_EQ(up.code, 0) << up.err;
  EXPECT_EQ(LastLine(dry.out), LastLine(up.out));
  EXPECT_EQ(LastLine(dry.out).size(), 64u);
  Result again = Sh(Cli() + srv + "upload " + room + " --name second");
  ASSERT_EQ(again.code, 0) << again.err;
  EXPECT_THAT(again.out, HasSubstr("already stored, under the name 'first': that name is kept, 'second' is not"));
}

TEST(OutsideToolsTest, GrpcurlHealthProbeAndGhz) {
  TempDir dir;
  ServerProcess server(dir / "data");
  std::string addr = server.Address();
  Result list = Sh(Tool("grpcurl") + " -plaintext " + addr + " list");
  ASSERT_EQ(list.code, 0) << list.err;
  EXPECT_THAT(list.out, HasSubstr("srdh.v1.Srdh"));
  EXPECT_THAT(list.out, HasSubstr("grpc.health.v1.Health"));
  Result describe = Sh(Tool("grpcurl") + " -plaintext " + addr + " describe srdh.v1.Srdh");
  ASSERT_EQ(describe.code, 0) << describe.err;
  EXPECT_THAT(describe.out, HasSubstr("rpc OccludedStream ( stream .srdh.v1.OccludedRequest ) returns ( stream .srdh.v1.OccludedResponse )"));
  Result health = Sh(Tool("grpcurl") + " -plaintext " + addr + " grpc.health.v1.Health/Check");
  ASSERT_EQ(health.code, 0) << health.err;
  EXPECT_THAT(health.out, HasSubstr("SERVING"));
  Result probe = Sh(Tool("grpc-health-probe") + " -addr " + addr);
  EXPECT_EQ(probe.code, 0) << probe.err << probe.out;
  // A real call through reflection, and its error.
  Result missing = Sh(Tool("grpcurl") + " -plaintext -d '{\"scene_id\": \"nope\"}' " + addr + " srdh.v1.Srdh/GetScene");
  EXPECT_NE(missing.code, 0);
  EXPECT_THAT(missing.err + missing.out, HasSubstr("NotFound"));
  // ghz: load on Occluded with a scene's rays.
  Result up = Sh(std::string(Cli()) + " --server " + addr + " upload " + srdh::testing::BundledScenes() + "/room");
  ASSERT_EQ(up.code, 0) << up.err;
  std::string id = LastLine(up.out);
  std::string rays = srdh::testing::LoadRefFixture("room").RayBytes().substr(0, 32 * 512);
  static const char* kB64 = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string b64;
  for (size_t i = 0; i < rays.size(); i += 3) {
    uint32_t v = uint8_t(rays[i]) << 16 | (i + 1 < rays.size() ? uint8_t(rays[i + 1]) << 8 : 0) | (i + 2 < rays.size() ? uint8_t(rays[i + 2]) : 0);
    b64 += kB64[v >> 18], b64 += kB64[(v >> 12) & 63];
    b64 += i + 1 < rays.size() ? kB64[(v >> 6) & 63] : '=';
    b64 += i + 2 < rays.size() ? kB64[v & 63] : '=';
  }
  srdh::testing::WriteText(dir / "req.json", "{\"scene_id\": \"" + id + "\", \"rays\": \"" + b64 + "\", \"tree\": \"TREE_SAH\"}");
  Result ghz = Sh(Tool("ghz") + " --insecure --call srdh.v1.Srdh/Occluded -D " + (dir / "req.json") + " -n 400 -c 4 --format json " + addr);
  ASSERT_EQ(ghz.code, 0) << ghz.err << ghz.out;
  nlohmann::json report = nlohmann::json::parse(ghz.out);
  EXPECT_EQ(report["count"], 400);
  EXPECT_EQ(report["statusCodeDistribution"]["OK"], 400) << ghz.out.substr(0, 2000);
}

}  // namespace
}  // namespace srdh
