// srdh-render as a user runs it, against a real srdh-server on loopback: the same image from
// every tree, the pre-render pipeline in one command, a stored reference, and clear errors.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <string>
#include <vector>

#include "fixtures/server_process.h"
#include "test_env.h"
#include <OpenImageIO/imageio.h>

namespace srdh {
namespace {

using ::testing::ContainsRegex;
using ::testing::HasSubstr;
using srdh::testing::ServerProcess;
using srdh::testing::TempDir;

using Result = srdh::testing::CommandResult;
using srdh::testing::Sh;

std::string Render() {
  const char* r = std::getenv("SRDH_RENDER");
  EXPECT_TRUE(r) << "SRDH_RENDER not set (run through ctest)";
  return r ? r : "srdh-render";
}

struct Image {
  int width = 0, height = 0, channels = 0;
  std::vector<float> data;
};

Image Read(const std::string& path) {
  Image img;
  auto in = OIIO::ImageInput::open(path);
  EXPECT_TRUE(in) << path << ": " << OIIO::geterror();
  if (!in) return img;
  const OIIO::ImageSpec& spec = in->spec();
  img.width = spec.width, img.height = spec.height, img.channels = spec.nchannels;
  img.data.resize(size_t(img.width) * img.height * img.channels);
  in->read_image(0, 0, 0, img.channels, OIIO::TypeDesc::FLOAT, img.data.data());
  in->close();
  return img;
}

TEST(RenderTest, EveryTreeRendersTheSameImageAndThePipelineRunsInOneCommand) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  std::string room = srdh::testing::BundledScenes() + "/room";
  std::string base = Render() + " " + room + " --server " + server.Address() + " --res 48 --spp 2 -q";
  // Before any rebuild: sah, embree and auto.
  for (std::string tree : {"sah", "embree", "auto"}) {
    Result r = Sh(base + " --tree " + tree + " --out " + (dir / (tree + ".exr")));
    ASSERT_EQ(r.code, 0) << tree << ": " << r.err;
    EXPECT_THAT(r.out, HasSubstr("shadow rays")) << tree;
  }
  // The paper's pipeline: render, pre-render 16x16, submit, rebuild, render again.
  Result pipe = Sh(base + " --prerender 16 --tree srdh --out " + (dir / "srdh.exr") + " --heatmap " + (dir / "heat.png"));
  ASSERT_EQ(pipe.code, 0) << pipe.err;
  EXPECT_THAT(pipe.out, HasSubstr("before: 48x48"));
  EXPECT_THAT(pipe.out, HasSubstr("pre-render 16x16"));
  EXPECT_THAT(pipe.out, HasSubstr("rebuild: version 2"));
  EXPECT_THAT(pipe.out, HasSubstr("after: 48x48"));
  EXPECT_THAT(pipe.out, HasSubstr("tree srdh v2"));
  EXPECT_THAT(pipe.out, HasSubstr("steps/ray"));
  Image ref = Read(dir / "embree.exr");
  ASSERT_EQ(ref.width, 48);
  double sum = 0;
  for (float v : ref.data) sum += v;
  EXPECT_GT(sum, 0.0) << "the room is lit";
  for (std::string tree : {"sah", "auto", "srdh"}) {
    Image img = Read(dir / (tree + ".exr"));
    EXPECT_EQ(img.data, ref.data) << tree << " renders a different image from embree";
  }
  Image heat = Read(dir / "heat.png");
  EXPECT_EQ(heat.width, 48);
  EXPECT_GT(heat.height, 48) << "the legend below the image";
}

TEST(RenderTest, LocalRendersTheServersImageWithNoServer) {
  TempDir dir;
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  std::string room = srdh::testing::BundledScenes() + "/room";
  std::string args = " --res 48 --spp 2 -q --prerender 16";
  Result remote = Sh(Render() + " " + room + " --server " + server.Address() + args + " --out " + (dir / "server.exr"));
  ASSERT_EQ(remote.code, 0) << remote.err;
  // No --server, and none needed: a target that nothing listens on.
  Result local = Sh(Render() + " " + room + " --local --server 127.0.0.1:1" + args + " --threads 2 --out " + (dir / "local.exr"));
  ASSERT_EQ(local.code, 0) << local.err;
  EXPECT_THAT(local.out, HasSubstr("in this process"));
  EXPECT_THAT(local.out, HasSubstr("rebuild: version 2"));
  EXPECT_THAT(local.out, HasSubstr("after: 48x48"));
  EXPECT_THAT(local.out, ContainsRegex("after: 48x48, [0-9]+ primary hits, [0-9]+ shadow rays, tree (srdh|sah) v2"));
  Image a = Read(dir / "server.exr"), b = Read(dir / "local.exr");
  ASSERT_EQ(a.width, 48);
  EXPECT_EQ(a.data, b.data) << "the engine in process answers as the server does";
}

TEST(RenderTest, AttachRendersTheServersImageOnTheServersTrees) {
  TempDir dir;
  std::string room = srdh::testing::BundledScenes() + "/room";
  std::string args = " --res 48 --spp 2 -q --prerender 16";
  ServerProcess server(dir / "data", {"--auto-rebuild", "false"});
  Result remote = Sh(Render() + " " + room + " --server " + server.Address() + args + " --out " + (dir / "server.exr"));
  ASSERT_EQ(remote.code, 0) << remote.err;
  // A second server, fresh: the attached run meets the versions the first run met.
  ServerProcess other(dir / "data2", {"--auto-rebuild", "false"});
  Result attached = Sh(Render() + " " + room + " --attach --server " + other.Address() + args + " --threads 2 --out " + (dir / "attached.exr"));
  ASSERT_EQ(attached.code, 0) << attached.err;
  EXPECT_THAT(attached.out, HasSubstr("attached: version 1"));
  EXPECT_THAT(attached.out, HasSubstr("rebuild: version 2"));
  EXPECT_THAT(attached.out, HasSubstr("attached: version 2 arrived from the server"));
  // Version 2's auto tree is the one the server timed faster on its ray set (SRDH or the SAH
  // tree under the order the rebuild chose): either, on version 2.
  EXPECT_THAT(attached.out, ContainsRegex("after: 48x48, [0-9]+ primary hits, [0-9]+ shadow rays, tree (srdh|sah) v2"));
  EXPECT_THAT(attached.out, HasSubstr("on the server's trees (--attach)"));
  EXPECT_THAT(attached.out, HasSubstr("connected"));
  Image a = Read(dir / "server.exr"), b = Read(dir / "attached.exr");
  ASSERT_EQ(a.width, 48);
  EXPECT_EQ(a.data, b.data) << "the attached engine answers as the server does";
}

TEST(RenderTest, MatchesTheStoredReference) {
  TempDir dir;
  ServerProcess server(dir / "data");
  std::string out = dir / "room.png";
  Result r = Sh(Render() + " " + srdh::testing::BundledScenes() + "/room --server " + server.Address() +
                " --res 64 --spp 4 --tree embree -q --out " + out);
  ASSERT_EQ(r.code, 0) << r.err;
  Image got = Read(out), want = Read(std::string(SRDH_TEST_DATA) + "/room64.png");
  ASSERT_EQ(got.width, want.width);
  ASSERT_EQ(got.data.size(), want.data.size());
  double diff = 0;
  for (size_t i = 0; i < got.data.size(); ++i) diff += std::fabs(got.data[i] - want.data[i]);
  EXPECT_LT(diff / got.data.size(), 2.0 / 255) << "mean absolute difference from tests/data/room64.png";
}

TEST(RenderTest, LeavesTakeTheirColourFromTheBaseColourTexture) {
  // foliage's leaf material is white with a green leaf.png (sRGB 40, 140, 40); its ground is
  // white. Green pixels can only come from the texture.
  TempDir dir;
  ServerProcess server(dir / "data");
  std::string out = dir / "foliage.exr";
  Result r = Sh(Render() + " " + srdh::testing::BundledScenes() + "/foliage --server " + server.Address() +
                " --res 64 --spp 2 --tree embree -q --out " + out);
  ASSERT_EQ(r.code, 0) << r.err;
  Image img = Read(out);
  ASSERT_GE(img.channels, 3);
  size_t green = 0, grey = 0, lit = 0;
  for (size_t p = 0; p < size_t(img.width) * img.height; ++p) {
    const float* c = &img.data[p * img.channels];
    if (c[1] <= 1e-4f) continue;
    ++lit;
    green += c[1] > 5 * c[0] && c[1] > 5 * c[2];
    grey += std::fabs(c[0] - c[1]) < 1e-3f * c[1] && std::fabs(c[2] - c[1]) < 1e-3f * c[1];
  }
  std::printf("lit pixels %zu: %zu green (leaves), %zu grey (ground, trunk)\n", lit, green, grey);
  EXPECT_GT(green, lit / 40) << "leaf pixels shaded with the texture";
  EXPECT_GT(grey, lit / 20) << "untextured surfaces stay white-lit";
}

TEST(RenderTest, BadArgumentsAndAMissingServerSayWhatIsWrong) {
  TempDir dir;
  std::string room = srdh::testing::BundledScenes() + "/room";
  Result no_out = Sh(Render() + " " + room);
  EXPECT_NE(no_out.code, 0);
  EXPECT_THAT(no_out.err, HasSubstr("--out"));
  Result bad_tree = Sh(Render() + " " + room + " --out x.png --tree fastest");
  EXPECT_NE(bad_tree.code, 0);
  EXPECT_THAT(bad_tree.err, HasSubstr("fastest"));
  Result no_view = Sh(Render() + " " + room + " --out x.png --view " + (dir / "none.json"));
  EXPECT_EQ(no_view.code, 1);
  EXPECT_THAT(no_view.err, HasSubstr("none.json"));
  Result no_server = Sh(Render() + " " + room + " --out " + (dir / "x.png") + " --server 127.0.0.1:1");
  EXPECT_EQ(no_server.code, 1);
  EXPECT_THAT(no_server.err, HasSubstr("server 127.0.0.1:1"));
  EXPECT_EQ(Sh(Render() + " --help").code, 0);
  EXPECT_THAT(Sh(Render() + " --help").out, HasSubstr("--prerender"));
}

}  // namespace
}  // namespace srdh
