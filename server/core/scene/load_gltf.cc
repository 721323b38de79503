// glTF 2.0 loader (tinygltf). Only positions and indices are kept, plus texture
// coordinates and the alpha mask of alpha-tested materials.
#include <tiny_gltf.h>

#include <array>
#include <cmath>
#include <filesystem>
#include <map>

#include "absl/strings/str_cat.h"
#include "core/scene/alpha_texture.h"
#include "core/scene/loaders.h"

namespace srdh {
namespace {

using Mat4 = std::array<double, 16>;  // column-major, as glTF stores it

constexpr Mat4 kIdentity = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
constexpr int kMaxNodeDepth = 1024;

Mat4 Multiply(const Mat4& a, const Mat4& b) {
  Mat4 r{};
  for (int c = 0; c < 4; ++c)
    for (int row = 0; row < 4; ++row) {
      double s = 0;
      for (int k = 0; k < 4; ++k) s += a[k * 4 + row] * b[c * 4 + k];
      r[c * 4 + row] = s;
    }
  return r;
}

/// The node's local transform: its matrix, or T * R * S.
Mat4 LocalMatrix(const tinygltf::Node& n) {
  if (n.matrix.size() == 16) {
    Mat4 m;
    std::copy(n.matrix.begin(), n.matrix.end(), m.begin());
    return m;
  }
  Mat4 m = kIdentity;
  if (n.rotation.size() == 4) {
    double x = n.rotation[0], y = n.rotation[1], z = n.rotation[2], w = n.rotation[3];
    m = {1 - 2 * (y * y + z * z), 2 * (x * y + z * w),     2 * (x * z - y * w),     0,
         2 * (x * y - z * w),     1 - 2 * (x * x + z * z), 2 * (y * z + x * w),     0,
         2 * (x * z + y * w),     2 * (y * z - x * w),     1 - 2 * (x * x + y * y), 0,
         0,                       0,                       0,                       1};
  }
  if (n.scale.size() == 3)
    for (int c = 0; c < 3; ++c)
      for (int row = 0; row < 3; ++row) m[c * 4 + row] *= n.scale[c];
  if (n.translation.size() == 3)
    for (int row = 0; row < 3; ++row) m[12 + row] = n.translation[row];
  return m;
}

Vec3 TransformPoint(const Mat4& m, const float* p) {
  double r[3];
  for (int row = 0; row < 3; ++row)
    r[row] = m[row] * p[0] + m[4 + row] * p[1] + m[8 + row] * p[2] + m[12 + row];
  return {static_cast<float>(r[0]), static_cast<float>(r[1]), static_cast<float>(r[2])};
}

/// tinygltf hands every image's encoded bytes here; only alpha-tested materials' images
/// are decoded later, so base-colour textures of opaque materials cost nothing.
bool KeepEncodedImage(tinygltf::Image* image, const int, std::string*, std::string*, int, int,
                      const unsigned char* bytes, int size, void*) {
  image->image.assign(bytes, bytes + size);
  image->width = image->height = 0;
  return true;
}

/// A bounds-checked view of an accessor's elements.
struct AccessorView {
  const uint8_t* data = nullptr;
  size_t stride = 0;
  size_t count = 0;
  int component_type = 0;
  bool normalized = false;
};

class GltfReader {
 public:
  GltfReader(const tinygltf::Model& model, std::string path)
      : model_(model), path_(std::move(path)) {
    scene_.source = path_;
  }

  absl::StatusOr<Scene> Read() {
    std::vector<int> roots;
    if (!model_.scenes.empty()) {
      int s = model_.defaultScene >= 0 ? model_.defaultScene : 0;
      if (s >= static_cast<int>(model_.scenes.size()))
        return Error(absl::StrCat("default scene ", s, " does not exist"));
      roots = model_.scenes[s].nodes;
    } else {
      std::vector<bool> is_child(model_.nodes.size());
      for (const auto& n : model_.nodes)
        for (int c : n.children)
          if (c >= 0 && c < static_cast<int>(is_child.size())) is_child[c] = true;
      for (size_t i = 0; i < model_.nodes.size(); ++i)
        if (!is_child[i]) roots.push_back(static_cast<int>(i));
    }
    on_path_.assign(model_.nodes.size(), false);
    for (int r : roots)
      if (absl::Status s = VisitNode(r, kIdentity, 0); !s.ok()) return s;
    if (scene_.TriangleCount() == 0) return Error("no triangles in the default scene");
    return std::move(scene_);
  }

 private:
  absl::Status Error(const std::string& what) const {
    return absl::InvalidArgumentError(absl::StrCat(path_, ": ", what));
  }

  absl::Status VisitNode(int index, const Mat4& parent, int depth) {
    if (index < 0 || index >= static_cast<int>(model_.nodes.size()))
      return Error(absl::StrCat("node index ", index, " out of range"));
    if (on_path_[index]) return Error(absl::StrCat("node cycle: node ", index, " is its own ancestor"));
    if (depth > kMaxNodeDepth) return Error("node hierarchy deeper than 1024");
    const tinygltf::Node& node = model_.nodes[index];
    Mat4 world = Multiply(parent, LocalMatrix(node));
    on_path_[index] = true;
    if (node.mesh >= 0) {
      if (node.mesh >= static_cast<int>(model_.meshes.size()))
        return Error(absl::StrCat("node ", index, " names mesh ", node.mesh, " which does not exist"));
      const tinygltf::Mesh& mesh = model_.meshes[node.mesh];
      for (size_t p = 0; p < mesh.primitives.size(); ++p) {
        absl::Status s = AddPrimitive(mesh.primitives[p], world,
                                      absl::StrCat("mesh ", node.mesh, " primitive ", p));
        if (!s.ok()) return s;
      }
    }
    for (int child : node.children)
      if (absl::Status s = VisitNode(child, world, depth + 1); !s.ok()) return s;
    on_path_[index] = false;
    return absl::OkStatus();
  }

  absl::StatusOr<AccessorView> View(int accessor, int want_type, const std::string& what) const {
    if (accessor < 0 || accessor >= static_cast<int>(model_.accessors.size()))
      return Error(absl::StrCat(what, ": accessor ", accessor, " does not exist"));
    const tinygltf::Accessor& acc = model_.accessors[accessor];
    if (acc.sparse.isSparse) return Error(absl::StrCat(what, ": sparse accessors are not supported"));
    if (acc.type != want_type) return Error(absl::StrCat(what, ": accessor ", accessor, " has the wrong type"));
    if (acc.bufferView < 0 || acc.bufferView >= static_cast<int>(model_.bufferViews.size()))
      return Error(absl::StrCat(what, ": accessor ", accessor, " has no valid bufferView"));
    const tinygltf::BufferView& bv = model_.bufferViews[acc.bufferView];
    if (bv.buffer < 0 || bv.buffer >= static_cast<int>(model_.buffers.size()))
      return Error(absl::StrCat(what, ": bufferView ", acc.bufferView, " has no valid buffer"));
    const std::vector<unsigned char>& buf = model_.buffers[bv.buffer].data;
    int comp = tinygltf::GetComponentSizeInBytes(acc.componentType);
    int ncomp = tinygltf::GetNumComponentsInType(acc.type);
    if (comp <= 0 || ncomp <= 0)
      return Error(absl::StrCat(what, ": accessor ", accessor, " has an unknown component type"));
    AccessorView v;
    v.count = acc.count;
    v.component_type = acc.componentType;
    v.normalized = acc.normalized;
    size_t elem = static_cast<size_t>(comp) * ncomp;
    v.stride = bv.byteStride ? bv.byteStride : elem;
    size_t start = bv.byteOffset + acc.byteOffset;
    size_t end = v.count == 0 ? start : start + v.stride * (v.count - 1) + elem;
    if (end > bv.byteOffset + bv.byteLength || end > buf.size() || end < start)
      return Error(absl::StrCat(what, ": accessor ", accessor, " reads bytes up to ", end,
                                " but buffer ", bv.buffer, " holds ", buf.size(),
                                " (truncated buffer?)"));
    v.data = buf.data() + start;
    return v;
  }

  static uint32_t ReadIndex(const AccessorView& v, size_t i) {
    const uint8_t* p = v.data + i * v.stride;
    switch (v.component_type) {
      case TINYGLTF_COMPONENT_TYPE_UNSIGNED_BYTE: return *p;
      case TINYGLTF_COMPONENT_TYPE_UNSIGNED_SHORT: { uint16_t x; memcpy(&x, p, 2); return x; }
      default: { uint32_t x; memcpy(&x, p, 4); return x; }
    }
  }

  static bool ReadTexcoord(const AccessorView& v, size_t i, float out[2]) {
    const uint8_t* p = v.data + i * v.stride;
    for (int c = 0; c < 2; ++c) {
      switch (v.component_type) {
        case TINYGLTF_COMPONENT_TYPE_FLOAT: memcpy(&out[c], p + 4 * c, 4); break;
        case TINYGLTF_COMPONENT_TYPE_UNSIGNED_BYTE: out[c] = p[c] / 255.0f; break;
        case TINYGLTF_COMPONENT_TYPE_UNSIGNED_SHORT: {
          uint16_t x; memcpy(&x, p + 2 * c, 2); out[c] = x / 65535.0f; break;
        }
        default: return false;
      }
    }
    return true;
  }

  /// The triangles of a primitive as vertex-index triples, per its mode.
  absl::StatusOr<std::vector<std::array<uint32_t, 3>>> Triangles(
      const tinygltf::Primitive& prim, size_t vertex_count, const std::string& what) const {
    std::vector<uint32_t> idx;
    if (prim.indices >= 0) {
      auto v = View(prim.indices, TINYGLTF_TYPE_SCALAR, what + " indices");
      if (!v.ok()) return v.status();
      if (v->component_type != TINYGLTF_COMPONENT_TYPE_UNSIGNED_BYTE &&
          v->component_type != TINYGLTF_COMPONENT_TYPE_UNSIGNED_SHORT &&
          v->component_type != TINYGLTF_COMPONENT_TYPE_UNSIGNED_INT)
        return Error(what + ": indices must be unsigned byte, short or int");
      idx.resize(v->count);
      for (size_t i = 0; i < v->count; ++i) {
        idx[i] = ReadIndex(*v, i);
        if (idx[i] >= vertex_count)
          return Error(absl::StrCat(what, ": index ", i, " is ", idx[i],
                                    ", out of range (", vertex_count, " vertices)"));
      }
    } else {
      idx.resize(vertex_count);
      for (size_t i = 0; i < vertex_count; ++i) idx[i] = static_cast<uint32_t>(i);
    }
    std::vector<std::array<uint32_t, 3>> tris;
    size_t n = idx.size();
    int mode = prim.mode < 0 ? TINYGLTF_MODE_TRIANGLES : prim.mode;
    if (mode == TINYGLTF_MODE_TRIANGLES) {
      for (size_t i = 0; i + 2 < n; i += 3) tris.push_back({idx[i], idx[i + 1], idx[i + 2]});
    } else if (mode == TINYGLTF_MODE_TRIANGLE_STRIP) {
      // glTF 2.0 spec 3.7.2.1: triangle i is (p_i, p_{i+1+i%2}, p_{i+2-i%2}).
      for (size_t i = 0; i + 2 < n; ++i)
        tris.push_back({idx[i], idx[i + 1 + i % 2], idx[i + 2 - i % 2]});
    } else if (mode == TINYGLTF_MODE_TRIANGLE_FAN) {
      for (size_t i = 0; i + 2 < n; ++i) tris.push_back({idx[i + 1], idx[i + 2], idx[0]});
    }
    // Strips restart with repeated indices; those triangles have no area and no hits.
    std::erase_if(tris, [](const auto& t) { return t[0] == t[1] || t[1] == t[2] || t[0] == t[2]; });
    return tris;
  }

  /// The scene texture index of image `image`, decoding it on first use; -1 if missing.
  int AlphaTextureOf(int image, const std::string& what) {
    auto it = texture_of_image_.find(image);
    if (it != texture_of_image_.end()) return it->second;
    int result = -1;
    if (image >= 0 && image < static_cast<int>(model_.images.size())) {
      const tinygltf::Image& img = model_.images[image];
      std::string name = img.uri.empty() ? absl::StrCat(path_, "#image", image,
                                                        img.mimeType == "image/jpeg" ? ".jpg" : ".png")
                                         : img.uri;
      if (img.image.empty()) {
        scene_.warnings.push_back(absl::StrCat(what, ": alpha texture '", name,
                                               "' is missing; treated as opaque"));
      } else if (auto tex = DecodeAlphaTexture(name, img.image.data(), img.image.size()); tex.ok()) {
        result = static_cast<int>(scene_.alpha_textures.size());
        scene_.alpha_textures.push_back(std::move(*tex));
      } else {
        scene_.warnings.push_back(absl::StrCat(what, ": ", tex.status().message(),
                                               "; treated as opaque"));
      }
    } else {
      scene_.warnings.push_back(absl::StrCat(what, ": texture names image ", image,
                                             " which does not exist; treated as opaque"));
    }
    texture_of_image_[image] = result;
    return result;
  }

  absl::Status AddPrimitive(const tinygltf::Primitive& prim, const Mat4& world,
                            const std::string& what) {
    int mode = prim.mode < 0 ? TINYGLTF_MODE_TRIANGLES : prim.mode;
    if (mode != TINYGLTF_MODE_TRIANGLES && mode != TINYGLTF_MODE_TRIANGLE_STRIP &&
        mode != TINYGLTF_MODE_TRIANGLE_FAN) {
      scene_.warnings.push_back(absl::StrCat(what, ": mode ", mode, " is not triangles; skipped"));
      return absl::OkStatus();
    }
    auto pos_it = prim.attributes.find("POSITION");
    if (pos_it == prim.attributes.end()) return Error(what + ": no POSITION attribute");
    auto pos = View(pos_it->second, TINYGLTF_TYPE_VEC3, what + " POSITION");
    if (!pos.ok()) return pos.status();
    if (pos->component_type != TINYGLTF_COMPONENT_TYPE_FLOAT)
      return Error(what + ": POSITION must be float (quantized positions are not supported)");
    auto tris = Triangles(prim, pos->count, what);
    if (!tris.ok()) return tris.status();

    // Alpha-tested material?
    const tinygltf::Material* mat =
        prim.material >= 0 && prim.material < static_cast<int>(model_.materials.size())
            ? &model_.materials[prim.material] : nullptr;
    bool alpha = mat && (mat->alphaMode == "MASK" || mat->alphaMode == "BLEND");
    float cutoff = mat && mat->alphaMode == "MASK" ? static_cast<float>(mat->alphaCutoff)
                                                   : kDefaultAlphaCutoff;
    float scale = mat && mat->pbrMetallicRoughness.baseColorFactor.size() == 4
                      ? static_cast<float>(mat->pbrMetallicRoughness.baseColorFactor[3]) : 1.0f;
    int texture = -1;
    AccessorView uv;
    if (alpha) {
      const tinygltf::TextureInfo& ti = mat->pbrMetallicRoughness.baseColorTexture;
      if (ti.index < 0) {
        if (scale >= cutoff) {
          alpha = false;  // constant alpha above the cutoff: opaque
        } else {
          scene_.warnings.push_back(absl::StrCat(what, ": material '", mat->name,
                                                 "' is fully transparent; its triangles are skipped"));
          return absl::OkStatus();
        }
      } else {
        int image = ti.index < static_cast<int>(model_.textures.size()) ? model_.textures[ti.index].source : -1;
        texture = AlphaTextureOf(image, what);
        auto uv_it = prim.attributes.find(absl::StrCat("TEXCOORD_", ti.texCoord));
        if (texture >= 0 && uv_it == prim.attributes.end()) {
          scene_.warnings.push_back(what + ": alpha-tested but has no texture coordinates; treated as opaque");
          texture = -1;
        } else if (texture >= 0) {
          auto v = View(uv_it->second, TINYGLTF_TYPE_VEC2, what + " TEXCOORD");
          if (!v.ok()) return v.status();
          if (v->count < pos->count) return Error(what + ": fewer texture coordinates than positions");
          uv = *v;
        }
      }
    }
    if (alpha && texture >= 0 && scene_.alpha_slot.empty())
      scene_.alpha_slot.assign(scene_.TriangleCount(), Scene::kOpaque);

    uint32_t base = static_cast<uint32_t>(scene_.positions.size());
    for (size_t i = 0; i < pos->count; ++i) {
      float p[3];
      memcpy(p, pos->data + i * pos->stride, sizeof(p));
      Vec3 w = TransformPoint(world, p);
      if (!IsFinite(w))
        return Error(absl::StrCat(what, ": vertex ", i, " is NaN or infinite (", p[0], ", ",
                                  p[1], ", ", p[2], ") after its node transform"));
      scene_.positions.push_back(w);
    }
    for (const auto& t : *tris) {
      for (uint32_t c : t) scene_.indices.push_back(base + c);
      if (!scene_.alpha_slot.empty()) {
        uint32_t slot = Scene::kOpaque;
        if (alpha && texture >= 0) {
          AlphaTriangle at{};
          for (int c = 0; c < 3; ++c)
            if (!ReadTexcoord(uv, t[c], at.uv[c])) return Error(what + ": unsupported TEXCOORD type");
          at.texture = static_cast<uint32_t>(texture);
          at.cutoff = cutoff;
          at.alpha_scale = scale;
          slot = static_cast<uint32_t>(scene_.alpha_triangles.size());
          scene_.alpha_triangles.push_back(at);
        }
        scene_.alpha_slot.push_back(slot);
      }
    }
    return absl::OkStatus();
  }

  const tinygltf::Model& model_;
  std::string path_;
  Scene scene_;
  std::vector<bool> on_path_;
  std::map<int, int> texture_of_image_;
};

}  // namespace

absl::StatusOr<Scene> LoadGltf(const std::string& path) {
  tinygltf::TinyGLTF loader;
  loader.SetImageLoader(KeepEncodedImage, nullptr);
  tinygltf::Model model;
  std::string err, warn;
  bool ok = false;
  try {
    bool binary = std::filesystem::path(path).extension() == ".glb" ||
                  std::filesystem::path(path).extension() == ".GLB";
    ok = binary ? loader.LoadBinaryFromFile(&model, &err, &warn, path)
                : loader.LoadASCIIFromFile(&model, &err, &warn, path);
  } catch (const std::exception& e) {
    err = e.what();
  }
  if (!ok) {
    while (!err.empty() && (err.back() == '\n' || err.back() == ' ')) err.pop_back();
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", err.empty() ? "cannot parse glTF" : err));
  }
  GltfReader reader(model, path);
  absl::StatusOr<Scene> scene = reader.Read();
  if (scene.ok() && !warn.empty()) {
    size_t start = 0;
    while (start < warn.size()) {
      size_t end = warn.find('\n', start);
      if (end == std::string::npos) end = warn.size();
      if (end > start) scene->warnings.push_back(warn.substr(start, end - start));
      start = end + 1;
    }
  }
  return scene;
}

}  // namespace srdh
