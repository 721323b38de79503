// The service as outside tools see it: the srdh CLI, grpcurl (reflection), the health
// check, and a ghz load run. The tools come from deploy/install-go-tools.sh.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <sys/wait.h>

#include <nlohmann/json.hpp>

#include "client/client.h"
#include "client/mesh.h"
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
  ServerProcess server(dir / "data", {"--auto-rebuild", "false", "--sample-traffic", "0"});  // the ray set counted exactly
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

// --- srdh upload-mesh -------------------------------------------------------------------

template <class T>
std::string Bytes(const std::vector<T>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(T));
}

/// A .npy file as numpy.save writes it (the header padded to 64 bytes with spaces and a
/// newline), written here byte by byte; `header_len` overrides the declared header length.
std::string Npy(const std::string& descr, const std::string& shape, const std::string& data, int major = 1, bool fortran = false,
                int64_t header_len = -1) {
  std::string dict = "{'descr': '" + descr + "', 'fortran_order': " + (fortran ? "True" : "False") + ", 'shape': " + shape + ", }";
  const size_t prefix = major == 1 ? 10 : 12;
  dict.append(63 - (prefix + dict.size()) % 64, ' ');
  dict += '\n';
  uint64_t len = header_len >= 0 ? uint64_t(header_len) : dict.size();
  std::string out = "\x93NUMPY";
  out += char(major), out += char(0);
  for (size_t i = 0; i < prefix - 8; ++i) out += char((len >> (8 * i)) & 0xff);
  return out + dict + data;
}

/// A version 1.0 .npy file with `header` as its header text, whatever it says.
std::string NpyHeader(const std::string& header, const std::string& data) {
  std::string out = "\x93NUMPY\x01";
  out += char(0), out += char(header.size() & 0xff), out += char(header.size() >> 8);
  return out + header + data;
}

// A floor quad at z = 0 over [0,1]^2 and a small occluder at z = 0.5 over its corner.
const std::vector<float> kMeshPositions = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0, 0, 0, 0.5f, 0.5f, 0, 0.5f, 0, 0.5f, 0.5f};
const std::vector<uint32_t> kMeshIndices = {0, 1, 2, 0, 2, 3, 4, 5, 6};

/// Rays straight down from z = 2, with their answers on that mesh.
std::string MeshRays(std::string* expected) {
  struct R { float x, y, tmax; char occluded; };
  const R rs[] = {{0.1f, 0.1f, 1.6f, 1}, {0.1f, 0.1f, 1.0f, 0}, {0.8f, 0.8f, 1.6f, 0}, {0.8f, 0.8f, 3, 1}, {5, 5, 10, 0}, {0.3f, 0.6f, 10, 1}};
  std::string rays;
  for (const R& r : rs) {
    float rec[8] = {r.x, r.y, 2, 0, 0, 0, -1, r.tmax};
    rays.append(reinterpret_cast<const char*>(rec), sizeof rec);
    *expected += r.occluded;
  }
  return rays;
}

std::string PythonRawSceneId(const std::string& positions_npy, const std::string& indices_npy) {
  Result r = Sh(std::string(SRDH_VENV_PYTHON) + " -c 'import sys, numpy as np; from srdh.client import raw_scene_id_of; "
                "print(raw_scene_id_of(np.load(sys.argv[1]), np.load(sys.argv[2])))' " + positions_npy + " " + indices_npy);
  EXPECT_EQ(r.code, 0) << r.err;
  return LastLine(r.out);
}

TEST(CliTest, UploadMeshFromNpyOrRawHasThePythonIdAndAnswersAsUploadMesh) {
  TempDir dir;
  srdh::testing::WriteText(dir / "p.npy", Npy("<f4", "(7, 3)", Bytes(kMeshPositions)));
  srdh::testing::WriteText(dir / "t.npy", Npy("<u4", "(3, 3)", Bytes(kMeshIndices)));
  // The same arrays in the other header versions and index types.
  std::vector<int64_t> wide(kMeshIndices.begin(), kMeshIndices.end());
  std::vector<int32_t> narrow(kMeshIndices.begin(), kMeshIndices.end());
  srdh::testing::WriteText(dir / "p2.npy", Npy("<f4", "(7, 3)", Bytes(kMeshPositions), 2));
  srdh::testing::WriteText(dir / "t3.npy", Npy("<i8", "(3, 3)", Bytes(wide), 3));
  srdh::testing::WriteText(dir / "ti4.npy", Npy("<i4", "(3, 3)", Bytes(narrow)));
  srdh::testing::WriteText(dir / "tu8.npy", Npy("<u8", "(3, 3)", Bytes(std::vector<uint64_t>(kMeshIndices.begin(), kMeshIndices.end()))));
  srdh::testing::WriteText(dir / "p.f32", Bytes(kMeshPositions));
  srdh::testing::WriteText(dir / "t.u32", Bytes(kMeshIndices));

  const std::string python_id = PythonRawSceneId(dir / "p.npy", dir / "t.npy");
  ASSERT_EQ(python_id.size(), 64u);
  absl::StatusOr<std::string> cpp_id = client::RawSceneIdOf(kMeshPositions, kMeshIndices);
  ASSERT_TRUE(cpp_id.ok()) << cpp_id.status();
  EXPECT_EQ(*cpp_id, python_id);
  for (std::string files : {"p.npy t.npy", "p2.npy t3.npy", "p.npy ti4.npy", "p.npy tu8.npy"}) {
    std::string a = dir / files.substr(0, files.find(' ')), b = dir / files.substr(files.find(' ') + 1);
    Result dry = Sh(Cli() + " upload-mesh --dry-run " + a + " " + b);  // no server
    ASSERT_EQ(dry.code, 0) << files << ": " << dry.err;
    EXPECT_EQ(dry.out, python_id + "\n") << files;
  }
  Result dry_raw = Sh(Cli() + " upload-mesh --dry-run --raw " + (dir / "p.f32") + " " + (dir / "t.u32"));
  ASSERT_EQ(dry_raw.code, 0) << dry_raw.err;
  EXPECT_EQ(dry_raw.out, python_id + "\n");
  // The same triangles as an OBJ file: another id (that one hashes the file).
  srdh::testing::WriteText(dir / "mesh.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 0.5\nv 0.5 0 0.5\nv 0 0.5 0.5\nf 1 2 3\nf 1 3 4\nf 5 6 7\n");
  Result obj = Sh(Cli() + " upload --dry-run " + (dir / "mesh.obj"));
  ASSERT_EQ(obj.code, 0) << obj.err;
  EXPECT_NE(LastLine(obj.out), python_id);

  // Through the CLI to one server, through Client::UploadMesh to another.
  ServerProcess cli_server(dir / "cli-data"), cpp_server(dir / "cpp-data");
  std::string srv = " --server " + cli_server.Address() + " ";
  Result up = Sh(Cli() + srv + "upload-mesh " + (dir / "p.npy") + " " + (dir / "t.npy") + " --name corner --precision robust");
  ASSERT_EQ(up.code, 0) << up.err;
  EXPECT_EQ(LastLine(up.out), python_id);
  EXPECT_THAT(up.out, HasSubstr("triangles 3"));
  EXPECT_THAT(up.out, HasSubstr("(corner)"));
  Result again = Sh(Cli() + srv + "upload-mesh --raw " + (dir / "p.f32") + " " + (dir / "t.u32"));
  ASSERT_EQ(again.code, 0) << again.err;
  EXPECT_EQ(LastLine(again.out), python_id);
  EXPECT_THAT(again.out, HasSubstr("already stored, as 'corner'"));
  client::Client cli_side(cli_server.Address());
  absl::StatusOr<v1::SceneInfo> stored = cli_side.GetScene(python_id);
  ASSERT_TRUE(stored.ok()) << stored.status();
  EXPECT_EQ(stored->default_precision(), v1::PRECISION_ROBUST);

  client::Client cpp(cpp_server.Address());
  absl::StatusOr<v1::SceneInfo> info = cpp.UploadMesh(kMeshPositions, kMeshIndices);
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->scene_id(), python_id);
  EXPECT_EQ(info->name(), "mesh");
  EXPECT_EQ(info->triangles(), 3u);
  std::string expected;
  srdh::testing::WriteText(dir / "down.rays", MeshRays(&expected));
  for (std::string tree : {"sah", "embree"}) {
    Result a = Sh(Cli() + srv + "query " + python_id + " --rays " + (dir / "down.rays") + " --out " + (dir / "a.occ") + " --tree " + tree);
    ASSERT_EQ(a.code, 0) << a.err;
    Result b = Sh(Cli() + " --server " + cpp_server.Address() + " query " + python_id + " --rays " + (dir / "down.rays") + " --out " +
                  (dir / "b.occ") + " --tree " + tree);
    ASSERT_EQ(b.code, 0) << b.err;
    EXPECT_EQ(srdh::testing::ReadText(dir / "a.occ"), expected) << tree;
    EXPECT_EQ(srdh::testing::ReadText(dir / "b.occ"), expected) << tree;
  }
}

TEST(CliTest, UploadMeshRefusesBadFilesNamingTheProblemAndTheServerKeepsWhatItHad) {
  TempDir dir;
  ServerProcess server(dir / "data");
  std::string srv = " --server " + server.Address() + " ";
  const std::string good_p = dir / "p.npy", good_t = dir / "t.npy";
  srdh::testing::WriteText(good_p, Npy("<f4", "(7, 3)", Bytes(kMeshPositions)));
  srdh::testing::WriteText(good_t, Npy("<u4", "(3, 3)", Bytes(kMeshIndices)));
  Result up = Sh(Cli() + srv + "upload-mesh " + good_p + " " + good_t);
  ASSERT_EQ(up.code, 0) << up.err;
  const std::string id = LastLine(up.out);
  Result before = Sh(Cli() + srv + "scenes -l");
  ASSERT_EQ(before.code, 0) << before.err;

  auto floats = [](std::vector<float> v) { return Bytes(v); };
  const std::string p = Bytes(kMeshPositions), t = Bytes(kMeshIndices);
  const float nan = std::numeric_limits<float>::quiet_NaN(), inf = std::numeric_limits<float>::infinity();
  std::string full = Npy("<f4", "(7, 3)", p);
  struct Case {
    std::string what, positions, indices;  // file bytes; "" keeps the good file
    std::string message;                   // what the error must say
    bool raw = false;
  };
  const std::vector<Case> cases = {
      {"truncated data", full.substr(0, full.size() - 5), "", "truncated: shape (7, 3) of <f4 is 84 bytes of data but the file holds 79"},
      {"truncated preamble", "\x93NUMPY\x01", "", "truncated"},
      {"not npy", p, "", "not a .npy file"},
      {"header length past the file", Npy("<f4", "(7, 3)", p, 1, false, 60000), "", "the header's length 60000 runs past the end of the file"},
      {"version 4", Npy("<f4", "(7, 3)", p, 4), "", "format version 4.0"},
      {"header not a dict", NpyHeader("[1, 2]\n", p), "", "header: the header is not a dict"},
      {"structured dtype", NpyHeader("{'descr': [('x', '<f4')], 'fortran_order': False, 'shape': (7,), }\n", p), "", "descr is not a plain dtype"},
      {"unknown key", NpyHeader("{'descr': '<f4', 'fortran_order': False, 'shape': (7, 3), 'evil': 1}\n", p), "", "unknown key 'evil'"},
      {"no shape", NpyHeader("{'descr': '<f4', 'fortran_order': False}\n", p), "", "lacks descr, fortran_order or shape"},
      {"float64 positions", Npy("<f8", "(7, 3)", std::string(168, '\0')), "", "positions: dtype '<f8'; want <f4"},
      {"big-endian positions", Npy(">f4", "(7, 3)", p), "", "positions: dtype '>f4'"},
      {"float indices", "", Npy("<f4", "(3, 3)", t), "indices: dtype '<f4'; want <u4 or <i4 or <i8 or <u8"},
      {"positions (N, 2)", Npy("<f4", "(7, 2)", p.substr(0, 56)), "", "positions: shape (7, 2); want (N, 3)"},
      {"flat indices", "", Npy("<u4", "(9,)", t), "indices: shape (9,); want (M, 3)"},
      {"fortran order", Npy("<f4", "(7, 3)", p, 1, true), "", "positions: fortran_order True"},
      {"shape overflows", Npy("<f4", "(6148914691236517206, 3)", p), "", "is more bytes than 64 bits count"},
      {"dimension past 64 bits", Npy("<f4", "(99999999999999999999999, 3)", p), "", "does not fit 64 bits"},
      {"huge shape, small file", Npy("<f4", "(1000000000, 3)", p), "", "truncated: shape (1000000000, 3) of <f4 is 12000000000 bytes"},
      {"bytes after the data", full + "xx", "", "is 84 bytes of data but the file holds 86"},
      {"NaN", Npy("<f4", "(7, 3)", floats({0, 0, 0, 1, nan, 0, 1, 1, 0, 0, 1, 0, 0, 0, 0.5f, 0.5f, 0, 0.5f, 0, 0.5f, 0.5f})), "",
       "positions: vertex 1 (1, nan, 0) is not finite"},
      {"infinity", Npy("<f4", "(7, 3)", floats({0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0, 0, 0, 0.5f, 0.5f, 0, 0.5f, 0, 0.5f, inf})), "",
       "positions: vertex 6 (0, 0.5, inf) is not finite"},
      {"index past the vertices", "", Npy("<u4", "(3, 3)", Bytes(std::vector<uint32_t>{0, 1, 2, 0, 9, 3, 4, 5, 6})),
       "indices: triangle 1 uses vertex 9 but there are only 7 vertices"},
      {"negative int32", "", Npy("<i4", "(3, 3)", Bytes(std::vector<int32_t>{0, 1, 2, 0, 2, 3, 4, -5, 6})), "indices: triangle 2 has index -5 (negative)"},
      {"negative int64", "", Npy("<i8", "(3, 3)", Bytes(std::vector<int64_t>{0, -1, 2, 0, 2, 3, 4, 5, 6})), "indices: triangle 0 has index -1 (negative)"},
      {"uint64 past uint32", "", Npy("<u8", "(3, 3)", Bytes(std::vector<uint64_t>{0, 1, 2, 0, 2, 3, 4, 5, uint64_t{1} << 32})),
       "indices: triangle 2 has index 4294967296, past uint32"},
      {"no triangles", "", Npy("<u4", "(0, 3)", ""), "indices: no triangles"},
      {"raw positions not x y z", p + "abcd", t, "bytes is not a whole number of float32 x y z vertices", true},
      {"raw indices not triples", p, t.substr(0, 8), "8 bytes is not a whole number of uint32 triangles", true},
      {"raw index past the vertices", p, Bytes(std::vector<uint32_t>{0, 1, 7}), "triangle 0 uses vertex 7 but there are only 7 vertices", true},
  };
  for (size_t i = 0; i < cases.size(); ++i) {
    const Case& c = cases[i];
    std::string pp = c.positions.empty() ? good_p : dir / ("p" + std::to_string(i)), tt = c.indices.empty() ? good_t : dir / ("t" + std::to_string(i));
    if (c.raw) pp = dir / ("p" + std::to_string(i) + ".f32"), tt = dir / ("t" + std::to_string(i) + ".u32");
    if (!c.positions.empty()) srdh::testing::WriteText(pp, c.positions);
    if (!c.indices.empty()) srdh::testing::WriteText(tt, c.indices);
    const std::string flags = c.raw ? " --raw " : " ";
    for (std::string mode : {"", " --dry-run"}) {
      Result r = Sh(Cli() + srv + "upload-mesh" + mode + flags + pp + " " + tt);
      EXPECT_EQ(r.code, 1) << c.what << mode << ": " << r.out;
      EXPECT_THAT(r.err, HasSubstr("INVALID_ARGUMENT")) << c.what << mode;
      EXPECT_THAT(r.err, HasSubstr(c.message)) << c.what << mode;
      EXPECT_EQ(r.out, "") << c.what << mode << ": nothing printed, no id";
    }
  }
  // Past one message: each file alone (sparse files of zeros: the sizes are real, the disk is not used).
  auto sparse = [&](const std::string& path, const std::string& header, uint64_t data) {
    srdh::testing::WriteText(path, header);
    std::filesystem::resize_file(path, header.size() + data);
  };
  const uint64_t big = 6000000;  // 72 MB of float32 x y z
  sparse(dir / "big_p.npy", Npy("<f4", "(" + std::to_string(big) + ", 3)", ""), big * 12);
  Result r1 = Sh(Cli() + srv + "upload-mesh " + (dir / "big_p.npy") + " " + good_t);
  EXPECT_EQ(r1.code, 1);
  EXPECT_THAT(r1.err, HasSubstr("positions: 6000000 rows are 72000000 bytes on the wire, past the 64 MiB of one message"));
  // ... and together: 36 MB each, 72 MB in one message.
  const uint64_t half = 3000000;
  sparse(dir / "half_p.npy", Npy("<f4", "(" + std::to_string(half) + ", 3)", ""), half * 12);
  sparse(dir / "half_t.npy", Npy("<u4", "(" + std::to_string(half) + ", 3)", ""), half * 12);
  Result r2 = Sh(Cli() + srv + "upload-mesh " + (dir / "half_p.npy") + " " + (dir / "half_t.npy"));
  EXPECT_EQ(r2.code, 1);
  EXPECT_THAT(r2.err, HasSubstr("mesh: 3000000 vertices and 3000000 triangles are 72000064 bytes, past the 64 MiB of one message"));
  sparse(dir / "big_p.f32", "", big * 12);
  Result r3 = Sh(Cli() + srv + "upload-mesh --raw " + (dir / "big_p.f32") + " " + (dir / "p.f32"));
  EXPECT_EQ(r3.code, 1);
  EXPECT_THAT(r3.err, HasSubstr("positions: 72000000 bytes, past the 64 MiB of one message"));
  Result missing = Sh(Cli() + srv + "upload-mesh " + (dir / "nope.npy") + " " + good_t);
  EXPECT_EQ(missing.code, 1);
  EXPECT_THAT(missing.err, HasSubstr("nope.npy"));

  // Client::UploadMesh checks the same before sending.
  client::Client c(server.Address());
  std::vector<float> eight(kMeshPositions.begin(), kMeshPositions.begin() + 8);
  std::vector<uint32_t> four(kMeshIndices.begin(), kMeshIndices.begin() + 4);
  std::vector<float> message(client::kMaxMeshMessageBytes / 12 * 3, 0.0f);  // with the triangles, past the limit
  const std::vector<uint32_t> past = {0, 1, 7};
  std::vector<float> with_nan = kMeshPositions;
  with_nan[4] = nan;
  const std::vector<std::tuple<std::span<const float>, std::span<const uint32_t>, std::string>> api = {
      {eight, kMeshIndices, "positions: 8 floats is not x y z per vertex"},
      {kMeshPositions, four, "indices: 4 indices is not three per triangle"},
      {kMeshPositions, {}, "indices: no triangles"},
      {with_nan, kMeshIndices, "positions: vertex 1 (1, nan, 0) is not finite"},
      {kMeshPositions, past, "triangle 0 uses vertex 7 but there are only 7 vertices"},
      {message, kMeshIndices, "past the 64 MiB of one message"},
  };
  for (const auto& [positions, indices, want] : api) {
    absl::StatusOr<v1::SceneInfo> r = c.UploadMesh(positions, indices);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << want;
    EXPECT_THAT(std::string(r.status().message()), HasSubstr(want));
    EXPECT_EQ(client::RawSceneIdOf(positions, indices).status().code(), absl::StatusCode::kInvalidArgument) << want;
  }
  EXPECT_EQ(c.UploadMesh(kMeshPositions, kMeshIndices, "", static_cast<v1::Precision>(77)).status().code(), absl::StatusCode::kInvalidArgument);

  // Nothing of that reached the store; the mesh it had still answers.
  Result after = Sh(Cli() + srv + "scenes -l");
  ASSERT_EQ(after.code, 0) << after.err;
  EXPECT_EQ(after.out, before.out);
  std::string expected;
  srdh::testing::WriteText(dir / "down.rays", MeshRays(&expected));
  Result q = Sh(Cli() + srv + "query " + id + " --rays " + (dir / "down.rays") + " --out " + (dir / "q.occ"));
  ASSERT_EQ(q.code, 0) << q.err;
  EXPECT_EQ(srdh::testing::ReadText(dir / "q.occ"), expected);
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
