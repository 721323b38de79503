// Hostile input against a real srdh-server on loopback: every finding of the security
// review has a regression test here. Each case checks the status code, that the message
// names what was wrong, that the server is still up, and that nothing stored changed.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <arpa/inet.h>
#include <sys/stat.h>
#include <zlib.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <random>
#include <set>
#include <thread>
#include <nlohmann/json.hpp>

#include "client/client.h"
#include "closed_meshes.h"
#include "service/raw_upload.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::Sh;
using srdh::testing::TempDir;

/// The quad's glTF; `buffer_uri` names its buffer, `image_uri` (if any) an alpha-masked texture.
nlohmann::json QuadGltf(const std::string& buffer_uri, const std::string& image_uri = "", uint64_t count = 4) {
  using nlohmann::json;
  json g = {{"asset", {{"version", "2.0"}}},
            {"buffers", {{{"uri", buffer_uri}, {"byteLength", 92}}}},
            {"bufferViews", {{{"buffer", 0}, {"byteOffset", 0}, {"byteLength", 48}},
                             {{"buffer", 0}, {"byteOffset", 48}, {"byteLength", 32}},
                             {{"buffer", 0}, {"byteOffset", 80}, {"byteLength", 12}}}},
            {"accessors", {{{"bufferView", 0}, {"componentType", 5126}, {"count", count}, {"type", "VEC3"}},
                           {{"bufferView", 1}, {"componentType", 5126}, {"count", 4}, {"type", "VEC2"}},
                           {{"bufferView", 2}, {"componentType", 5123}, {"count", 6}, {"type", "SCALAR"}}}},
            {"meshes", {{{"primitives", {{{"attributes", {{"POSITION", 0}, {"TEXCOORD_0", 1}}}, {"indices", 2}}}}}}},
            {"nodes", {{{"mesh", 0}}}},
            {"scenes", {{{"nodes", {0}}}}},
            {"scene", 0}};
  if (!image_uri.empty()) {
    g["images"] = {{{"uri", image_uri}}};
    g["textures"] = {{{"source", 0}}};
    g["materials"] = {{{"alphaMode", "MASK"}, {"pbrMetallicRoughness", {{"baseColorTexture", {{"index", 0}}}}}}};
    g["meshes"][0]["primitives"][0]["material"] = 0;
  }
  return g;
}

void PngChunk(std::string& png, const char* type, const std::string& data) {
  uint32_t len = htonl(static_cast<uint32_t>(data.size()));
  png.append(reinterpret_cast<const char*>(&len), 4);
  std::string body = std::string(type, 4) + data;
  png += body;
  uint32_t crc = htonl(static_cast<uint32_t>(crc32(0, reinterpret_cast<const Bytef*>(body.data()), body.size())));
  png.append(reinterpret_cast<const char*>(&crc), 4);
}

/// An RGBA PNG of `w` x `h` whose pixels are `rgba` (or, when empty, an IDAT that is too
/// short: only the header is ever meant to be read).
std::string Png(uint32_t w, uint32_t h, const std::vector<uint8_t>& rgba) {
  std::string png = "\x89PNG\r\n\x1a\n";
  std::string ihdr(13, '\0');
  uint32_t bw = htonl(w), bh = htonl(h);
  std::memcpy(&ihdr[0], &bw, 4), std::memcpy(&ihdr[4], &bh, 4);
  ihdr[8] = 8, ihdr[9] = 6;  // 8-bit RGBA
  PngChunk(png, "IHDR", ihdr);
  std::string raw;
  for (uint32_t y = 0; !rgba.empty() && y < h; ++y) {
    raw.push_back('\0');
    raw.append(reinterpret_cast<const char*>(rgba.data() + y * w * 4), w * 4);
  }
  uLongf n = compressBound(raw.size());
  std::string z(n, '\0');
  compress(reinterpret_cast<Bytef*>(z.data()), &n, reinterpret_cast<const Bytef*>(raw.data()), raw.size());
  z.resize(n);
  PngChunk(png, "IDAT", z);
  PngChunk(png, "IEND", "");
  return png;
}

std::string Ray(float x, float y) {
  float r[8] = {x, y, 1, 0, 0, 0, -1, INFINITY};
  return std::string(reinterpret_cast<const char*>(r), 32);
}

void ExpectRefused(const absl::Status& s, absl::StatusCode code, const std::string& names) {
  EXPECT_EQ(s.code(), code) << s;
  EXPECT_THAT(std::string(s.message()), HasSubstr(names));
}

size_t StagingEntries(const std::string& data) {
  size_t n = 0;
  // staging/<replica>/ holds each replica's uploads in progress (and deleted scenes on their way out)
  for (const auto& r : fs::directory_iterator(data + "/staging"))
    for ([[maybe_unused]] const auto& e : fs::directory_iterator(r.path())) ++n;
  return n;
}

class HostileTest : public ::testing::Test {
 protected:
  TempDir dir;
  std::string data = dir / "data";
};

TEST_F(HostileTest, ReferencesOutsideTheUploadAreRefusedAndNeverOpened) {
  // A host file the server can read, outside its data directory, that a client names.
  std::string outside = dir / "secret.bin";
  srdh::testing::WriteText(outside, QuadBin());
  fs::create_symlink(outside, dir / "link.bin");
  ServerProcess server(data);
  client::Client c(server.Address());
  std::string rel = fs::relative(outside, data + "/staging/upload-x/files").string();
  for (const std::string& uri : {rel, std::string("..%2F..%2F..%2F..%2Fsecret.bin"), outside, "file://" + outside,
                                 std::string("sub/../../secret.bin"), std::string("http://127.0.0.1:1/x.bin")}) {
    SCOPED_TRACE(uri);
    absl::Status s = RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf(uri).dump()}});
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_THAT(std::string(s.message()), HasSubstr("reference"));
    EXPECT_THAT(std::string(s.message()), ::testing::Not(HasSubstr(data)));  // no server path
  }
  // A symlink beside the scene: the stock client does not follow it out, the server refuses.
  srdh::testing::WriteText(dir / "q.gltf", QuadGltf("link.bin").dump());
  auto via_client = c.Upload(dir / "q.gltf");
  ExpectRefused(via_client.status(), absl::StatusCode::kInvalidArgument, "link.bin");
  // OBJ: mtllib and map_d outside the upload.
  srdh::testing::WriteText(dir / "evil.mtl", "newmtl m\nmap_d " + outside + "\n");
  ExpectRefused(RawUpload(c, "a.obj", {{"a.obj", "mtllib ../../../../../../" + (dir / "evil.mtl") + "\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"}}),
                absl::StatusCode::kInvalidArgument, "leaves the upload");
  ExpectRefused(RawUpload(c, "a.obj", {{"a.obj", "mtllib m.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n"},
                                       {"m.mtl", "newmtl m\nmap_d /etc/hostname\n"}}),
                absl::StatusCode::kInvalidArgument, "absolute path");
  EXPECT_TRUE(c.ListScenes()->empty());
  EXPECT_EQ(StagingEntries(data), 0u) << "a failed upload left its staging directory";
}

TEST_F(HostileTest, AFifoNamedByAnUploadIsNeverOpenedAndSigtermStillStops) {
  std::string fifo = dir / "fifo";
  ASSERT_EQ(mkfifo(fifo.c_str(), 0600), 0);
  ServerProcess server(data);
  client::Client c(server.Address());
  auto t0 = std::chrono::steady_clock::now();
  ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf(fifo).dump()}}), absl::StatusCode::kInvalidArgument, "absolute path");
  ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("../../../fifo").dump()}}), absl::StatusCode::kInvalidArgument, "leaves the upload");
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(10));
  EXPECT_EQ(server.Stop(SIGTERM), 0);
}

TEST_F(HostileTest, MalformedGltfIsRefusedWithoutCrashing) {
  ServerProcess server(data);
  client::Client c(server.Address());
  // A GLB whose image lives in a bufferView that runs past its buffer (crashed tinygltf 2.7).
  {
    std::string json = R"({"asset":{"version":"2.0"},"buffers":[{"byteLength":8}],"bufferViews":[{"buffer":0,"byteOffset":0,"byteLength":100000000}],)"
                       R"("images":[{"bufferView":0,"mimeType":"image/png"}],"textures":[{"source":0}],)"
                       R"("materials":[{"alphaMode":"MASK","pbrMetallicRoughness":{"baseColorTexture":{"index":0}}}]})";
    while (json.size() % 4) json += ' ';
    std::string bin(8, '\0');
    auto u32 = [](uint32_t v) { return std::string(reinterpret_cast<const char*>(&v), 4); };
    std::string glb = "glTF" + u32(2) + u32(12 + 8 + json.size() + 8 + bin.size()) + u32(json.size()) + "JSON" + json + u32(bin.size()) + "BIN" + std::string(1, '\0') + bin;
    absl::Status s = RawUpload(c, "x.glb", {{"x.glb", glb}});
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  }
  // JSON nested 15000 deep in extras (overflowed the stack).
  {
    nlohmann::json g = QuadGltf("q.bin");
    std::string text = g.dump();
    text.insert(1, "\"extras\":" + std::string(15000, '[') + std::string(15000, ']') + ",");
    ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", text}, {"q.bin", QuadBin()}}), absl::StatusCode::kInvalidArgument, "nested deeper");
  }
  // An accessor count of 2^62 + 1 (wrapped the size check).
  ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin", "", (1ull << 62) + 1).dump()}, {"q.bin", QuadBin()}}),
                absl::StatusCode::kInvalidArgument, "reads past");
  // An OBJ index that does not fit 32 bits.
  ExpectRefused(RawUpload(c, "a.obj", {{"a.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n"}}),
                absl::StatusCode::kInvalidArgument, "does not fit");
  // The server is still up, and a good upload still works.
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &info).ok());
  EXPECT_EQ(info.triangles(), 2u);
}

TEST_F(HostileTest, SizesThatOverflowAndHugeHeadersAreRefusedQuickly) {
  ServerProcess server(data, {"--max-scene-mib", "1"});
  client::Client c(server.Address());
  ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", ""}, {"q.bin", ""}}, {1ull << 63, 1ull << 63}),
                absl::StatusCode::kResourceExhausted, "--max-scene-mib 1");
  std::vector<std::pair<std::string, std::string>> many;
  for (int i = 0; i < 120000; ++i) many.push_back({"f" + std::to_string(i) + ".bin", ""});
  auto t0 = std::chrono::steady_clock::now();
  ExpectRefused(RawUpload(c, "f0.bin", many), absl::StatusCode::kInvalidArgument, "at most");
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(3));
  EXPECT_EQ(StagingEntries(data), 0u);
}

TEST_F(HostileTest, DecodeBombsAreCheckedBeforeDecoding) {
  ServerProcess server(data, {"--memory-budget-mib", "600", "--max-triangles", "100000"});
  client::Client c(server.Address());
  // A tiny PNG that declares 30000 x 30000 texels.
  std::string bomb = Png(30000, 30000, {});
  ASSERT_LT(bomb.size(), 200u);
  ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin", "a.png").dump()}, {"q.bin", QuadBin()}, {"a.png", bomb}}),
                absl::StatusCode::kResourceExhausted, "30000x30000");
  // Instancing: one small mesh named by 200,000 nodes.
  nlohmann::json g = QuadGltf("q.bin");
  g["nodes"] = nlohmann::json::array();
  g["scenes"][0]["nodes"] = nlohmann::json::array();
  for (int i = 0; i < 200000; ++i) g["nodes"].push_back({{"mesh", 0}}), g["scenes"][0]["nodes"].push_back(i);
  std::string text = g.dump();
  absl::Status s = RawUpload(c, "q.gltf", {{"q.gltf", text}, {"q.bin", QuadBin()}});
  ExpectRefused(s, absl::StatusCode::kResourceExhausted, "exceeds --max-triangles 100000");
  // A data: URI whose parse would need more than the budget.
  std::string big = "data:application/octet-stream;base64," + std::string(100 << 20, 'A');
  s = RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf(big).dump()}});
  ExpectRefused(s, absl::StatusCode::kResourceExhausted, "--memory-budget-mib");
  EXPECT_TRUE(c.ListScenes()->empty());
}

TEST_F(HostileTest, AnAlphaTestedFirstPrimitiveKeepsItsMask) {
  ServerProcess server(data);
  client::Client c(server.Address());
  // Left half of the texture opaque, right half transparent.
  std::string png = Png(2, 1, {255, 255, 255, 255, 255, 255, 255, 0});
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin", "a.png").dump()}, {"q.bin", QuadBin()}, {"a.png", png}}, {}, &info).ok());
  for (v1::Tree tree : {v1::TREE_SAH, v1::TREE_EMBREE}) {
    auto r = c.Occluded(info.scene_id(), Ray(0.25f, 0.5f) + Ray(0.75f, 0.5f), tree, v1::KERNEL_FRONT_TO_BACK);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_TRUE(client::Bit(r->occluded(), 0)) << "opaque texel, tree " << tree;
    EXPECT_FALSE(client::Bit(r->occluded(), 1)) << "transparent texel, tree " << tree;
  }
  // The texture a mask needs must be in the upload.
  ExpectRefused(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin", "b.png").dump()}, {"q.bin", QuadBin()}}),
                absl::StatusCode::kInvalidArgument, "b.png");
}

TEST_F(HostileTest, SubmitRaysIsAllOrNothingAndDiesWithItsScene) {
  ServerProcess server(data);
  client::Client c(server.Address());
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &info).ok());
  std::string id = info.scene_id();
  ASSERT_TRUE(c.SubmitRays(id, Ray(0.5f, 0.5f) + Ray(0.2f, 0.2f)).ok());
  // Good, good, then a NaN: nothing of the call is applied, in memory or on disk.
  {
    grpc::ClientContext ctx;
    v1::SubmitRaysResponse resp;
    auto w = c.stub().SubmitRays(&ctx, &resp);
    v1::SubmitRaysRequest req;
    req.set_scene_id(id);
    req.set_rays(Ray(0.1f, 0.1f));
    w->Write(req);
    req.clear_scene_id();
    w->Write(req);
    req.set_rays(Ray(NAN, 0.1f));
    w->Write(req);
    w->WritesDone();
    grpc::Status s = w->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_THAT(s.error_message(), HasSubstr("message 2"));
  }
  EXPECT_EQ(c.GetScene(id)->ray_set_size(), 2u);
  // A stream left open across a delete and a re-upload does not bring its rays back.
  {
    grpc::ClientContext ctx;
    v1::SubmitRaysResponse resp;
    auto w = c.stub().SubmitRays(&ctx, &resp);
    v1::SubmitRaysRequest req;
    req.set_scene_id(id);
    req.set_rays(Ray(0.3f, 0.3f));
    w->Write(req);
    ASSERT_TRUE(c.DeleteScene(id).ok());
    ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}).ok());
    w->Write(req);
    w->WritesDone();
    grpc::Status s = w->Finish();
    EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND) << s.error_message();
  }
  EXPECT_EQ(c.GetScene(id)->ray_set_size(), 0u);
  EXPECT_EQ(server.Restart(), 0);
  client::Client after(server.Address());
  EXPECT_EQ(after.GetScene(id)->ray_set_size(), 0u);
}

TEST_F(HostileTest, LongInputIsTruncatedInMessagesAndUnknownIdsAreNotFound) {
  ServerProcess server(data);
  client::Client c(server.Address());
  std::string id(200000, 'x');
  auto s = c.GetScene(id);
  EXPECT_EQ(s.status().code(), absl::StatusCode::kNotFound);
  EXPECT_LT(s.status().message().size(), 1200u);
  auto r = c.Occluded(id, Ray(0, 0), v1::TREE_SAH, v1::KERNEL_FRONT_TO_BACK);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(c.DeleteScene("nope").code(), absl::StatusCode::kNotFound);
}

TEST_F(HostileTest, SampleFractionOutOfRangeIsRefused) {
  // fuzz_rpc found 1e-37 overflowing the sampling stride (undefined behaviour).
  ServerProcess server(data);
  client::Client c(server.Address());
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &info).ok());
  for (float f : {1e-37f, NAN, -0.5f, 2.0f}) {
    grpc::ClientContext ctx;
    v1::OccludedRequest req;
    req.set_scene_id(info.scene_id());
    req.set_rays(Ray(0.5f, 0.5f) + Ray(0.2f, 0.2f));
    req.set_sample_fraction(f);
    v1::OccludedResponse resp;
    grpc::Status s = c.stub().Occluded(&ctx, req, &resp);
    if (f == 1e-37f) {
      EXPECT_TRUE(s.ok()) << s.error_message();
    } else {
      EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << f;
      EXPECT_THAT(s.error_message(), HasSubstr("sample_fraction"));
    }
  }
  EXPECT_LE(c.GetScene(info.scene_id())->ray_set_size(), 1u);
  // Components beyond Embree's 1.844e18 abort Debian's Embree (an assertion): refused first.
  float huge[8] = {1e30f, 0.5f, 1, 0, 0, 0, -1, INFINITY};
  auto r = c.Occluded(info.scene_id(), std::string(reinterpret_cast<char*>(huge), 32), v1::TREE_EMBREE);
  ExpectRefused(r.status(), absl::StatusCode::kInvalidArgument, "Embree's limit");
  EXPECT_TRUE(c.ListScenes().ok());
}

TEST_F(HostileTest, TheCliFailsCleanlyOnBadInput) {
  ServerProcess server(data);
  std::string cli = std::string(std::getenv("SRDH_CLI")) + " --server " + server.Address();
  srdh::testing::CommandResult r;
  // A URI with a bad escape: the client neither aborts nor sends anything outside the folder.
  fs::create_directories(dir / "s");
  srdh::testing::WriteText(dir / "s/q.gltf", QuadGltf("q%zz.bin").dump());
  r = Sh(cli + " upload " + (dir / "s/q.gltf"));
  EXPECT_EQ(r.code, 1) << r.all();
  EXPECT_THAT(r.all(), HasSubstr("INVALID_ARGUMENT: q.gltf: reference"));  // tinygltf decodes %zz to a NUL byte
  srdh::testing::WriteText(dir / "s/q.gltf", QuadGltf("q.bin").dump());
  srdh::testing::WriteText(dir / "s/q.bin", QuadBin());
  r = Sh(cli + " upload " + (dir / "s"));
  ASSERT_EQ(r.code, 0) << r.all();
  std::string id = r.out.substr(r.out.rfind('\n', r.out.size() - 2) + 1, 64);
  srdh::testing::WriteText(dir / "r.rays", Ray(0.5f, 0.5f));
  r = Sh(cli + " query " + id + " --rays " + (dir / "r.rays") + " --out " + (dir / "r.occ") + " --batch-rays 0");
  EXPECT_NE(r.code, 0);
  EXPECT_THAT(r.all(), HasSubstr("--batch-rays"));
  r = Sh(cli + " query " + id + " --rays " + (dir / "r.rays") + " --out /nonexistent/x.occ");
  EXPECT_EQ(r.code, 1);
  EXPECT_THAT(r.all(), HasSubstr("/nonexistent/x.occ: cannot write"));
  r = Sh(cli + " query " + id + " --rays " + (dir / "r.rays") + " --out " + (dir / "r.occ"));
  EXPECT_EQ(r.code, 0) << r.all();
  EXPECT_EQ(srdh::testing::ReadText(dir / "r.occ"), std::string(1, '\x01'));
}

TEST_F(HostileTest, CallsBeyondTheThreadLimitAreRefusedNotQueued) {
  ServerProcess server(data, {"--max-threads", "4"});
  client::Client c(server.Address());
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &info).ok());
  // Streams held open each keep a handler thread; beyond the limit, calls fail fast.
  constexpr int kStreams = 16;
  std::vector<std::unique_ptr<grpc::ClientContext>> ctx;
  std::vector<std::unique_ptr<grpc::ClientReaderWriter<v1::OccludedRequest, v1::OccludedResponse>>> streams;
  int answered = 0, exhausted = 0;
  for (int i = 0; i < kStreams; ++i) {
    ctx.push_back(std::make_unique<grpc::ClientContext>());
    ctx.back()->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    streams.push_back(c.stub().OccludedStream(ctx.back().get()));
    v1::OccludedRequest req;
    req.set_scene_id(info.scene_id());
    req.set_rays(Ray(0.5f, 0.5f));
    v1::OccludedResponse resp;
    if (streams.back()->Write(req) && streams.back()->Read(&resp)) {
      ++answered;
    } else {
      grpc::Status s = streams.back()->Finish();
      EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
      ++exhausted;
    }
  }
  EXPECT_GT(answered, 0);
  EXPECT_GT(exhausted, 0) << "all " << kStreams << " streams were served with --max-threads 4";
  for (auto& x : ctx) x->TryCancel();
  streams.clear();
  ctx.clear();
  // Served again once the server has seen the streams go (their threads return to the pool).
  bool served = false;
  for (int i = 0; i < 100 && !served; ++i) {
    served = c.ListScenes().ok();
    if (!served) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  EXPECT_TRUE(served);
}

TEST_F(HostileTest, ACorruptedManifestIsSkippedAtStartup) {
  fs::create_directories(data + "/scenes/abc");
  srdh::testing::WriteText(data + "/scenes/abc/manifest.json", R"({"id":5,"files":[]})");
  fs::create_directories(data + "/scenes/def");
  srdh::testing::WriteText(data + "/scenes/def/manifest.json", R"({"id":"def","files":[{"path":"../../x","size":"y"}]})");
  ServerProcess server(data);
  client::Client c(server.Address());
  EXPECT_TRUE(c.ListScenes()->empty());
  EXPECT_THAT(server.Log(), HasSubstr("skipping stored scene abc"));
  EXPECT_THAT(server.Log(), HasSubstr("skipping stored scene def"));
}

TEST_F(HostileTest, StoredFilesAreOwnerOnly) {
  ServerProcess server(data);
  client::Client c(server.Address());
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &info).ok());
  ASSERT_TRUE(c.SubmitRays(info.scene_id(), Ray(0.5f, 0.5f)).ok());
  size_t checked = 0;
  for (const auto& e : fs::recursive_directory_iterator(data + "/scenes")) {
    auto perms = e.status().permissions();
    EXPECT_EQ(perms & (fs::perms::group_all | fs::perms::others_all), fs::perms::none) << e.path();
    ++checked;
  }
  EXPECT_GE(checked, 5u);  // scene dir, files/, two files, manifest, ray set
}

TEST_F(HostileTest, DeleteCancelsItsRebuildAndMemoryStaysBounded) {
  ServerProcess server(data, {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  // A raw scene big enough that its rebuild is still running when the delete comes.
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(0, 1);
  std::string pos, idx;
  const uint32_t tris = 300000;
  for (uint32_t t = 0; t < tris; ++t) {
    float x = u(rng), y = u(rng), z = u(rng);
    for (int k = 0; k < 3; ++k) {
      float p[3] = {x + 0.01f * u(rng), y + 0.01f * u(rng), z + 0.01f * u(rng)};
      pos.append(reinterpret_cast<const char*>(p), 12);
      uint32_t i = 3 * t + k;
      idx.append(reinterpret_cast<const char*>(&i), 4);
    }
  }
  auto info = c.UploadRaw(pos, idx, "cloud");
  ASSERT_TRUE(info.ok()) << info.status();
  std::string rays;
  for (int i = 0; i < 65536; ++i) {
    float r[8] = {u(rng), u(rng), -1, 0, 0, 0, 1, INFINITY};
    rays.append(reinterpret_cast<const char*>(r), 32);
  }
  ASSERT_TRUE(c.SubmitRays(info->scene_id(), rays).ok());
  auto job = c.Rebuild(info->scene_id());
  ASSERT_TRUE(job.ok());
  ASSERT_TRUE(c.DeleteScene(info->scene_id()).ok());
  auto final_status = c.WatchRebuild(*job, [](const v1::RebuildStatus&) {});
  ASSERT_TRUE(final_status.ok()) << final_status.status();
  EXPECT_EQ(final_status->phase(), v1::PHASE_CANCELLED);
  EXPECT_THAT(final_status->error(), HasSubstr("deleted"));
}

long RssKib(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind("VmRSS:", 0) == 0) return std::stol(line.substr(6));
  return -1;
}

TEST_F(HostileTest, UploadRaysRebuildDeleteCyclesDoNotGrowMemoryOrTables) {
  ServerProcess server(data, {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  std::string scene = srdh::testing::BundledScenes() + "/room";
  std::string rays;
  std::mt19937 rng(2);
  std::uniform_real_distribution<float> u(-1, 1);
  for (int i = 0; i < 4096; ++i) {
    float r[8] = {u(rng), u(rng), u(rng), 0, u(rng), u(rng), 1, INFINITY};
    rays.append(reinterpret_cast<const char*>(r), 32);
  }
  long warm = 0;
  for (int cycle = 0; cycle < 30; ++cycle) {
    auto info = c.Upload(scene);
    ASSERT_TRUE(info.ok()) << info.status();
    ASSERT_TRUE(c.SubmitRays(info->scene_id(), rays).ok());
    for (int k = 0; k < (cycle == 29 ? 12 : 1); ++k) {
      auto job = c.Rebuild(info->scene_id());
      ASSERT_TRUE(job.ok()) << job.status();
      ASSERT_TRUE(c.WatchRebuild(*job, [](const v1::RebuildStatus&) {}).ok());
      ASSERT_TRUE(c.Occluded(info->scene_id(), rays, v1::TREE_SRDH, v1::KERNEL_FRONT_TO_BACK).ok());
    }
    if (cycle == 29) {
      auto st = c.Stats(info->scene_id());
      ASSERT_TRUE(st.ok());
      std::set<uint64_t> versions;
      for (const auto& t : st->scenes(0).trees()) versions.insert(t.version());
      EXPECT_LE(versions.size(), 8u);
    }
    ASSERT_TRUE(c.DeleteScene(info->scene_id()).ok());
    if (cycle == 5) warm = RssKib(server.pid());
  }
  long end = RssKib(server.pid());
#if defined(__SANITIZE_ADDRESS__)
  std::printf("RSS not checked under AddressSanitizer (its quarantine keeps freed memory): %ld -> %ld KiB\n", warm, end);
  warm = end;
#endif
  EXPECT_LT(end, warm + 64 * 1024) << "RSS grew from " << warm << " KiB to " << end << " KiB over 24 cycles";
  EXPECT_EQ(StagingEntries(data), 0u);
}


/// A glTF whose nodes form a DAG: node i lists node i+1 `fanout` times, `levels` deep, and
/// the last node holds `mesh`: a grid of `cells` x 1 quads (and, with `points`, a POINTS
/// primitive too, which is skipped with a warning at each visit). It expands to
/// fanout^(levels-1) instances of the mesh from a few hundred bytes of JSON.
std::pair<std::string, std::string> DagGltf(int levels, int fanout, int cells, bool points) {
  using nlohmann::json;
  std::string bin;
  for (int i = 0; i <= cells; ++i)
    for (int y = 0; y < 2; ++y) {
      float p[3] = {static_cast<float>(i) / cells, static_cast<float>(y), 0};
      bin.append(reinterpret_cast<const char*>(p), 12);
    }
  size_t pos_bytes = bin.size();
  for (int i = 0; i < cells; ++i) {
    uint32_t a = 2 * i, b = 2 * i + 1, c2 = 2 * i + 2, d = 2 * i + 3;
    uint32_t t[6] = {a, c2, d, a, d, b};
    bin.append(reinterpret_cast<const char*>(t), 24);
  }
  json g = {{"asset", {{"version", "2.0"}}},
            {"buffers", {{{"uri", "d.bin"}, {"byteLength", bin.size()}}}},
            {"bufferViews", {{{"buffer", 0}, {"byteOffset", 0}, {"byteLength", pos_bytes}},
                             {{"buffer", 0}, {"byteOffset", pos_bytes}, {"byteLength", bin.size() - pos_bytes}}}},
            {"accessors", {{{"bufferView", 0}, {"componentType", 5126}, {"count", 2 * (cells + 1)}, {"type", "VEC3"}},
                           {{"bufferView", 1}, {"componentType", 5125}, {"count", 6 * cells}, {"type", "SCALAR"}}}},
            {"meshes", {{{"primitives", {{{"attributes", {{"POSITION", 0}}}, {"indices", 1}}}}}}},
            {"scenes", {{{"nodes", {0}}}}},
            {"scene", 0}};
  if (points) g["meshes"][0]["primitives"].push_back({{"attributes", {{"POSITION", 0}}}, {"mode", 0}});
  json nodes = json::array();
  for (int i = 0; i + 1 < levels; ++i) nodes.push_back({{"children", json(std::vector<int>(fanout, i + 1))}});
  nodes.push_back({{"mesh", 0}});
  g["nodes"] = nodes;
  return {g.dump(), bin};
}

/// CPU seconds the process has used (user and system).
double CpuSeconds(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/stat");
  std::string all((std::istreambuf_iterator<char>(in)), {});
  std::istringstream rest(all.substr(all.rfind(')') + 2));
  std::string field;
  double ticks = 0;
  for (int i = 3; i <= 15 && rest >> field; ++i)
    if (i == 14 || i == 15) ticks += std::stod(field);
  return ticks / sysconf(_SC_CLK_TCK);
}

TEST_F(HostileTest, NodeGraphsThatShareChildrenAreCountedBeforeTheyAreExpanded) {
  ServerProcess server(data, {"--max-triangles", "100000"});
  client::Client c(server.Address());
  long rss_before = RssKib(server.pid());
  // 2^59 instances in about 2 KB, with a POINTS primitive at the leaf (one warning a visit):
  // refused at once, naming the node instances, before any is expanded.
  for (auto [levels, fanout] : {std::pair{60, 2}, std::pair{40, 3}, std::pair{25, 2}}) {
    SCOPED_TRACE(::testing::Message() << levels << " levels, fan-out " << fanout);
    auto [json, bin] = DagGltf(levels, fanout, 1, /*points=*/true);
    auto t0 = std::chrono::steady_clock::now();
    ExpectRefused(RawUpload(c, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}), absl::StatusCode::kResourceExhausted, "node instances");
    auto took = std::chrono::steady_clock::now() - t0;
    EXPECT_LT(took, std::chrono::seconds(5));
    std::printf("%d levels, fan-out %d (%zu bytes of JSON): refused in %.1f ms\n", levels, fanout, json.size(),
                std::chrono::duration<double, std::milli>(took).count());
  }
  // Within the visit limit but over --max-triangles once instanced: refused before expanding.
  {
    auto [json, bin] = DagGltf(17, 2, 4, false);  // 2^16 instances of 8 triangles
    ExpectRefused(RawUpload(c, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}), absl::StatusCode::kResourceExhausted, "--max-triangles 100000");
  }
  // A DAG within every limit loads, each instance in place; its warning is kept once.
  {
    auto [json, bin] = DagGltf(11, 2, 1, true);  // 1024 instances of 2 triangles
    v1::SceneInfo info;
    absl::Status s = RawUpload(c, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}, {}, &info);
    ASSERT_TRUE(s.ok()) << s;
    EXPECT_EQ(info.triangles(), 2048u);
    ASSERT_EQ(info.warnings_size(), 2) << "the POINTS primitive's warning, once, and the expansion: " << info.DebugString();
    EXPECT_THAT(info.warnings(1), HasSubstr("bytes uploaded expand to 2048 triangles"));
  }
  EXPECT_LT(RssKib(server.pid()), rss_before + 64 * 1024) << "the refused DAGs grew the server's memory";
  EXPECT_EQ(StagingEntries(data), 0u);
  EXPECT_EQ(server.Stop(SIGTERM), 0);
}

/// Peak resident memory of a process (VmHWM), in KiB.
long PeakRssKib(pid_t pid) {
  std::ifstream in("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(in, line))
    if (line.rfind("VmHWM:", 0) == 0) return std::stol(line.substr(6));
  return -1;
}

TEST_F(HostileTest, LoadsThatFitAloneQueueWhenTheyArriveTogether) {
  // Six raw uploads of about 24 MB each against a 400 MiB budget: each fits alone (evicting
  // the last), so sent at once each waits its turn and evicts as a sequential load does.
  ServerProcess server(data, {"--auto-rebuild", "false", "--memory-budget-mib", "400"});
  ASSERT_TRUE(server.ok()) << server.Log();
  const long at_rest_mib = RssKib(server.pid()) / 1024;  // the process and its libraries
  constexpr int kScenes = 6, kTriangles = 500'000;
  std::vector<absl::Status> got(kScenes);
  std::vector<std::thread> uploads;
  for (int k = 0; k < kScenes; ++k)
    uploads.emplace_back([&, k] {
      std::vector<float> positions;
      std::vector<uint32_t> indices;
      std::mt19937 rng(k);
      std::uniform_real_distribution<float> u(0, 100);
      for (uint32_t t = 0; t < kTriangles; ++t) {
        float x = u(rng), y = u(rng), z = u(rng);
        for (float p : {x, y, z, x + 1, y, z, x, y + 1, z + 0.5f}) positions.push_back(p);
        for (uint32_t i = 0; i < 3; ++i) indices.push_back(3 * t + i);
      }
      client::Client c(server.Address());
      got[k] = c.UploadMesh(positions, indices, "load " + std::to_string(k)).status();
    });
  for (auto& t : uploads) t.join();
  for (int k = 0; k < kScenes; ++k) EXPECT_TRUE(got[k].ok()) << "upload " << k << ": " << got[k];
  long peak_mib = PeakRssKib(server.pid()) / 1024;
  std::printf("six concurrent 24 MB uploads, --memory-budget-mib 400: peak RSS %ld MiB (%ld at rest)\n", peak_mib, at_rest_mib);
  // The budget bounds the scenes, trees and parses; the uploads' bytes in flight (twice each
  // upload's largest message), the process at rest and 32 MiB for the handler threads' stacks
  // and allocator arenas come on top.
  EXPECT_LT(peak_mib, 400 + 6 * 24 * 2 + at_rest_mib + 32) << "the loads went past the budget";
  EXPECT_EQ(server.Stop(SIGTERM), 0);
}

TEST_F(HostileTest, AnUploadExpandsToAtMostItsAllowancePerByte) {
  // 2^17 instances of 96 triangles (12.6M) from about 5 KB: within --max-node-instances and
  // --max-triangles, but not within what 5 KB may expand to; refused before it is expanded,
  // and no memory kept.
  ServerProcess server(data);
  client::Client c(server.Address());
  long rss_before = RssKib(server.pid());
  auto [json, bin] = DagGltf(18, 2, 48, false);
  auto t0 = std::chrono::steady_clock::now();
  ExpectRefused(RawUpload(c, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}), absl::StatusCode::kResourceExhausted,
                "--max-triangles-per-byte 64, at least 1048576");
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(5));
  EXPECT_LT(RssKib(server.pid()), rss_before + 64 * 1024);
  // The allowance is a flag: 0 lifts it (--max-triangles still holds).
  ServerProcess lifted(dir / "lifted", {"--max-triangles-per-byte", "0", "--max-triangles", "1000000"});
  client::Client l(lifted.Address());
  ExpectRefused(RawUpload(l, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}), absl::StatusCode::kResourceExhausted, "--max-triangles 1000000");
}

TEST_F(HostileTest, ASlowLoadStopsAtItsDeadlineAndNeverBlocksOtherScenes) {
  // The slow load is a small upload instanced 2^17 times: its allowance per byte is lifted.
  ServerProcess server(data, {"--drain-seconds", "1", "--max-triangles-per-byte", "0"});
  client::Client c(server.Address());
  // About 2.4M triangles from 2^17 instances of an 18-triangle mesh: seconds to parse and build.
  auto [slow_json, slow_bin] = DagGltf(18, 2, 9, false);
  std::atomic<bool> slow_done{false};
  absl::Status slow;
  auto t0 = std::chrono::steady_clock::now();
  std::thread uploader([&, json = slow_json, bin = slow_bin] {
    slow = RawUpload(c, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}, {}, nullptr, std::chrono::milliseconds(1500));
    slow_done = true;
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  // Another scene uploads, and is queried, while the slow one loads.
  v1::SceneInfo quad;
  absl::Status s = RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &quad, std::chrono::seconds(5));
  EXPECT_TRUE(s.ok()) << s;
  bool overlapped = !slow_done;
  uploader.join();
  auto slow_ms = std::chrono::duration_cast<std::chrono::milliseconds>(std::chrono::steady_clock::now() - t0).count();
  if (slow.code() == absl::StatusCode::kOk) {
    std::printf("the slow upload finished within its 1.5 s deadline (%lld ms): this machine is too fast to check cancellation\n", (long long)slow_ms);
  } else {
    EXPECT_EQ(slow.code(), absl::StatusCode::kDeadlineExceeded) << slow;
    EXPECT_TRUE(overlapped) << "the small upload waited for the slow one";
    // The server itself stops the load (the client's own deadline is not evidence of that).
    bool logged = false;
    for (int i = 0; i < 100 && !logged; ++i) {
      logged = server.Log().find("load cancelled") != std::string::npos;
      if (!logged) std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    EXPECT_TRUE(logged) << server.Log();
    // The server stops working on it once the deadline passes (not minutes later).
    std::this_thread::sleep_for(std::chrono::milliseconds(2500));
    double cpu0 = CpuSeconds(server.pid());
    std::this_thread::sleep_for(std::chrono::seconds(1));
    EXPECT_LT(CpuSeconds(server.pid()) - cpu0, 0.3) << "the server still works on a load whose call has gone";
  }
  EXPECT_TRUE(c.GetScene(quad.scene_id()).ok());
  // SIGTERM during a slow load: the server stops within its drain time and a little more.
  std::thread again([&, json = slow_json, bin = slow_bin] {
    RawUpload(c, "d.gltf", {{"d.gltf", json}, {"d.bin", bin}}, {}, nullptr, std::chrono::seconds(60)).IgnoreError();
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  auto t1 = std::chrono::steady_clock::now();
  EXPECT_EQ(server.Stop(SIGTERM), 0);
  EXPECT_LT(std::chrono::steady_clock::now() - t1, std::chrono::seconds(8)) << server.Log();
  again.join();
}


TEST_F(HostileTest, AnUploadOfTheSameContentRepairsADamagedStoredScene) {
  auto server = std::make_unique<ServerProcess>(data);
  auto c = std::make_unique<client::Client>(server->Address());
  std::vector<std::pair<std::string, std::string>> files = {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}};
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(*c, "q.gltf", files, {}, &info).ok());
  const std::string dir = data + "/scenes/" + info.scene_id();
  // A truncated manifest while the scene is in memory: the same upload repairs it.
  fs::resize_file(dir + "/manifest.json", 10);
  v1::SceneInfo again;
  ASSERT_TRUE(RawUpload(*c, "q.gltf", files, {}, &again).ok());
  EXPECT_TRUE(again.already_stored());
  std::ifstream in(dir + "/manifest.json");
  nlohmann::json m = nlohmann::json::parse(in, nullptr, false);
  ASSERT_FALSE(m.is_discarded()) << "the manifest was not repaired";
  EXPECT_EQ(m["id"], info.scene_id());
  server->Restart();
  c = std::make_unique<client::Client>(server->Address());
  auto after = c->GetScene(info.scene_id());
  ASSERT_TRUE(after.ok()) << "gone after a restart: " << after.status() << "\n" << server->Log();
  // A damaged file, met at a restart: the scene answers DATA_LOSS, then the same upload
  // replaces the file, and the scene survives the next restart.
  server->Stop(SIGTERM);
  fs::resize_file(dir + "/files/q.bin", 10);
  server->Start();
  c = std::make_unique<client::Client>(server->Address());
  ExpectRefused(c->GetScene(info.scene_id()).status(), absl::StatusCode::kDataLoss, "cannot be loaded");
  ASSERT_TRUE(RawUpload(*c, "q.gltf", files, {}, &again).ok());
  EXPECT_EQ(fs::file_size(dir + "/files/q.bin"), QuadBin().size());
  server->Restart();
  c = std::make_unique<client::Client>(server->Address());
  auto repaired = c->GetScene(info.scene_id());
  ASSERT_TRUE(repaired.ok()) << repaired.status() << "\n" << server->Log();
  EXPECT_EQ(repaired->triangles(), 2u);
  EXPECT_THAT(server->Log(), HasSubstr("repaired"));
}

TEST_F(HostileTest, FifosInTheStoreNeverBlockStartOrLoads) {
  std::string a_id, b_id;
  {
    ServerProcess server(data, {"--auto-rebuild", "false"});
    client::Client c(server.Address());
    v1::SceneInfo a, b;
    ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &a).ok());
    ASSERT_TRUE(RawUpload(c, "r.gltf", {{"r.gltf", QuadGltf("r.bin").dump()}, {"r.bin", QuadBin()}}, {}, &b).ok());
    std::string rays;
    for (int i = 0; i < 32; ++i) rays += Ray(0.03f * i, 0.5f);
    ASSERT_TRUE(c.SubmitRays(a.scene_id(), rays).ok());
    auto job = c.Rebuild(a.scene_id());
    ASSERT_TRUE(job.ok()) << job.status();
    ASSERT_TRUE(c.WatchRebuild(*job, nullptr).ok());
    a_id = a.scene_id(), b_id = b.scene_id();
  }
  // Every kind of stored file of scene a replaced by a FIFO but its own files; b's buffer too.
  std::string a = data + "/scenes/" + a_id, b = data + "/scenes/" + b_id;
  ASSERT_TRUE(fs::exists(a + "/srdh.tree"));
  for (const std::string& f : {a + "/srdh.tree", a + "/sah.tree", a + "/rays/local.rays", a + "/rays/local.seen", a + "/rebuild.lease", b + "/files/r.bin"}) {
    fs::remove(f);
    ASSERT_EQ(mkfifo(f.c_str(), 0600), 0) << f;
  }
  auto t0 = std::chrono::steady_clock::now();
  ServerProcess server(data, {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(15)) << server.Log();
  auto sa = c.GetScene(a_id);
  ASSERT_TRUE(sa.ok()) << sa.status() << "\n" << server.Log();  // its trees are rebuilt, its ray set dropped
  EXPECT_TRUE(c.Occluded(a_id, Ray(0.5f, 0.5f)).ok());
  ExpectRefused(c.GetScene(b_id).status(), absl::StatusCode::kDataLoss, "not a regular file");
  auto job = c.Rebuild(a_id);  // the lease file is a FIFO: refused or answered, never hung
  if (job.ok()) EXPECT_TRUE(c.WatchRebuild(*job, nullptr).ok());
  EXPECT_EQ(server.Stop(SIGTERM), 0);
}

TEST_F(HostileTest, TrafficSampledDuringSubmitRaysAndEvictionIsKept) {
  // Three closed cubes and a budget that holds two of them (as the eviction test sizes it).
  std::vector<std::string> cubes;
  for (int i = 0; i < 3; ++i) {
    cubes.push_back(dir / ("cube" + std::to_string(i) + ".obj"));
    srdh::testing::WriteText(cubes.back(), srdh::testing::ObjText(srdh::testing::Place(srdh::testing::TiledCube(64), 1.0 + i, 0.0)));
  }
  uint64_t one = 0;
  {
    ServerProcess probe(dir / "probe", {"--poll-seconds", "0"});
    auto m = client::Client(probe.Address()).Upload(cubes[0]);
    ASSERT_TRUE(m.ok()) << m.status();
    one = m->memory_bytes();
  }
  const double bytes = std::max(2.6 * double(one), 8.8 * double(fs::file_size(cubes[0])));
  ASSERT_LT(bytes, 3.0 * double(one)) << "the cubes no longer fit the test's arithmetic";
  ServerProcess server(data, {"--auto-rebuild", "false", "--poll-seconds", "0", "--memory-budget-mib",
                              std::to_string(static_cast<uint64_t>(std::ceil(bytes / (1 << 20))))});
  client::Client c(server.Address());
  auto info = c.Upload(cubes[0]);
  ASSERT_TRUE(info.ok()) << info.status();
  std::string ten;
  for (int i = 0; i < 10; ++i) {
    float r[8] = {0.1f * i, 0.3f, -3, 0, 1.0f, 0.1f, 1, INFINITY};
    ten.append(reinterpret_cast<const char*>(r), 32);
  }
  constexpr int kBatches = 150;
  std::thread submitter([&] {
    for (int i = 0; i < kBatches; ++i) EXPECT_TRUE(c.SubmitRays(info->scene_id(), ten).ok());
  });
  std::thread sampler([&] {
    for (int i = 0; i < kBatches; ++i) {
      grpc::ClientContext ctx;
      v1::OccludedRequest req;
      req.set_scene_id(info->scene_id());
      req.set_rays(ten);
      req.set_sample_fraction(1);
      v1::OccludedResponse resp;
      grpc::Status st = c.stub().Occluded(&ctx, req, &resp);
      EXPECT_TRUE(st.ok()) << st.error_message();
    }
  });
  submitter.join();
  sampler.join();
  auto s = c.GetScene(info->scene_id());
  ASSERT_TRUE(s.ok());
  EXPECT_EQ(s->ray_set_size(), 2u * kBatches * 10) << "rays sampled from queries while SubmitRays wrote the set were lost";
  // Evicted by two more uploads (the least recently used), then reloaded: every ray is kept.
  ASSERT_TRUE(c.Upload(cubes[1]).ok());
  ASSERT_TRUE(c.Upload(cubes[2]).ok());
  EXPECT_THAT(server.Log(), HasSubstr(info->scene_id() + " evicted"));
  auto back = c.GetScene(info->scene_id());
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->ray_set_size(), 2u * kBatches * 10) << "the eviction dropped rays";
}


TEST_F(HostileTest, BoundaryRaysAnswerTheSameOnEveryTree) {
  ServerProcess server(data, {"--auto-rebuild", "false"});
  client::Client c(server.Address());
  v1::SceneInfo info;
  ASSERT_TRUE(RawUpload(c, "q.gltf", {{"q.gltf", QuadGltf("q.bin").dump()}, {"q.bin", QuadBin()}}, {}, &info).ok());
  auto ray = [](float ox, float oy, float oz, float dx, float dy, float dz, float tmin, float tmax) {
    float r[8] = {ox, oy, oz, tmin, dx, dy, dz, tmax};
    return std::string(reinterpret_cast<const char*>(r), 32);
  };
  // The quad is z = 0 over [0,1]^2; each ray hits it at t = 1 unless said otherwise.
  struct Case {
    const char* what;
    std::string bytes;
    int want;  // -1: not asserted, only that every tree agrees
  };
  std::vector<Case> cases = {
      {"tmin = tmax = the hit's t", ray(0.5f, 0.5f, 1, 0, 0, -1, 1, 1), 1},
      {"tmax one ulp short of the surface", ray(0.5f, 0.5f, 1, 0, 0, -1, 0, std::nextafter(1.0f, 0.0f)), 0},
      {"|d| = 1e-30", ray(0.5f, 0.5f, 1, 0, 0, -1e-30f, 0, INFINITY), 1},
      {"through a vertex from 1e18 away", ray(0, 0, 1e18f, 0, 0, -1, 0, INFINITY), -1},
      {"through an edge from 1e18 away", ray(0.5f, 0, 1e18f, 0, 0, -1, 0, INFINITY), -1},
  };
  for (const Case& k : cases) {
    SCOPED_TRACE(k.what);
    std::set<int> answers;
    for (v1::Tree tree : {v1::TREE_SAH, v1::TREE_EMBREE, v1::TREE_AUTO})
      for (v1::Precision p : {v1::PRECISION_FAST, v1::PRECISION_ROBUST}) {
        auto r = c.Occluded(info.scene_id(), k.bytes, tree, v1::KERNEL_FRONT_TO_BACK, false, v1::LAYOUT_DEFAULT, p);
        ASSERT_TRUE(r.ok()) << r.status();
        int got = client::Bit(r->occluded(), 0);
        answers.insert(got);
        if (k.want >= 0) EXPECT_EQ(got, k.want) << "tree " << tree << " precision " << p;
      }
    EXPECT_EQ(answers.size(), 1u) << "the trees answer differently";
  }
}

}  // namespace
}  // namespace srdh
