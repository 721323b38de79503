// A real srdh-server whose working directory holds a FIFO named leak.tif: uploads whose
// texture is named leak.tif (a glTF image, an OBJ map_d) with bytes that are no image are
// answered promptly with an error naming the texture, the FIFO is never opened, and the
// server goes on answering uploads.
#include <gtest/gtest.h>
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <string>
#include <utility>
#include <vector>
#include <nlohmann/json.hpp>

#include "client/client.h"
#include "service/raw_upload.h"
#include "fixtures/server_process.h"
#include "test_env.h"

namespace srdh {
namespace {

namespace fs = std::filesystem;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;

/// One upload of `files` (path, bytes), the first being the scene file.
absl::Status Upload(client::Client& c, const std::vector<std::pair<std::string, std::string>>& files, v1::SceneInfo* info = nullptr) {
  return RawUpload(c, files[0].first, files, {}, info, std::chrono::seconds(20));
}

/// The quad's glTF, alpha-masked by the image `image_uri`.
std::string QuadGltf(const std::string& image_uri) {
  using nlohmann::json;
  json g = {{"asset", {{"version", "2.0"}}},
            {"buffers", {{{"uri", "q.bin"}, {"byteLength", 92}}}},
            {"bufferViews", {{{"buffer", 0}, {"byteOffset", 0}, {"byteLength", 48}},
                             {{"buffer", 0}, {"byteOffset", 48}, {"byteLength", 32}},
                             {{"buffer", 0}, {"byteOffset", 80}, {"byteLength", 12}}}},
            {"accessors", {{{"bufferView", 0}, {"componentType", 5126}, {"count", 4}, {"type", "VEC3"}},
                           {{"bufferView", 1}, {"componentType", 5126}, {"count", 4}, {"type", "VEC2"}},
                           {{"bufferView", 2}, {"componentType", 5123}, {"count", 6}, {"type", "SCALAR"}}}},
            {"meshes", {{{"primitives", {{{"attributes", {{"POSITION", 0}, {"TEXCOORD_0", 1}}}, {"indices", 2}, {"material", 0}}}}}}},
            {"images", {{{"uri", image_uri}}}},
            {"textures", {{{"source", 0}}}},
            {"materials", {{{"alphaMode", "MASK"}, {"pbrMetallicRoughness", {{"baseColorTexture", {{"index", 0}}}}}}}},
            {"nodes", {{{"mesh", 0}}}},
            {"scenes", {{{"nodes", {0}}}}},
            {"scene", 0}};
  return g.dump();
}

constexpr const char* kObj = "mtllib m.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n";

void ExpectRefusedPromptly(client::Client& c, const std::vector<std::pair<std::string, std::string>>& files, const std::string& what) {
  auto t0 = std::chrono::steady_clock::now();
  absl::Status s = Upload(c, files);
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(10)) << what;
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << what << ": " << s;
  EXPECT_NE(s.message().find("leak.tif"), std::string::npos) << what << ": the message names the texture: " << s;
  EXPECT_EQ(s.message().find("does not exist"), std::string::npos) << what << ": " << s;
  EXPECT_EQ(s.message().find("format reader"), std::string::npos) << what << ": " << s;
}

TEST(ImagesServerTest, ATextureNamedLikeAFifoInTheWorkingDirectoryIsDecodedFromTheUpload) {
  TempDir dir;
  const std::string fifo = dir / "leak.tif";
  ASSERT_EQ(mkfifo(fifo.c_str(), 0600), 0);
  // The server starts in `dir` (the child inherits the working directory).
  fs::path saved = fs::current_path();
  fs::current_path(dir.path());
  ServerProcess server(dir / "data");
  fs::current_path(saved);
  client::Client c(server.Address());

  const std::string garbage = "this is not an image, only bytes named like one";
  const std::string tiff_magic("II*\0\x08\0\0\0not a tiff", 18);
  for (const std::string& bytes : {garbage, tiff_magic}) {
    ExpectRefusedPromptly(c, {{"q.gltf", QuadGltf("leak.tif")}, {"q.bin", QuadBin()}, {"leak.tif", bytes}}, "glTF image");
    ExpectRefusedPromptly(c, {{"a.obj", kObj}, {"m.mtl", "newmtl m\nmap_d leak.tif\n"}, {"leak.tif", bytes}}, "OBJ map_d");
  }
  // A later upload still works, and a real image called leak.tif is decoded as what it is.
  std::string png = srdh::testing::ReadText(srdh::testing::BundledScenes() + "/foliage/textures/leaf.png");
  ASSERT_GT(png.size(), 8u);
  v1::SceneInfo info;
  absl::Status s = Upload(c, {{"q.gltf", QuadGltf("leak.tif")}, {"q.bin", QuadBin()}, {"leak.tif", png}}, &info);
  ASSERT_TRUE(s.ok()) << s << "\n" << server.Log();
  s = Upload(c, {{"a.obj", kObj}, {"m.mtl", "newmtl m\nmap_d leak.tif\n"}, {"leak.tif", png}});
  EXPECT_TRUE(s.ok()) << s;
  // Nothing ever opened the FIFO for reading: a writer that does not block finds no reader.
  int fd = open(fifo.c_str(), O_WRONLY | O_NONBLOCK);
  EXPECT_LT(fd, 0) << "someone holds the FIFO open";
  EXPECT_EQ(errno, ENXIO);
  if (fd >= 0) close(fd);
  EXPECT_EQ(server.Stop(SIGTERM), 0) << server.Log();
}

}  // namespace
}  // namespace srdh
