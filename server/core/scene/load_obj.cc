// Wavefront OBJ loader (tinyobjloader).
#include <tiny_obj_loader.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <sstream>
#include <array>
#include <map>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "core/scene/alpha_texture.h"
#include "core/scene/loaders.h"

namespace srdh {
namespace {

/// A peak estimate of tinyobjloader's working memory per byte of OBJ text (an "f 1 2 3"
/// line of 8 bytes becomes three 12-byte index records plus the shape's face tables).
constexpr uint64_t kObjPeakFactor = 8;

/// mtllib through the file source: a material library outside the source is refused (an
/// upload) or missing (local files), never opened.
class SourceMaterialReader final : public tinyobj::MaterialReader {
 public:
  SourceMaterialReader(const FileSource& files, std::string obj, uint64_t max_bytes)
      : files_(files), obj_(std::move(obj)), max_bytes_(max_bytes) {}
  bool operator()(const std::string& mat_id, std::vector<tinyobj::material_t>* materials,
                  std::map<std::string, int>* mat_map, std::string* warn, std::string* err) override {
    absl::StatusOr<std::string> name = files_.Resolve(obj_, mat_id);
    absl::StatusOr<std::string> text = name.ok() ? files_.Read(*name, max_bytes_) : absl::StatusOr<std::string>(name.status());
    if (!text.ok()) {
      if (refused.ok()) refused = text.status();
      if (warn) *warn += absl::StrCat("material library: ", text.status().message(), "\n");
      return false;
    }
    std::istringstream in(*text);
    tinyobj::LoadMtl(mat_map, materials, &in, warn, err);
    return true;
  }
  absl::Status refused;

 private:
  const FileSource& files_;
  std::string obj_;
  uint64_t max_bytes_;
};

/// Shading only (LoadLimits::shading): the map_Kd textures of the materials; index -1 where
/// none, or, with a warning, where one cannot be read. Empty when no material has one.
std::vector<int> LoadColourMaps(const std::vector<tinyobj::material_t>& materials, const FileSource& files,
                                const std::string& obj, const LoadLimits& limits, Scene& scene) {
  std::vector<int> colour_of_material(materials.size(), -1);
  std::map<std::string, int> loaded;
  for (size_t m = 0; m < materials.size(); ++m) {
    const std::string& ref = materials[m].diffuse_texname;
    if (ref.empty()) continue;
    auto it = loaded.find(ref);
    if (it == loaded.end()) {
      uint64_t used = scene.MemoryBytes();
      uint64_t room = limits.max_load_bytes > used ? limits.max_load_bytes - used : 0;
      absl::StatusOr<std::string> name = files.Resolve(obj, ref);
      absl::StatusOr<std::string> bytes = name.ok() ? files.Read(*name, room) : absl::StatusOr<std::string>(name.status());
      absl::StatusOr<ColourTexture> tex = bytes.ok() ? DecodeColourTexture(*name, reinterpret_cast<const uint8_t*>(bytes->data()),
                                                                           bytes->size(), limits.max_texture_texels, room)
                                                     : absl::StatusOr<ColourTexture>(bytes.status());
      int index = -1;
      if (tex.ok()) {
        index = static_cast<int>(scene.colour_textures.size());
        scene.colour_textures.push_back(std::move(*tex));
      } else {
        scene.Warn(absl::StrCat("material '", materials[m].name, "': map_Kd ", tex.status().message(),
                                              "; shaded with Kd only"));
      }
      it = loaded.emplace(ref, index).first;
    }
    colour_of_material[m] = it->second;
  }
  if (scene.colour_textures.empty()) colour_of_material.clear();
  return colour_of_material;
}

/// Loads the map_d masks of the materials that have one; index -1 where none or missing.
absl::StatusOr<std::vector<int>> LoadAlphaMaps(const std::vector<tinyobj::material_t>& materials, const FileSource& files,
                                               const std::string& obj, const LoadLimits& limits, Scene& scene) {
  std::vector<int> texture_of_material(materials.size(), -1);
  std::map<std::string, int> loaded;
  for (size_t m = 0; m < materials.size(); ++m) {
    const std::string& ref = materials[m].alpha_texname;
    if (ref.empty()) continue;
    auto it = loaded.find(ref);
    if (it == loaded.end()) {
      int index = -1;
      uint64_t used = scene.MemoryBytes();
      uint64_t room = limits.max_load_bytes > used ? limits.max_load_bytes - used : 0;
      absl::StatusOr<std::string> name = files.Resolve(obj, ref);
      absl::StatusOr<std::string> bytes = name.ok() ? files.Read(*name, room) : absl::StatusOr<std::string>(name.status());
      absl::StatusOr<AlphaTexture> tex = bytes.ok() ? DecodeAlphaTexture(*name, reinterpret_cast<const uint8_t*>(bytes->data()),
                                                                         bytes->size(), limits.max_texture_texels, room)
                                                    : absl::StatusOr<AlphaTexture>(bytes.status());
      if (tex.ok()) {
        index = static_cast<int>(scene.alpha_textures.size());
        scene.alpha_textures.push_back(std::move(*tex));
      } else if (files.Strict() || tex.status().code() == absl::StatusCode::kResourceExhausted) {
        absl::StatusCode code = tex.status().code() == absl::StatusCode::kResourceExhausted ? absl::StatusCode::kResourceExhausted
                                                                                            : absl::StatusCode::kInvalidArgument;
        return absl::Status(code, absl::StrCat("material '", materials[m].name.substr(0, 100), "': map_d ", tex.status().message()));
      } else {
        scene.Warn(absl::StrCat("material '", materials[m].name, "': map_d ",
                                              tex.status().message(), "; treated as opaque"));
      }
      it = loaded.emplace(ref, index).first;
    }
    texture_of_material[m] = it->second;
  }
  return texture_of_material;
}

/// tinyobjloader reads "nan" and "inf" as 0, so a NaN vertex would pass unseen, and it casts
/// face indices to int, so 99999999999999999999 wraps (UBSan). This scan finds the first
/// vertex coordinate that is not finite and the first face index that does not fit.
absl::Status CheckLines(const std::string& path, const std::string& text) {
  size_t line_number = 0, pos = 0;
  while (pos < text.size()) {
    size_t eol = text.find('\n', pos);
    if (eol == std::string::npos) eol = text.size();
    std::string line = text.substr(pos, eol - pos);
    pos = eol + 1;
    ++line_number;
    size_t p = line.find_first_not_of(" \t");
    if (p == std::string::npos) continue;
    if (line.compare(p, 2, "v ") == 0) {
      const char* s = line.c_str() + p + 2;
      for (int k = 0; k < 3; ++k) {
        char* end = nullptr;
        float x = std::strtof(s, &end);
        if (end == s) break;
        if (!std::isfinite(x))
          return absl::InvalidArgumentError(absl::StrCat(path, ": line ", line_number, ": vertex coordinate is NaN or infinite"));
        s = end;
      }
    } else if (line.compare(p, 2, "f ") == 0 || line.compare(p, 2, "l ") == 0 || line.compare(p, 2, "p ") == 0) {
      uint64_t value = 0;
      int digits = 0;
      for (size_t i = p + 2; i <= line.size(); ++i) {
        char c = i < line.size() ? line[i] : ' ';
        if (c >= '0' && c <= '9') {
          if (++digits > 10 || (value = value * 10 + (c - '0')) > 2147483647u)
            return absl::InvalidArgumentError(absl::StrCat(path, ": line ", line_number, ": index ",
                                                           line.substr(i + 1 - digits, 24), " does not fit a 32-bit index"));
        } else {
          value = 0, digits = 0;
        }
      }
    }
  }
  return absl::OkStatus();
}

/// What tinyobjloader read from an OBJ file (triangulated) and the warnings it gave.
struct ObjData {
  tinyobj::attrib_t attrib;
  std::vector<tinyobj::shape_t> shapes;
  std::vector<tinyobj::material_t> materials;
  std::string warn;
};

/// Reads and parses the OBJ file within the load budget, after CheckLines' scan; a material
/// library outside an upload is refused, one merely not sent leaves default materials.
absl::StatusOr<ObjData> ParseObj(const FileSource& files, const std::string& path, const LoadLimits& limits) {
  absl::StatusOr<std::string> text = files.Read(path, limits.max_load_bytes);
  if (!text.ok()) return text.status();
  if (uint64_t need = text->size() * kObjPeakFactor; need > limits.max_load_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(path, ": parsing ", text->size(), " bytes of OBJ needs about ", need,
                                                     " bytes of memory; the load budget left by --memory-budget-mib is ",
                                                     limits.max_load_bytes));
  if (absl::Status s = CheckLines(path, *text); !s.ok()) return s;
  ObjData obj;
  std::string err;
  SourceMaterialReader mtl(files, path, limits.max_load_bytes / kObjPeakFactor);
  bool ok;
  {
    std::istringstream in(*text);
    text->clear();
    ok = tinyobj::LoadObj(&obj.attrib, &obj.shapes, &obj.materials, &obj.warn, &err, &in, &mtl, /*triangulate=*/true,
                          /*default_vcols_fallback=*/false);
  }
  if (!mtl.refused.ok() && files.Strict() && mtl.refused.code() != absl::StatusCode::kNotFound)
    return mtl.refused;  // a library outside the upload; one merely not sent leaves default materials
  if (!ok) {
    while (!err.empty() && (err.back() == '\n' || err.back() == ' ')) err.pop_back();
    if (err.size() > 500) err = err.substr(0, 500) + "...";
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", err.empty() ? "cannot parse OBJ" : err));
  }
  return obj;
}

/// tinyobjloader's warnings become the scene's, but one about a face that names a missing
/// vertex: for us that is a broken file, not a detail (an error).
absl::Status TakeWarnings(const std::string& path, const std::string& warn, Scene& scene) {
  for (absl::string_view line : absl::StrSplit(warn, '\n', absl::SkipWhitespace())) {
    if (absl::StrContains(line, "out of bounds") || absl::StrContains(line, "invalid vertex index"))
      return absl::InvalidArgumentError(absl::StrCat(path, ": ", line));
    scene.Warn(std::string(line));
  }
  return absl::OkStatus();
}

/// The scene textures of the materials, by material index (-1: none): map_Kd's (empty
/// without LoadLimits::shading or when no material has one) and map_d's.
struct ObjMaps {
  std::vector<int> colour_of_material;
  std::vector<int> texture_of_material;
};

/// Shading only: a face's map_Kd texture and coordinates (kOpaque where it has none, or a
/// corner lacks texture coordinates); `idx` is its three corners.
void AddFaceShading(const ObjData& obj, const tinyobj::index_t* idx, int mat, const ObjMaps& maps, Scene& scene) {
  size_t texcoord_count = obj.attrib.texcoords.size() / 2;
  int colour = mat >= 0 && mat < static_cast<int>(maps.colour_of_material.size()) ? maps.colour_of_material[mat] : -1;
  std::array<float, 6> uv{};
  for (int c = 0; colour >= 0 && c < 3; ++c) {
    int ti = idx[c].texcoord_index;
    if (ti < 0 || static_cast<size_t>(ti) >= texcoord_count) { colour = -1; break; }
    uv[2 * c] = obj.attrib.texcoords[2 * ti];
    uv[2 * c + 1] = 1.0f - obj.attrib.texcoords[2 * ti + 1];
  }
  scene.colour_texture.push_back(colour >= 0 ? static_cast<uint32_t>(colour) : Scene::kOpaque);
  scene.colour_uv.push_back(uv);
}

/// A face's alpha slot: its alpha-tested triangle when its material has a map_d and every
/// corner texture coordinates, else opaque. The first such face gives every earlier one an
/// opaque slot; before it, faces have no slot.
void AddFaceAlpha(const ObjData& obj, const tinyobj::index_t* idx, int mat, const ObjMaps& maps, Scene& scene) {
  size_t texcoord_count = obj.attrib.texcoords.size() / 2;
  int tex = mat >= 0 && mat < static_cast<int>(maps.texture_of_material.size()) ? maps.texture_of_material[mat] : -1;
  bool has_uv = true;
  AlphaTriangle at{};
  for (int c = 0; tex >= 0 && c < 3; ++c) {
    int ti = idx[c].texcoord_index;
    if (ti < 0 || static_cast<size_t>(ti) >= texcoord_count) { has_uv = false; break; }
    at.uv[c][0] = obj.attrib.texcoords[2 * ti];
    at.uv[c][1] = 1.0f - obj.attrib.texcoords[2 * ti + 1];  // OBJ's v points up; ours down
  }
  if (tex >= 0 && has_uv) {
    if (scene.alpha_slot.empty()) scene.alpha_slot.assign(scene.TriangleCount() - 1, Scene::kOpaque);
    at.texture = static_cast<uint32_t>(tex);
    at.cutoff = kDefaultAlphaCutoff;
    at.alpha_scale = 1.0f;
    scene.alpha_slot.push_back(static_cast<uint32_t>(scene.alpha_triangles.size()));
    scene.alpha_triangles.push_back(at);
  } else if (!scene.alpha_slot.empty()) {
    scene.alpha_slot.push_back(Scene::kOpaque);
  }
}

/// Face f of a shape: its three vertex indices (each checked against the vertices), its
/// base colour (the material's Kd, else white), its shading and its alpha slot.
absl::Status AddFace(const ObjData& obj, const tinyobj::shape_t& shape, size_t f, const ObjMaps& maps,
                     const std::string& path, Scene& scene) {
  size_t vertex_count = obj.attrib.vertices.size() / 3;
  const auto& idx = shape.mesh.indices;
  if (shape.mesh.num_face_vertices[f] != 3)
    return absl::InvalidArgumentError(absl::StrCat(path, ": shape '", shape.name, "' face ", f,
                                                   " was not triangulated"));
  for (int c = 0; c < 3; ++c) {
    int vi = idx[3 * f + c].vertex_index;
    if (vi < 0 || static_cast<size_t>(vi) >= vertex_count)
      return absl::InvalidArgumentError(absl::StrCat(path, ": shape '", shape.name, "' face ", f,
                                                     " names vertex ", vi + 1, " but there are ",
                                                     vertex_count));
    scene.indices.push_back(static_cast<uint32_t>(vi));
  }
  int mat = f < shape.mesh.material_ids.size() ? shape.mesh.material_ids[f] : -1;
  if (mat >= 0 && mat < static_cast<int>(obj.materials.size()))
    scene.base_colour.push_back({obj.materials[mat].diffuse[0], obj.materials[mat].diffuse[1], obj.materials[mat].diffuse[2]});
  else
    scene.base_colour.push_back({1, 1, 1});
  if (!maps.colour_of_material.empty()) AddFaceShading(obj, &idx[3 * f], mat, maps, scene);
  AddFaceAlpha(obj, &idx[3 * f], mat, maps, scene);
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<Scene> LoadObj(const FileSource& files, const std::string& path, const LoadLimits& limits) {
  absl::StatusOr<ObjData> obj = ParseObj(files, path, limits);
  if (!obj.ok()) return obj.status();
  Scene scene;
  scene.source = path;
  if (absl::Status s = TakeWarnings(path, obj->warn, scene); !s.ok()) return s;
  ObjMaps maps;
  maps.colour_of_material = limits.shading ? LoadColourMaps(obj->materials, files, path, limits, scene) : std::vector<int>();
  absl::StatusOr<std::vector<int>> alpha_maps = LoadAlphaMaps(obj->materials, files, path, limits, scene);
  if (!alpha_maps.ok()) return alpha_maps.status();
  maps.texture_of_material = std::move(*alpha_maps);

  const auto& v = obj->attrib.vertices;
  size_t vertex_count = v.size() / 3;
  scene.positions.resize(vertex_count);
  for (size_t i = 0; i < vertex_count; ++i) scene.positions[i] = {v[3 * i], v[3 * i + 1], v[3 * i + 2]};

  uint64_t triangles = 0;
  for (const tinyobj::shape_t& shape : obj->shapes) triangles += shape.mesh.num_face_vertices.size();
  if (triangles > limits.max_triangles)
    return absl::ResourceExhaustedError(absl::StrCat(path, ": ", triangles, " triangles, which exceeds ", limits.triangle_limit_flag, " ", limits.max_triangles));
  for (const tinyobj::shape_t& shape : obj->shapes)
    for (size_t f = 0; f < shape.mesh.num_face_vertices.size(); ++f)
      if (absl::Status s = AddFace(*obj, shape, f, maps, path, scene); !s.ok()) return s;
  if (scene.indices.empty()) return absl::InvalidArgumentError(absl::StrCat(path, ": no triangles"));
  return scene;
}

}  // namespace srdh
