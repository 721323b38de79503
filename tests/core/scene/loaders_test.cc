// Loaders on the bundled scenes, the shared scenes, glTF features, and broken files.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>
#include <map>
#include <nlohmann/json.hpp>

#include "core/scene/loaders.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using nlohmann::json;
using srdh::testing::TempDir;
using srdh::testing::WriteText;

TEST(LoadersTest, BundledScenesLoadWithTheirKnownTriangleCounts) {
  // room: 17 boxes; courtyard: 16 boxes; foliage: 2 boxes + 400 leaf quads.
  const std::map<std::string, size_t> expected = {{"room", 204},      {"room-tiny", 204},
                                                  {"room-huge", 204}, {"room-far", 204},
                                                  {"courtyard", 192}, {"foliage", 824}};
  std::string dir = srdh::testing::BundledScenes();
  for (const auto& [name, triangles] : expected) {
    absl::StatusOr<Scene> scene = LoadScene(dir + "/" + name);
    ASSERT_TRUE(scene.ok()) << scene.status();
    EXPECT_EQ(scene->TriangleCount(), triangles) << name;
    EXPECT_TRUE(scene->warnings.empty()) << name << ": " << scene->warnings.front();
  }
}

TEST(LoadersTest, BundledRoomCopiesAreScaledAndMovedExactly) {
  std::string dir = srdh::testing::BundledScenes();
  Bounds3 base = LoadScene(dir + "/room")->ComputeBounds();
  Bounds3 far = LoadScene(dir + "/room-far")->ComputeBounds();
  Bounds3 huge = LoadScene(dir + "/room-huge")->ComputeBounds();
  Bounds3 tiny = LoadScene(dir + "/room-tiny")->ComputeBounds();
  for (int a = 0; a < 3; ++a) {
    EXPECT_EQ(far.min[a], base.min[a] + 1e7f) << a;  // integer grid: exact in float32
    EXPECT_EQ(far.max[a], base.max[a] + 1e7f) << a;
    EXPECT_EQ(huge.max[a], base.max[a] * 1e4f) << a;
    EXPECT_NEAR(tiny.max[a], base.max[a] * 1e-4f, 1e-9f) << a;
  }
}

TEST(LoadersTest, FoliageLeavesAreAlphaTested) {
  absl::StatusOr<Scene> scene = LoadScene(srdh::testing::BundledScenes() + "/foliage");
  ASSERT_TRUE(scene.ok()) << scene.status();
  EXPECT_EQ(scene->alpha_triangles.size(), 800u);
  ASSERT_EQ(scene->alpha_textures.size(), 1u);
  EXPECT_EQ(scene->alpha_textures[0].width, 64);
  // The leaf mask is opaque at its centre and transparent at its corner.
  uint32_t leaf = 24;  // first leaf triangle (after the 2 boxes)
  ASSERT_TRUE(scene->IsAlphaTested(leaf));
  ASSERT_FALSE(scene->IsAlphaTested(0));
  const AlphaTriangle& a = scene->alpha_triangles[scene->alpha_slot[leaf]];
  EXPECT_EQ(a.cutoff, 0.5f);
  const AlphaTexture& tex = scene->alpha_textures[0];
  EXPECT_EQ(tex.Sample(0.25f, 0.5f), 1.0f);
  EXPECT_EQ(tex.Sample(0.01f, 0.01f), 0.0f);
}

TEST(LoadersTest, BaseColoursForRenderersComeFromTheMaterials) {
  TempDir dir;
  WriteText(dir / "c.mtl", "newmtl red\nKd 0.8 0.1 0.1\nnewmtl blue\nKd 0.1 0.2 0.9\n");
  WriteText(dir / "c.obj", "mtllib c.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nusemtl red\nf 1 2 3\nusemtl blue\nf 2 4 3\nf 1 2 4\n");
  absl::StatusOr<Scene> s = LoadScene(dir / "c.obj");
  ASSERT_TRUE(s.ok()) << s.status();
  ASSERT_EQ(s->base_colour.size(), 3u);
  EXPECT_FLOAT_EQ(s->base_colour[0].x, 0.8f);
  EXPECT_FLOAT_EQ(s->base_colour[0].y, 0.1f);
  EXPECT_FLOAT_EQ(s->base_colour[1].z, 0.9f);
  EXPECT_FLOAT_EQ(s->base_colour[2].z, 0.9f);
  // The bundled glTF room names no colour: white, one per triangle.
  absl::StatusOr<Scene> room = LoadScene(srdh::testing::BundledScenes() + "/room");
  ASSERT_TRUE(room.ok());
  ASSERT_EQ(room->base_colour.size(), room->TriangleCount());
  EXPECT_EQ(room->base_colour[0].x, 1.0f);
}

float SrgbToLinear(float c) { return c <= 0.04045f ? c / 12.92f : std::pow((c + 0.055f) / 1.055f, 2.4f); }

TEST(LoadersTest, BaseColourTexturesLoadOnlyForShading) {
  std::string foliage = srdh::testing::BundledScenes() + "/foliage";
  absl::StatusOr<Scene> plain = LoadScene(foliage);
  ASSERT_TRUE(plain.ok()) << plain.status();
  EXPECT_TRUE(plain->colour_textures.empty()) << "visibility does not decode colour";
  EXPECT_TRUE(plain->colour_texture.empty());
  absl::StatusOr<Scene> s = LoadScene(foliage, LoadLimits{.shading = true});
  ASSERT_TRUE(s.ok()) << s.status();
  ASSERT_EQ(s->colour_textures.size(), 1u);
  ASSERT_EQ(s->colour_texture.size(), s->TriangleCount());
  size_t textured = 0;
  for (uint32_t t = 0; t < s->TriangleCount(); ++t) textured += s->colour_texture[t] != Scene::kOpaque;
  EXPECT_EQ(textured, 800u) << "the leaf cards, as for alpha";
  // leaf.png is sRGB (40, 140, 40) everywhere; the ground is untextured white.
  Vec3 leaf = s->BaseColour(24, 0.3f, 0.3f);
  EXPECT_NEAR(leaf.x, SrgbToLinear(40 / 255.0f), 1e-4f);
  EXPECT_NEAR(leaf.y, SrgbToLinear(140 / 255.0f), 1e-4f);
  EXPECT_EQ(s->BaseColour(0, 0.3f, 0.3f).y, 1.0f);
  // OBJ map_Kd, times Kd.
  TempDir dir;
  std::filesystem::copy_file(foliage + "/textures/leaf.png", dir / "leaf.png");
  WriteText(dir / "m.mtl", "newmtl leaf\nKd 0.5 0.5 0.5\nmap_Kd leaf.png\nnewmtl gone\nmap_Kd nope.png\n");
  WriteText(dir / "a.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl leaf\nf 1/1 2/2 3/3\nusemtl gone\nf 1/1 3/3 2/2\n");
  absl::StatusOr<Scene> obj = LoadScene(dir / "a.obj", LoadLimits{.shading = true});
  ASSERT_TRUE(obj.ok()) << obj.status();
  ASSERT_EQ(obj->colour_texture.size(), 2u);
  EXPECT_NEAR(obj->BaseColour(0, 0.2f, 0.2f).y, 0.5f * SrgbToLinear(140 / 255.0f), 1e-4f);
  EXPECT_EQ(obj->colour_texture[1], Scene::kOpaque) << "a missing map_Kd leaves the colour untextured";
  ASSERT_FALSE(obj->warnings.empty());
  EXPECT_THAT(obj->warnings.back(), HasSubstr("nope.png"));
}

TEST(LoadersTest, ColourTexturesAreBilinearAndRepeat) {
  ColourTexture t;
  t.width = 2, t.height = 1;
  t.rgb = {0, 0, 0, 1, 1, 1};  // black, white
  EXPECT_NEAR(t.Sample(0.25f, 0.5f).x, 0.0f, 1e-6f) << "a texel centre";
  EXPECT_NEAR(t.Sample(0.75f, 0.5f).x, 1.0f, 1e-6f);
  EXPECT_NEAR(t.Sample(0.5f, 0.5f).x, 0.5f, 1e-6f) << "halfway between centres";
  EXPECT_NEAR(t.Sample(0.0f, 0.5f).x, 0.5f, 1e-6f) << "wraps to the last texel";
  EXPECT_NEAR(t.Sample(1.25f, -3.5f).x, 0.0f, 1e-6f) << "repeats";
}

TEST(LoadersTest, SharedScenesLoadWithTheReadmeTriangleCounts) {
  SRDH_NEED_SHARED_SCENES();
  // The shared scenes' README, "triangles" column.
  const std::map<std::string, size_t> expected = {
      {"sibenik", 73564},      {"sponza-dabrovic", 66445}, {"living-room", 143163},
      {"classroom", 103832},   {"staircase", 262661},      {"bedroom", 449386},
      {"stanford-bunny", 69451}, {"balloon-gltf", 35698},  {"pine-tree-gltf", 1650}};
  std::string dir = srdh::testing::SharedScenes();
  for (const auto& [name, triangles] : expected) {
    absl::StatusOr<Scene> scene = LoadScene(dir + "/" + name);
    ASSERT_TRUE(scene.ok()) << scene.status();
    EXPECT_EQ(scene->TriangleCount(), triangles) << name;
    bool alpha = name == "living-room" || name == "pine-tree-gltf";
    EXPECT_EQ(scene->HasAlpha(), alpha) << name;
  }
}

TEST(LoadersTest, MissingTextureIsAWarningNotAFailure) {
  SRDH_NEED_SHARED_SCENES();
  // The pine tree's normal map is not shipped (shared README); its alpha atlas is.
  absl::StatusOr<Scene> scene = LoadScene(srdh::testing::SharedScenes() + "/pine-tree-gltf");
  ASSERT_TRUE(scene.ok()) << scene.status();
  bool warned = false;
  for (const std::string& w : scene->warnings) warned |= w.find("M_TreeAtlas_normal") != std::string::npos;
  EXPECT_TRUE(warned);
  EXPECT_GT(scene->alpha_triangles.size(), 1000u);
}

// --- glTF features, on small files written here ---------------------------------------

/// A one-primitive glTF with an external .bin.
struct MiniGltf {
  std::vector<float> positions;      ///< xyz triples
  int position_stride = 0;           ///< bytes; 0 = tightly packed
  std::vector<uint32_t> indices;     ///< empty = non-indexed
  int index_type = 5125;             ///< 5121, 5123 or 5125
  int mode = 4;
  json node = json::object();
  json extra_root;                   ///< merged into the document last

  std::string Write(const TempDir& dir, const std::string& name = "m.gltf") const {
    std::vector<uint8_t> bin;
    int stride = position_stride ? position_stride : 12;
    size_t count = positions.size() / 3;
    bin.resize(stride * count);
    for (size_t i = 0; i < count; ++i) std::memcpy(&bin[i * stride], &positions[3 * i], 12);
    size_t index_offset = (bin.size() + 3) & ~size_t{3};
    bin.resize(index_offset);
    int isize = index_type == 5121 ? 1 : index_type == 5123 ? 2 : 4;
    for (uint32_t i : indices)
      for (int b = 0; b < isize; ++b) bin.push_back(static_cast<uint8_t>(i >> (8 * b)));
    srdh::testing::WriteBytes(dir / "m.bin", bin.data(), bin.size());
    json views = json::array({{{"buffer", 0}, {"byteOffset", 0}, {"byteLength", stride * count}}});
    if (position_stride) views[0]["byteStride"] = position_stride;
    json accessors = json::array({{{"bufferView", 0}, {"componentType", 5126}, {"count", count}, {"type", "VEC3"}}});
    json prim = {{"attributes", {{"POSITION", 0}}}, {"mode", mode}};
    if (!indices.empty()) {
      views.push_back({{"buffer", 0}, {"byteOffset", index_offset}, {"byteLength", indices.size() * isize}});
      accessors.push_back({{"bufferView", 1}, {"componentType", index_type}, {"count", indices.size()}, {"type", "SCALAR"}});
      prim["indices"] = 1;
    }
    json n = node;
    n["mesh"] = 0;
    json doc = {{"asset", {{"version", "2.0"}}},
                {"scene", 0},
                {"scenes", json::array({{{"nodes", {0}}}})},
                {"nodes", json::array({n})},
                {"meshes", json::array({{{"primitives", json::array({prim})}}})},
                {"buffers", json::array({{{"uri", "m.bin"}, {"byteLength", bin.size()}}})},
                {"bufferViews", views},
                {"accessors", accessors}};
    if (!extra_root.is_null()) doc.update(extra_root);
    WriteText(dir / name, doc.dump());
    return dir / name;
  }
};

const std::vector<float> kFourVertices = {0, 0, 0, 1, 0, 0, 1, 1, 0, 0, 1, 0};

TEST(GltfTest, ModesIndexTypesAndStride) {
  TempDir dir;
  struct Case { int mode; int index_type; std::vector<uint32_t> indices; size_t triangles; };
  std::vector<Case> cases = {
      {4, 5121, {0, 1, 2, 0, 2, 3}, 2},   // TRIANGLES, uint8
      {4, 5123, {0, 1, 2, 0, 2, 3}, 2},   // uint16
      {4, 5125, {}, 1},                   // non-indexed: 4 vertices, 1 triangle (+1 left over)
      {5, 5123, {0, 1, 3, 2}, 2},         // TRIANGLE_STRIP
      {6, 5125, {0, 1, 2, 3}, 2},         // TRIANGLE_FAN
      {5, 5123, {0, 1, 2, 2, 3, 3}, 1},   // strip whose repeated indices make 3 degenerate triangles
  };
  for (const Case& c : cases) {
    MiniGltf g;
    g.positions = kFourVertices;
    g.indices = c.indices;
    g.index_type = c.index_type;
    g.mode = c.mode;
    g.position_stride = 16;  // byteStride honoured
    absl::StatusOr<Scene> scene = LoadScene(g.Write(dir));
    ASSERT_TRUE(scene.ok()) << scene.status();
    EXPECT_EQ(scene->TriangleCount(), c.triangles) << "mode " << c.mode;
    EXPECT_EQ(scene->ComputeBounds().max.x, 1.0f);
    EXPECT_EQ(scene->ComputeBounds().max.z, 0.0f);
  }
  MiniGltf fan;
  fan.positions = kFourVertices;
  fan.indices = {0, 1, 2, 3};
  fan.mode = 6;
  absl::StatusOr<Scene> scene = LoadScene(fan.Write(dir));
  ASSERT_TRUE(scene.ok());
  // glTF fan triangle i is (p_{i+1}, p_{i+2}, p_0).
  EXPECT_EQ(std::vector<uint32_t>(scene->indices.begin(), scene->indices.end()),
            (std::vector<uint32_t>{1, 2, 0, 2, 3, 0}));
}

TEST(GltfTest, NodeTransformsMatrixAndTrsAndTheDefaultScene) {
  TempDir dir;
  MiniGltf g;
  g.positions = kFourVertices;
  g.indices = {0, 1, 2};
  g.node = {{"translation", {10, 0, 0}}, {"scale", {2, 2, 2}},
            {"rotation", {0, 0, 0.70710678, 0.70710678}}};  // 90 degrees about z
  Scene s = *LoadScene(g.Write(dir));
  // (1, 0, 0) -> scale 2 -> rotate to (0, 2, 0) -> translate (10, 2, 0).
  EXPECT_NEAR(s.positions[1].x, 10, 1e-5);
  EXPECT_NEAR(s.positions[1].y, 2, 1e-5);
  g.node = {{"matrix", {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 6, 7, 1}}};
  s = *LoadScene(g.Write(dir));
  EXPECT_EQ(s.positions[0].x, 5);
  EXPECT_EQ(s.positions[0].z, 7);
  // Scene 1 is the default; it holds node 1 (translated), scene 0 holds node 0.
  g.node = json::object();
  g.extra_root = {{"scene", 1},
                  {"scenes", json::array({{{"nodes", {0}}}, {{"nodes", {1}}}})},
                  {"nodes", json::array({{{"mesh", 0}}, {{"mesh", 0}, {"translation", {0, 100, 0}}}})}};
  s = *LoadScene(g.Write(dir));
  EXPECT_EQ(s.ComputeBounds().min.y, 100);
}

TEST(GltfTest, BlendIsAlphaTestedAtTheDocumentedCutoff) {
  TempDir dir;
  MiniGltf g;
  g.positions = kFourVertices;
  g.indices = {0, 1, 2};
  // Constant alpha 0.4 under BLEND: below kDefaultAlphaCutoff, so the surface is invisible.
  g.extra_root = {{"materials", json::array({{{"alphaMode", "BLEND"},
                                              {"pbrMetallicRoughness", {{"baseColorFactor", {1, 1, 1, 0.4}}}}}})}};
  std::string path = g.Write(dir);
  json doc = json::parse(srdh::testing::ReadText(path));
  doc["meshes"][0]["primitives"][0]["material"] = 0;
  doc["meshes"][0]["primitives"].push_back({{"attributes", {{"POSITION", 0}}}, {"indices", 1}});  // opaque copy
  WriteText(path, doc.dump());
  absl::StatusOr<Scene> s = LoadScene(path);
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_EQ(s->TriangleCount(), 1u);  // only the opaque copy
  EXPECT_THAT(s->warnings.front(), HasSubstr("fully transparent"));
}

// --- broken files ------------------------------------------------------------------------

void ExpectError(const absl::StatusOr<Scene>& s, const std::string& file, const std::string& fault) {
  ASSERT_FALSE(s.ok()) << file << " loaded but should not";
  EXPECT_THAT(std::string(s.status().message()), HasSubstr(file));
  EXPECT_THAT(std::string(s.status().message()), HasSubstr(fault));
}

TEST(BrokenFilesTest, GltfFaultsNameTheFileAndTheFault) {
  TempDir dir;
  MiniGltf g;
  g.positions = kFourVertices;
  g.indices = {0, 1, 2};
  std::string good = g.Write(dir);
  ASSERT_TRUE(LoadScene(good).ok());

  std::string text = srdh::testing::ReadText(good);
  WriteText(dir / "truncated.gltf", text.substr(0, text.size() / 2));
  ExpectError(LoadScene(dir / "truncated.gltf"), "truncated.gltf", "");

  g.indices = {0, 1, 7};
  ExpectError(LoadScene(g.Write(dir, "range.gltf")), "range.gltf", "out of range");

  g.indices = {0, 1, 2};
  g.positions[4] = std::numeric_limits<float>::quiet_NaN();
  ExpectError(LoadScene(g.Write(dir, "nan.gltf")), "nan.gltf", "NaN");
  g.positions[4] = std::numeric_limits<float>::infinity();
  ExpectError(LoadScene(g.Write(dir, "inf.gltf")), "inf.gltf", "infinite");

  g.positions = kFourVertices;
  g.extra_root = {{"nodes", json::array({{{"mesh", 0}, {"children", {1}}}, {{"children", {0}}}})}};
  ExpectError(LoadScene(g.Write(dir, "cycle.gltf")), "cycle.gltf", "cycle");

  g.extra_root = {{"meshes", json::array({{{"primitives", json::array({{{"attributes", {{"POSITION", 0}}}, {"mode", 1}}})}}})}};
  ExpectError(LoadScene(g.Write(dir, "lines.gltf")), "lines.gltf", "no triangles");

  g.extra_root = json();
  std::string path = g.Write(dir, "nobin.gltf");
  std::filesystem::remove(dir / "m.bin");
  ExpectError(LoadScene(path), "nobin.gltf", "m.bin");

  g.Write(dir, "short.gltf");
  std::filesystem::resize_file(dir / "m.bin", 20);
  ExpectError(LoadScene(dir / "short.gltf"), "short.gltf", "");

  WriteText(dir / "x.glb", "glTF\x02\x00\x00\x00\xff\xff\x00\x00");
  ExpectError(LoadScene(dir / "x.glb"), "x.glb", "");

  WriteText(dir / "scene.fbx", "whatever");
  ExpectError(LoadScene(dir / "scene.fbx"), "scene.fbx", "unknown scene extension");
}

TEST(BrokenFilesTest, ObjFaultsNameTheFileAndTheFault) {
  TempDir dir;
  WriteText(dir / "ok.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 4 3\n");
  absl::StatusOr<Scene> ok = LoadScene(dir / "ok.obj");
  ASSERT_TRUE(ok.ok()) << ok.status();
  EXPECT_EQ(ok->TriangleCount(), 2u);  // the quad is triangulated

  WriteText(dir / "range.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
  ExpectError(LoadScene(dir / "range.obj"), "range.obj", "out of bounds");
  WriteText(dir / "nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n");
  ExpectError(LoadScene(dir / "nan.obj"), "nan.obj", "NaN");
  WriteText(dir / "empty.obj", "# nothing\nv 0 0 0\n");
  ExpectError(LoadScene(dir / "empty.obj"), "empty.obj", "no triangles");
  ExpectError(LoadScene(dir / "absent.obj"), "absent.obj", "no such file");
}

TEST(BrokenFilesTest, ObjMissingAlphaMapIsAWarning) {
  TempDir dir;
  WriteText(dir / "m.mtl", "newmtl leaf\nmap_d missing.png\n");
  WriteText(dir / "a.obj", "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl leaf\nf 1/1 2/2 3/3\n");
  absl::StatusOr<Scene> s = LoadScene(dir / "a.obj");
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_FALSE(s->HasAlpha());
  ASSERT_FALSE(s->warnings.empty());
  EXPECT_THAT(s->warnings.back(), HasSubstr("missing.png"));
}

TEST(BrokenFilesTest, DirectoriesNeedExactlyOneSceneFile) {
  TempDir dir;
  ExpectError(LoadScene(dir.path().string()), dir.path().string(), "no .gltf, .glb or .obj");
  WriteText(dir / "a.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
  EXPECT_TRUE(LoadScene(dir.path().string()).ok());
  WriteText(dir / "b.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
  ExpectError(LoadScene(dir.path().string()), dir.path().string(), "several scene files");
}

}  // namespace
}  // namespace srdh
