// srdh-scenegen: writes the project's own small glTF scenes, each with a view.json.
//
//   room/             a closed room lit through one window (much occlusion)
//   courtyard/        an open courtyard under sun and sky (little occlusion)
//   foliage/          alpha-masked leaf cards over a ground plane
//   room-tiny/        the room scaled by 1e-4 (node scale)
//   room-huge/        the room scaled by 1e4
//   room-far/         the room moved to 1e7 from the origin on every axis (node translation)
//
// The room is built on an integer grid so that the far copy is exactly representable in
// float32 (the spacing of floats at 1e7 is 1.0). Output is deterministic.
#include <OpenImageIO/imageio.h>

#include <CLI/CLI.hpp>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using V3 = std::array<float, 3>;

/// Triangles of one glTF primitive, built from boxes and quads.
struct Mesh {
  std::vector<float> positions;  // xyz
  std::vector<float> uvs;        // uv, only for alpha-masked meshes
  std::vector<uint32_t> indices;

  uint32_t Vertex(V3 p, float u = 0, float v = 0) {
    positions.insert(positions.end(), p.begin(), p.end());
    uvs.push_back(u);
    uvs.push_back(v);
    return static_cast<uint32_t>(positions.size() / 3 - 1);
  }
  void Quad(V3 a, V3 b, V3 c, V3 d) {  // a b c d in order around the quad
    uint32_t i0 = Vertex(a, 0, 1), i1 = Vertex(b, 1, 1), i2 = Vertex(c, 1, 0), i3 = Vertex(d, 0, 0);
    indices.insert(indices.end(), {i0, i1, i2, i0, i2, i3});
  }
  void Box(V3 lo, V3 hi) {
    V3 p[8];
    for (int i = 0; i < 8; ++i) p[i] = {i & 1 ? hi[0] : lo[0], i & 2 ? hi[1] : lo[1], i & 4 ? hi[2] : lo[2]};
    Quad(p[0], p[2], p[3], p[1]);  // z = lo
    Quad(p[4], p[5], p[7], p[6]);  // z = hi
    Quad(p[0], p[4], p[6], p[2]);  // x = lo
    Quad(p[1], p[3], p[7], p[5]);  // x = hi
    Quad(p[0], p[1], p[5], p[4]);  // y = lo
    Quad(p[2], p[6], p[7], p[3]);  // y = hi
  }
};

/// Accumulates one .bin buffer and the glTF JSON that describes it.
class GltfWriter {
 public:
  int AddPrimitive(const Mesh& m, int material, bool with_uv, int index_type) {
    json prim;
    prim["attributes"]["POSITION"] = AddAccessor(m.positions.data(), m.positions.size() * 4,
                                                 m.positions.size() / 3, 5126, "VEC3", Bounds(m), 34962);
    if (with_uv)
      prim["attributes"]["TEXCOORD_0"] =
          AddAccessor(m.uvs.data(), m.uvs.size() * 4, m.uvs.size() / 2, 5126, "VEC2", json(), 34962);
    std::vector<uint8_t> idx;
    int size = index_type == 5121 ? 1 : index_type == 5123 ? 2 : 4;
    for (uint32_t i : m.indices)
      for (int b = 0; b < size; ++b) idx.push_back(static_cast<uint8_t>(i >> (8 * b)));
    prim["indices"] = AddAccessor(idx.data(), idx.size(), m.indices.size(), index_type, "SCALAR", json(), 34963);
    prim["mode"] = 4;
    if (material >= 0) prim["material"] = material;
    primitives_.push_back(prim);
    return static_cast<int>(primitives_.size() - 1);
  }

  void Write(const fs::path& dir, const json& node, const json& materials, const json& images) {
    json doc;
    doc["asset"] = {{"version", "2.0"}, {"generator", "srdh-scenegen"}};
    doc["scene"] = 0;
    doc["scenes"] = json::array({{{"nodes", {0}}}});
    json root = node;
    root["children"] = {1};
    doc["nodes"] = json::array({root, {{"mesh", 0}, {"name", "geometry"}}});
    doc["meshes"] = json::array({{{"primitives", primitives_}}});
    doc["buffers"] = json::array({{{"uri", "scene.bin"}, {"byteLength", bin_.size()}}});
    doc["bufferViews"] = views_;
    doc["accessors"] = accessors_;
    if (!materials.empty()) doc["materials"] = materials;
    if (!images.empty()) {
      doc["images"] = images;
      doc["textures"] = json::array({{{"source", 0}, {"sampler", 0}}});
      doc["samplers"] = json::array({{{"magFilter", 9728}, {"minFilter", 9728}}});
    }
    std::ofstream(dir / "scene.gltf") << doc.dump(1) << "\n";
    std::ofstream(dir / "scene.bin", std::ios::binary).write(reinterpret_cast<const char*>(bin_.data()), bin_.size());
  }

 private:
  static json Bounds(const Mesh& m) {
    V3 lo{1e30f, 1e30f, 1e30f}, hi{-1e30f, -1e30f, -1e30f};
    for (size_t i = 0; i < m.positions.size(); ++i) {
      lo[i % 3] = std::min(lo[i % 3], m.positions[i]);
      hi[i % 3] = std::max(hi[i % 3], m.positions[i]);
    }
    return {{"min", lo}, {"max", hi}};
  }
  int AddAccessor(const void* data, size_t bytes, size_t count, int ctype, const char* type,
                  const json& minmax, int target) {
    while (bin_.size() % 4) bin_.push_back(0);
    views_.push_back({{"buffer", 0}, {"byteOffset", bin_.size()}, {"byteLength", bytes}, {"target", target}});
    const auto* p = static_cast<const uint8_t*>(data);
    bin_.insert(bin_.end(), p, p + bytes);
    json acc = {{"bufferView", views_.size() - 1}, {"componentType", ctype}, {"count", count}, {"type", type}};
    if (!minmax.is_null()) acc.update(minmax);
    accessors_.push_back(acc);
    return static_cast<int>(accessors_.size() - 1);
  }
  std::vector<uint8_t> bin_;
  json views_ = json::array(), accessors_ = json::array(), primitives_ = json::array();
};

/// A deterministic generator (no dependence on the standard library's distributions).
struct Lcg {
  uint64_t s;
  float Next() {
    s = s * 6364136223846793005ull + 1442695040888963407ull;
    return static_cast<float>(s >> 40) * 0x1p-24f;
  }
};

void WriteView(const fs::path& dir, const json& camera, const json& lights, const std::string& notes) {
  json v = {{"camera", camera}, {"lights", lights}, {"notes", notes}};
  std::ofstream(dir / "view.json") << v.dump(2) << "\n";
}

json Camera(V3 eye, V3 target, float vfov) {
  return {{"eye", eye}, {"target", target}, {"up", {0, 1, 0}}, {"vfov_deg", vfov}, {"width", 1024}, {"height", 1024}};
}

/// Interior 16 x 8 x 12, walls one unit thick, a 6 x 5 window in the +x wall.
Mesh RoomMesh() {
  Mesh m;
  m.Box({-1, -1, -1}, {17, 0, 13});   // floor
  m.Box({-1, 8, -1}, {17, 9, 13});    // ceiling
  m.Box({-1, 0, -1}, {0, 8, 13});     // -x wall
  m.Box({0, 0, -1}, {16, 8, 0});      // -z wall
  m.Box({0, 0, 12}, {16, 8, 13});     // +z wall
  m.Box({16, 0, -1}, {17, 2, 13});    // +x wall below the window
  m.Box({16, 7, -1}, {17, 8, 13});    // above
  m.Box({16, 2, -1}, {17, 7, 3});     // beside
  m.Box({16, 2, 9}, {17, 7, 13});
  m.Box({5, 3, 4}, {10, 4, 8});       // table top and legs
  for (float x : {5.f, 9.f})
    for (float z : {4.f, 7.f}) m.Box({x, 0, z}, {x + 1, 3, z + 1});
  m.Box({1, 0, 9}, {4, 6, 12});       // cabinet
  m.Box({10, 0, 1}, {15, 2, 5});      // bed
  m.Box({12, 2, 8}, {13, 7, 9});      // a post that casts a shadow from the window
  return m;
}

struct Placement {
  const char* name;
  float scale;
  float offset;
  const char* note;
};

void WriteRoom(const fs::path& out, const Placement& p) {
  fs::path dir = out / p.name;
  fs::create_directories(dir);
  GltfWriter w;
  w.AddPrimitive(RoomMesh(), -1, false, 5123);
  json node = {{"name", "room"}};
  if (p.scale != 1) node["scale"] = {p.scale, p.scale, p.scale};
  if (p.offset != 0) node["translation"] = {p.offset, p.offset, p.offset};
  w.Write(dir, node, json(), json());
  auto at = [&](V3 v) { return V3{v[0] * p.scale + p.offset, v[1] * p.scale + p.offset, v[2] * p.scale + p.offset}; };
  auto len = [&](V3 v) { return V3{v[0] * p.scale, v[1] * p.scale, v[2] * p.scale}; };
  json lights = json::array({
      {{"type", "quad"}, {"corner", at({24, 6, 2})}, {"edge1", len({0, 0, 8})}, {"edge2", len({0, 6, 0})}},
      {{"type", "directional"}, {"direction", {0.8, 0.5, 0.2}}, {"angle_deg", 0.5}},
  });
  WriteView(dir, Camera(at({2, 7, 11}), at({12, 2, 4}), 70), lights,
            std::string("closed room lit only through a window in the +x wall; ") + p.note);
}

void WriteCourtyard(const fs::path& out) {
  fs::path dir = out / "courtyard";
  fs::create_directories(dir);
  Mesh m;
  m.Box({-40, -1, -40}, {40, 0, 40});  // ground
  for (int i = 0; i < 12; ++i) {        // a ring of pillars
    float a = i * 6.2831853f / 12;
    float x = std::round(18 * std::cos(a)), z = std::round(18 * std::sin(a));
    m.Box({x - 1, 0, z - 1}, {x + 1, 10, z + 1});
  }
  m.Box({-20, 0, -26}, {20, 3, -24});   // a low wall
  m.Box({-6, 0, -6}, {6, 1, 6});        // a fountain basin
  m.Box({-1, 1, -1}, {1, 4, 1});
  GltfWriter w;
  w.AddPrimitive(m, -1, false, 5125);
  w.Write(dir, {{"name", "courtyard"}, {"rotation", {0, 0.0871557, 0, 0.9961947}}}, json(), json());
  json lights = json::array({
      {{"type", "directional"}, {"direction", {0.3, 0.9, 0.3}}, {"angle_deg", 0.27}},
      {{"type", "environment"}},
  });
  WriteView(dir, Camera({30, 25, 45}, {0, 0, 0}, 50), lights,
            "open courtyard under sun and sky; node rotation of 10 degrees about y (TRS); little occlusion");
}

void WriteLeafMask(const fs::path& file) {
  const int n = 64;
  std::vector<uint8_t> rgba(n * n * 4);
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) {
      float u = (x + 0.5f) / n - 0.5f, v = (y + 0.5f) / n - 0.5f;
      bool leaf = u * u / 0.2f + v * v / 0.06f < 1.0f && std::fabs(u) > 0.02f;  // an ellipse split by a vein gap
      uint8_t* p = &rgba[(y * n + x) * 4];
      p[0] = 40; p[1] = 140; p[2] = 40; p[3] = leaf ? 255 : 0;
    }
  auto out = OIIO::ImageOutput::create(file.string());
  OIIO::ImageSpec spec(n, n, 4, OIIO::TypeDesc::UINT8);
  out->open(file.string(), spec);
  out->write_image(OIIO::TypeDesc::UINT8, rgba.data());
  out->close();
}

void WriteFoliage(const fs::path& out) {
  fs::path dir = out / "foliage";
  fs::create_directories(dir / "textures");
  WriteLeafMask(dir / "textures" / "leaf.png");
  Mesh ground;
  ground.Box({-10, -1, -10}, {10, 0, 10});
  ground.Box({-0.5f, 0, -0.5f}, {0.5f, 5, 0.5f});  // trunk
  Mesh leaves;
  Lcg rng{7};
  for (int i = 0; i < 400; ++i) {
    V3 c{(rng.Next() - 0.5f) * 7, 4 + rng.Next() * 4, (rng.Next() - 0.5f) * 7};
    float a = rng.Next() * 6.2831853f, tilt = (rng.Next() - 0.5f) * 1.5f, s = 0.6f + rng.Next() * 0.6f;
    V3 e1{std::cos(a) * s, 0, std::sin(a) * s};
    V3 e2{-std::sin(a) * s * std::cos(tilt), s * std::sin(tilt) + 0.3f, std::cos(a) * s * std::cos(tilt)};
    auto pt = [&](float x, float y) { return V3{c[0] + x * e1[0] + y * e2[0], c[1] + x * e1[1] + y * e2[1], c[2] + x * e1[2] + y * e2[2]}; };
    leaves.Quad(pt(-1, -1), pt(1, -1), pt(1, 1), pt(-1, 1));
  }
  GltfWriter w;
  w.AddPrimitive(ground, 0, false, 5123);
  w.AddPrimitive(leaves, 1, true, 5123);
  json materials = json::array({
      {{"name", "ground"}},
      {{"name", "leaves"}, {"alphaMode", "MASK"}, {"alphaCutoff", 0.5}, {"doubleSided", true},
       {"pbrMetallicRoughness", {{"baseColorTexture", {{"index", 0}}}}}},
  });
  json images = json::array({{{"uri", "textures/leaf.png"}}});
  w.Write(dir, {{"name", "foliage"}}, materials, images);
  json lights = json::array({
      {{"type", "point"}, {"position", {3, 14, 4}}},
      {{"type", "directional"}, {"direction", {-0.4, 0.85, 0.3}}, {"angle_deg", 0.27}},
  });
  WriteView(dir, Camera({0, 1.5, 14}, {0, 5, 0}, 55), lights,
            "400 alpha-masked leaf cards (MASK, cutoff 0.5, leaf.png alpha) over a trunk and ground; "
            "shadow rays pass through the transparent texels");
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"srdh-scenegen: writes the project's bundled glTF scenes (room, courtyard, foliage,\n"
               "room-tiny, room-huge, room-far), each with a view.json, into OUT/<name>/."};
  std::string out = "scenes-out";
  app.add_option("--out", out, "output directory")->required();
  CLI11_PARSE(app, argc, argv);
  fs::create_directories(out);
  WriteRoom(out, {"room", 1, 0, "base scale"});
  WriteRoom(out, {"room-tiny", 1e-4f, 0, "scaled by 1e-4"});
  WriteRoom(out, {"room-huge", 1e4f, 0, "scaled by 1e4"});
  WriteRoom(out, {"room-far", 1, 1e7f, "moved by 1e7 on every axis; the integer grid is exact in float32"});
  WriteCourtyard(out);
  WriteFoliage(out);
  std::printf("wrote 6 scenes into %s\n", out.c_str());
  return 0;
}
