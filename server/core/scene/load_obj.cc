// Wavefront OBJ loader (tinyobjloader).
#include <tiny_obj_loader.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <map>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "core/scene/alpha_texture.h"
#include "core/scene/loaders.h"

namespace srdh {
namespace {

/// Loads the map_d masks of the materials that have one; index -1 where none or missing.
std::vector<int> LoadAlphaMaps(const std::vector<tinyobj::material_t>& materials,
                               const std::filesystem::path& dir, Scene& scene) {
  std::vector<int> texture_of_material(materials.size(), -1);
  std::map<std::string, int> loaded;
  for (size_t m = 0; m < materials.size(); ++m) {
    const std::string& name = materials[m].alpha_texname;
    if (name.empty()) continue;
    auto it = loaded.find(name);
    if (it == loaded.end()) {
      std::string full = (dir / name).string();
      int index = -1;
      if (auto tex = LoadAlphaTexture(full); tex.ok()) {
        index = static_cast<int>(scene.alpha_textures.size());
        scene.alpha_textures.push_back(std::move(*tex));
      } else {
        scene.warnings.push_back(absl::StrCat("material '", materials[m].name, "': map_d ",
                                              tex.status().message(), "; treated as opaque"));
      }
      it = loaded.emplace(name, index).first;
    }
    texture_of_material[m] = it->second;
  }
  return texture_of_material;
}

/// tinyobjloader reads "nan" and "inf" as 0, so a NaN vertex would pass unseen; this scan
/// finds the first vertex line with a coordinate that is not finite.
absl::Status CheckVertexLines(const std::string& path) {
  std::ifstream in(path);
  std::string line;
  size_t line_number = 0;
  while (std::getline(in, line)) {
    ++line_number;
    size_t p = line.find_first_not_of(" \t");
    if (p == std::string::npos || line.compare(p, 2, "v ") != 0) continue;
    const char* s = line.c_str() + p + 2;
    for (int k = 0; k < 3; ++k) {
      char* end = nullptr;
      float x = std::strtof(s, &end);
      if (end == s) break;
      if (!std::isfinite(x))
        return absl::InvalidArgumentError(absl::StrCat(path, ": line ", line_number,
                                                       ": vertex coordinate is NaN or infinite"));
      s = end;
    }
  }
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<Scene> LoadObj(const std::string& path) {
  std::filesystem::path dir = std::filesystem::path(path).parent_path();
  tinyobj::ObjReaderConfig config;
  config.triangulate = true;
  config.vertex_color = false;
  config.mtl_search_path = dir.string();
  tinyobj::ObjReader reader;
  bool ok = reader.ParseFromFile(path, config);
  if (!ok) {
    std::string err = reader.Error();
    while (!err.empty() && (err.back() == '\n' || err.back() == ' ')) err.pop_back();
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", err.empty() ? "cannot parse OBJ" : err));
  }
  if (absl::Status s = CheckVertexLines(path); !s.ok()) return s;
  Scene scene;
  scene.source = path;
  for (absl::string_view line : absl::StrSplit(reader.Warning(), '\n', absl::SkipWhitespace())) {
    // tinyobjloader only warns about faces that name missing vertices; for us that is a
    // broken file, not a detail.
    if (absl::StrContains(line, "out of bounds") || absl::StrContains(line, "invalid vertex index"))
      return absl::InvalidArgumentError(absl::StrCat(path, ": ", line));
    if (scene.warnings.size() < 20) scene.warnings.emplace_back(line);
  }
  const tinyobj::attrib_t& attrib = reader.GetAttrib();
  const auto& materials = reader.GetMaterials();
  std::vector<int> texture_of_material = LoadAlphaMaps(materials, dir, scene);

  size_t vertex_count = attrib.vertices.size() / 3;
  scene.positions.resize(vertex_count);
  for (size_t i = 0; i < vertex_count; ++i)
    scene.positions[i] = {attrib.vertices[3 * i], attrib.vertices[3 * i + 1], attrib.vertices[3 * i + 2]};
  size_t texcoord_count = attrib.texcoords.size() / 2;

  for (const tinyobj::shape_t& shape : reader.GetShapes()) {
    const auto& idx = shape.mesh.indices;
    for (size_t f = 0; f < shape.mesh.num_face_vertices.size(); ++f) {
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
      int tex = mat >= 0 && mat < static_cast<int>(texture_of_material.size()) ? texture_of_material[mat] : -1;
      bool has_uv = true;
      AlphaTriangle at{};
      for (int c = 0; tex >= 0 && c < 3; ++c) {
        int ti = idx[3 * f + c].texcoord_index;
        if (ti < 0 || static_cast<size_t>(ti) >= texcoord_count) { has_uv = false; break; }
        at.uv[c][0] = attrib.texcoords[2 * ti];
        at.uv[c][1] = 1.0f - attrib.texcoords[2 * ti + 1];  // OBJ's v points up; ours down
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
  }
  if (scene.indices.empty()) return absl::InvalidArgumentError(absl::StrCat(path, ": no triangles"));
  return scene;
}

}  // namespace srdh
