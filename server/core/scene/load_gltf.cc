// glTF 2.0 loader (tinygltf). Only positions and indices are kept, plus texture
// coordinates and the alpha mask of alpha-tested materials.
#include <tiny_gltf.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <filesystem>
#include <cstring>
#include <map>

#include "absl/strings/ascii.h"

#include "absl/strings/str_cat.h"
#include "core/scene/alpha_texture.h"
#include "core/scene/gltf_transform.h"
#include "core/scene/loaders.h"

namespace srdh {
namespace {

using namespace gltf;  // Mat4, kIdentity, Multiply, LocalMatrix, TransformPoint

constexpr int kMaxNodeDepth = 1024;

/// What the tinygltf callbacks share: the file source, the first refused reference, and
/// the bytes read so far against the load budget.
struct GltfIo {
  const FileSource* files = nullptr;
  std::string main;          ///< the glTF file's own name (references resolve beside it)
  LoadLimits limits;
  uint64_t bytes_read = 0;
  absl::Status refused;      ///< the first reference that left the source: always fatal
  absl::Status missing;      ///< the first that named no file of it: fatal where it was needed
  void Refuse(absl::Status s) {
    absl::Status& slot = s.code() == absl::StatusCode::kNotFound ? missing : refused;
    if (slot.ok()) slot = std::move(s);
  }
};

/// tinygltf joins every URI to this base directory; the prefix marks paths that came from
/// the document, so a lookup tinygltf tries against "." (its second search path) fails.
constexpr const char* kUploadPrefix = "\x01srdh-ref/";

absl::StatusOr<std::string> ReferenceOf(const std::string& joined, GltfIo& io) {
  if (joined.rfind(kUploadPrefix, 0) != 0) return absl::NotFoundError("outside the document");
  return io.files->Resolve(io.main, joined.substr(std::strlen(kUploadPrefix)));
}

bool FsFileExists(const std::string& joined, void* user) {
  auto& io = *static_cast<GltfIo*>(user);
  if (joined.rfind(kUploadPrefix, 0) != 0) return false;
  absl::StatusOr<std::string> name = ReferenceOf(joined, io);
  if (!name.ok()) {
    io.Refuse(name.status());
    return false;
  }
  if (!io.files->Strict() && !std::filesystem::exists(*name)) {
    io.Refuse(absl::NotFoundError(absl::StrCat(io.main, ": reference '", joined.substr(std::strlen(kUploadPrefix)), "' not found")));
    return false;
  }
  return true;
}

std::string FsExpand(const std::string& path, void*) { return path; }  // no ~ or $VAR expansion

bool FsReadWholeFile(std::vector<unsigned char>* out, std::string* err, const std::string& joined, void* user) {
  auto& io = *static_cast<GltfIo*>(user);
  absl::StatusOr<std::string> name = ReferenceOf(joined, io);
  absl::StatusOr<std::string> bytes = name.ok() ? io.files->Read(*name, io.limits.max_load_bytes - std::min(io.limits.max_load_bytes, io.bytes_read))
                                                : absl::StatusOr<std::string>(name.status());
  if (!bytes.ok()) {
    io.Refuse(bytes.status());
    if (err) *err = std::string(bytes.status().message());
    return false;
  }
  io.bytes_read += bytes->size();
  out->assign(bytes->begin(), bytes->end());
  return true;
}

bool FsWriteWholeFile(std::string* err, const std::string&, const std::vector<unsigned char>&, void*) {
  if (err) *err = "writing is not allowed";
  return false;
}

/// tinygltf hands every image's encoded bytes here; only alpha-tested materials' images
/// are decoded later, so base-colour textures of opaque materials cost nothing. Images in
/// a bufferView are skipped: tinygltf 2.7 passes their range unchecked against the buffer,
/// so the reader takes them from the checked buffer itself.
bool KeepEncodedImage(tinygltf::Image* image, const int, std::string* err, std::string*, int, int,
                      const unsigned char* bytes, int size, void* user) {
  image->width = image->height = 0;
  if (image->bufferView >= 0) return true;
  auto& io = *static_cast<GltfIo*>(user);
  if (size < 0 || !CheckedAdd(io.bytes_read, static_cast<uint64_t>(size), &io.bytes_read) || io.bytes_read > io.limits.max_load_bytes) {
    if (err) *err = "image bytes exceed the load budget";
    return false;
  }
  image->image.assign(bytes, bytes + size);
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
  GltfReader(const tinygltf::Model& model, std::string path, const LoadLimits& limits, bool strict)
      : model_(model), path_(std::move(path)), limits_(limits), strict_(strict) {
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
    // Counted before anything is expanded: a node listed twice by its parent, 60 levels
    // deep, is 2^60 instances in a few hundred bytes of JSON.
    reach_.assign(model_.nodes.size(), Reach{});
    state_.assign(model_.nodes.size(), 0);
    Reach total;
    for (int r : roots) {
      absl::StatusOr<Reach> reach = CountReach(r, 0);
      if (!reach.ok()) return reach.status();
      total.Add(*reach);
    }
    if (total.visits > limits_.max_node_visits)
      return absl::ResourceExhaustedError(absl::StrCat(path_, ": the default scene expands to ", Shown(total.visits),
                                                       " node instances (nodes reached by several paths count once per path), over the limit of ",
                                                       limits_.max_node_visits, " (srdh-server --max-node-instances)"));
    if (total.triangles > limits_.max_triangles)
      return absl::ResourceExhaustedError(absl::StrCat(path_, ": the default scene instances ", Shown(total.triangles),
                                                       " triangles, which exceeds ", limits_.triangle_limit_flag, " ", limits_.max_triangles));
    if (uint64_t bytes = total.triangles > kSaturated / 32 ? kSaturated : total.triangles * 24; bytes > limits_.max_load_bytes)
      return absl::ResourceExhaustedError(absl::StrCat(path_, ": the default scene instances ", Shown(total.triangles), " triangles, about ",
                                                       Shown(bytes), " bytes, over the load budget left by --memory-budget-mib: ",
                                                       limits_.max_load_bytes));
    on_path_.assign(model_.nodes.size(), false);
    for (int r : roots)
      if (absl::Status s = VisitNode(r, kIdentity, 0); !s.ok()) return s;
    if (scene_.TriangleCount() == 0) return Error("no triangles in the default scene");
    if (scene_.colour_textures.empty()) {
      scene_.colour_texture.clear();
      scene_.colour_uv.clear();
    }
    return std::move(scene_);
  }

 private:
  absl::Status Error(const std::string& what) const {
    return absl::InvalidArgumentError(absl::StrCat(path_, ": ", what));
  }

  /// What a node brings when it is instanced once: itself and every descendant instance,
  /// and their triangles (an upper bound from the accessors' counts). Saturates.
  struct Reach {
    uint64_t visits = 0, triangles = 0;
    void Add(const Reach& r) {
      visits = std::min(kSaturated, visits + r.visits);
      triangles = std::min(kSaturated, triangles + r.triangles);
    }
  };
  static constexpr uint64_t kSaturated = uint64_t{1} << 62;
  static std::string Shown(uint64_t n) { return n >= kSaturated ? absl::StrCat("more than ", kSaturated) : absl::StrCat(n); }

  /// The triangles a primitive can yield, from its accessors' counts alone.
  uint64_t PrimitiveTriangles(const tinygltf::Primitive& prim) const {
    int mode = prim.mode < 0 ? TINYGLTF_MODE_TRIANGLES : prim.mode;
    int accessor = prim.indices;
    if (accessor < 0) {
      auto it = prim.attributes.find("POSITION");
      accessor = it == prim.attributes.end() ? -1 : it->second;
    }
    if (accessor < 0 || accessor >= static_cast<int>(model_.accessors.size())) return 0;
    uint64_t n = std::min<uint64_t>(model_.accessors[accessor].count, kSaturated);
    if (mode == TINYGLTF_MODE_TRIANGLES) return n / 3;
    if (mode == TINYGLTF_MODE_TRIANGLE_STRIP || mode == TINYGLTF_MODE_TRIANGLE_FAN) return n >= 3 ? n - 2 : 0;
    return 0;
  }

  /// Each node's Reach, once per node (memoized), with the cycle and depth checks that
  /// VisitNode repeats.
  absl::StatusOr<Reach> CountReach(int index, int depth) {
    if (index < 0 || index >= static_cast<int>(model_.nodes.size()))
      return Error(absl::StrCat("node index ", index, " out of range"));
    if (state_[index] == 1) return Error(absl::StrCat("node cycle: node ", index, " is its own ancestor"));
    if (depth > kMaxNodeDepth) return Error("node hierarchy deeper than 1024");
    if (state_[index] == 2) return reach_[index];
    if (limits_.Cancelled()) return absl::CancelledError(absl::StrCat(path_, ": load cancelled"));
    state_[index] = 1;
    const tinygltf::Node& node = model_.nodes[index];
    Reach r{1, 0};
    if (node.mesh >= 0 && node.mesh < static_cast<int>(model_.meshes.size()))
      for (const tinygltf::Primitive& p : model_.meshes[node.mesh].primitives) r.Add({0, PrimitiveTriangles(p)});
    for (int child : node.children) {
      absl::StatusOr<Reach> c = CountReach(child, depth + 1);
      if (!c.ok()) return c.status();
      r.Add(*c);
    }
    state_[index] = 2;
    reach_[index] = r;
    return r;
  }

  absl::Status VisitNode(int index, const Mat4& parent, int depth) {
    if (index < 0 || index >= static_cast<int>(model_.nodes.size()))
      return Error(absl::StrCat("node index ", index, " out of range"));
    if (on_path_[index]) return Error(absl::StrCat("node cycle: node ", index, " is its own ancestor"));
    if (depth > kMaxNodeDepth) return Error("node hierarchy deeper than 1024");
    if ((++visits_ & 1023) == 0 && limits_.Cancelled()) return absl::CancelledError(absl::StrCat(path_, ": load cancelled"));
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
    uint64_t elem = static_cast<uint64_t>(comp) * ncomp;
    v.stride = bv.byteStride ? bv.byteStride : elem;
    uint64_t start = 0, span = 0, end = 0, view_end = 0;
    bool fits = CheckedAdd(bv.byteOffset, acc.byteOffset, &start) && CheckedAdd(bv.byteOffset, bv.byteLength, &view_end);
    if (fits && v.count > 0) fits = CheckedMul(v.stride, v.count - 1, &span) && CheckedAdd(span, elem, &span);
    if (fits) fits = CheckedAdd(start, span, &end);
    if (!fits || end > view_end || end > buf.size())
      return Error(absl::StrCat(what, ": accessor ", accessor, " (count ", acc.count, ", stride ", v.stride,
                                ") reads past its bufferView or buffer ", bv.buffer, ", which holds ", buf.size(),
                                " bytes (truncated buffer?)"));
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

  /// The encoded bytes of an image: its URI's file (read by tinygltf through the source),
  /// or its bufferView, checked against its buffer here.
  absl::StatusOr<std::pair<const uint8_t*, size_t>> ImageBytes(const tinygltf::Image& img, int image) const {
    if (img.bufferView < 0) return std::pair<const uint8_t*, size_t>{img.image.data(), img.image.size()};
    if (img.bufferView >= static_cast<int>(model_.bufferViews.size()))
      return Error(absl::StrCat("image ", image, ": bufferView ", img.bufferView, " does not exist"));
    const tinygltf::BufferView& bv = model_.bufferViews[img.bufferView];
    if (bv.buffer < 0 || bv.buffer >= static_cast<int>(model_.buffers.size()))
      return Error(absl::StrCat("image ", image, ": bufferView ", img.bufferView, " has no valid buffer"));
    const std::vector<unsigned char>& buf = model_.buffers[bv.buffer].data;
    uint64_t end = 0;
    if (!CheckedAdd(bv.byteOffset, bv.byteLength, &end) || end > buf.size())
      return Error(absl::StrCat("image ", image, ": bufferView ", img.bufferView, " (offset ", bv.byteOffset, ", length ",
                                bv.byteLength, ") runs past buffer ", bv.buffer, ", which holds ", buf.size(), " bytes"));
    return std::pair<const uint8_t*, size_t>{buf.data() + bv.byteOffset, bv.byteLength};
  }

  /// The scene texture index of image `image`, decoding it on first use; -1 if missing
  /// (a warning for local files; an error for an upload, which must be whole).
  absl::StatusOr<int> AlphaTextureOf(int image, const std::string& what) {
    auto it = texture_of_image_.find(image);
    if (it != texture_of_image_.end()) return it->second;
    int result = -1;
    std::string problem;
    if (image >= 0 && image < static_cast<int>(model_.images.size())) {
      const tinygltf::Image& img = model_.images[image];
      std::string name = img.uri.empty() ? absl::StrCat(path_, "#image", image,
                                                        img.mimeType == "image/jpeg" ? ".jpg" : ".png")
                                         : img.uri.substr(0, 200);
      auto bytes = ImageBytes(img, image);
      if (!bytes.ok()) return bytes.status();
      if (bytes->second == 0) {
        problem = absl::StrCat(what, ": alpha texture '", name, "' is missing", strict_ ? " (not a file of this upload)" : "");
      } else {
        uint64_t used = scene_.MemoryBytes();
        uint64_t room = limits_.max_load_bytes > used ? limits_.max_load_bytes - used : 0;
        auto tex = DecodeAlphaTexture(name, bytes->first, bytes->second, limits_.max_texture_texels, room);
        if (!tex.ok() && tex.status().code() == absl::StatusCode::kResourceExhausted) return tex.status();
        if (tex.ok()) {
          result = static_cast<int>(scene_.alpha_textures.size());
          scene_.alpha_textures.push_back(std::move(*tex));
        } else {
          problem = absl::StrCat(what, ": ", tex.status().message());
        }
      }
    } else {
      problem = absl::StrCat(what, ": texture names image ", image, " which does not exist");
    }
    if (!problem.empty()) {
      if (strict_) return absl::InvalidArgumentError(problem);
      scene_.Warn(problem + "; treated as opaque");
    }
    texture_of_image_[image] = result;
    return result;
  }

  /// The scene colour-texture index of image `image` (LoadLimits::shading), decoding it on
  /// first use; -1 with a warning when it cannot be read: shading degrades, visibility does not.
  int ColourTextureOf(int image, const std::string& what) {
    auto it = colour_of_image_.find(image);
    if (it != colour_of_image_.end()) return it->second;
    int result = -1;
    std::string problem;
    if (image >= 0 && image < static_cast<int>(model_.images.size())) {
      const tinygltf::Image& img = model_.images[image];
      std::string name = img.uri.empty() ? absl::StrCat(path_, "#image", image, img.mimeType == "image/jpeg" ? ".jpg" : ".png")
                                         : img.uri.substr(0, 200);
      auto bytes = ImageBytes(img, image);
      if (!bytes.ok() || bytes->second == 0) {
        problem = absl::StrCat("base-colour texture '", name, "' is missing");
      } else {
        uint64_t used = scene_.MemoryBytes();
        uint64_t room = limits_.max_load_bytes > used ? limits_.max_load_bytes - used : 0;
        auto tex = DecodeColourTexture(name, bytes->first, bytes->second, limits_.max_texture_texels, room);
        if (tex.ok()) {
          result = static_cast<int>(scene_.colour_textures.size());
          scene_.colour_textures.push_back(std::move(*tex));
        } else {
          problem = std::string(tex.status().message());
        }
      }
    } else {
      problem = absl::StrCat("texture names image ", image, " which does not exist");
    }
    if (!problem.empty()) scene_.Warn(absl::StrCat(what, ": ", problem, "; shaded with the base colour factor only"));
    colour_of_image_[image] = result;
    return result;
  }

  /// A primitive's alpha test: its material's cutoff and alpha scale, and the texture and
  /// coordinates it is tested with (texture -1: its triangles are opaque).
  struct PrimitiveAlpha {
    bool alpha = false;  ///< alpha-tested (MASK or BLEND), and not a constant alpha above the cutoff
    bool skip = false;   ///< fully transparent: the primitive adds nothing
    float cutoff = kDefaultAlphaCutoff, scale = 1.0f;
    int texture = -1;
    AccessorView uv;
  };

  /// The alpha test of a primitive of `vertices` vertices with material `mat` (null: none),
  /// decoding its texture on first use; warns where it is skipped or treated as opaque.
  absl::StatusOr<PrimitiveAlpha> AlphaOf(const tinygltf::Primitive& prim, const tinygltf::Material* mat, size_t vertices,
                                         const std::string& what) {
    PrimitiveAlpha a;
    a.alpha = mat && (mat->alphaMode == "MASK" || mat->alphaMode == "BLEND");
    a.cutoff = mat && mat->alphaMode == "MASK" ? static_cast<float>(mat->alphaCutoff) : kDefaultAlphaCutoff;
    a.scale = mat && mat->pbrMetallicRoughness.baseColorFactor.size() == 4
                  ? static_cast<float>(mat->pbrMetallicRoughness.baseColorFactor[3]) : 1.0f;
    if (!a.alpha) return a;
    const tinygltf::TextureInfo& ti = mat->pbrMetallicRoughness.baseColorTexture;
    if (ti.index < 0) {
      if (a.scale >= a.cutoff) {
        a.alpha = false;  // constant alpha above the cutoff: opaque
      } else {
        scene_.Warn(absl::StrCat(what, ": material '", mat->name, "' is fully transparent; its triangles are skipped"));
        a.skip = true;
      }
      return a;
    }
    int image = ti.index < static_cast<int>(model_.textures.size()) ? model_.textures[ti.index].source : -1;
    absl::StatusOr<int> t = AlphaTextureOf(image, what);
    if (!t.ok()) return t.status();
    a.texture = *t;
    auto uv_it = prim.attributes.find(absl::StrCat("TEXCOORD_", ti.texCoord));
    if (a.texture >= 0 && uv_it == prim.attributes.end()) {
      scene_.Warn(what + ": alpha-tested but has no texture coordinates; treated as opaque");
      a.texture = -1;
    } else if (a.texture >= 0) {
      auto v = View(uv_it->second, TINYGLTF_TYPE_VEC2, what + " TEXCOORD");
      if (!v.ok()) return v.status();
      if (v->count < vertices) return Error(what + ": fewer texture coordinates than positions");
      a.uv = *v;
    }
    return a;
  }

  /// Refuses a primitive whose vertices and triangles would bring the scene past the
  /// triangle limit or the load budget (counting alpha slots once the scene has them).
  absl::Status CheckRoom(size_t vertices, size_t triangles_added, const std::string& what) const {
    uint64_t triangles = scene_.TriangleCount() + triangles_added;
    if (triangles > limits_.max_triangles)
      return absl::ResourceExhaustedError(absl::StrCat(path_, ": ", what, " brings the scene to ", triangles,
                                                       " triangles, which exceeds ", limits_.triangle_limit_flag, " ", limits_.max_triangles));
    uint64_t grow = vertices * sizeof(Vec3) + triangles_added * (12 + (has_alpha_ ? 4 + sizeof(AlphaTriangle) : 0));
    if (scene_.MemoryBytes() + grow > limits_.max_load_bytes)
      return absl::ResourceExhaustedError(absl::StrCat(path_, ": ", what, " brings the scene to ", scene_.MemoryBytes() + grow,
                                                       " bytes, over the load budget left by --memory-budget-mib: ", limits_.max_load_bytes));
    return absl::OkStatus();
  }

  /// Appends the primitive's positions carried to world space; a vertex NaN or infinite there is an error.
  absl::Status AddPositions(const AccessorView& pos, const Mat4& world, const std::string& what) {
    for (size_t i = 0; i < pos.count; ++i) {
      float p[3];
      memcpy(p, pos.data + i * pos.stride, sizeof(p));
      Vec3 w = TransformPoint(world, p);
      if (!IsFinite(w))
        return Error(absl::StrCat(what, ": vertex ", i, " is NaN or infinite (", p[0], ", ", p[1], ", ", p[2], ") after its node transform"));
      scene_.positions.push_back(w);
    }
    return absl::OkStatus();
  }

  /// Shading only: the base colour factor, and the base-colour texture and its coordinates
  /// (texture -1: none, or LoadLimits::shading is off).
  struct PrimitiveShading { int texture = -1; AccessorView uv; Vec3 colour{1, 1, 1}; };

  PrimitiveShading ShadingOf(const tinygltf::Primitive& prim, const tinygltf::Material* mat, size_t vertices,
                             const std::string& what) {
    PrimitiveShading sh;
    if (limits_.shading && mat && mat->pbrMetallicRoughness.baseColorTexture.index >= 0) {
      const tinygltf::TextureInfo& ti = mat->pbrMetallicRoughness.baseColorTexture;
      auto uv_it = prim.attributes.find(absl::StrCat("TEXCOORD_", ti.texCoord));
      if (uv_it != prim.attributes.end()) {
        auto v = View(uv_it->second, TINYGLTF_TYPE_VEC2, what + " TEXCOORD");
        if (v.ok() && v->count >= vertices) {
          int image = ti.index < static_cast<int>(model_.textures.size()) ? model_.textures[ti.index].source : -1;
          sh.texture = ColourTextureOf(image, what);
          sh.uv = *v;
        }
      }
    }
    if (mat && mat->pbrMetallicRoughness.baseColorFactor.size() >= 3)
      for (int c = 0; c < 3; ++c) sh.colour[c] = static_cast<float>(mat->pbrMetallicRoughness.baseColorFactor[c]);
    return sh;
  }

  /// Appends the triangles (vertex indices from `base`), their colours and shading
  /// coordinates, and once the scene has alpha slots their slot and alpha-tested triangle.
  absl::Status AddTriangles(const std::vector<std::array<uint32_t, 3>>& tris, uint32_t base, const PrimitiveShading& sh,
                            const PrimitiveAlpha& a, const std::string& what) {
    for (const auto& t : tris) {
      for (uint32_t c : t) scene_.indices.push_back(base + c);
      scene_.base_colour.push_back(sh.colour);
      if (limits_.shading) {
        std::array<float, 6> uv{};
        bool textured = sh.texture >= 0;
        for (int c = 0; c < 3 && textured; ++c) textured = ReadTexcoord(sh.uv, t[c], &uv[2 * c]);
        scene_.colour_texture.push_back(textured ? static_cast<uint32_t>(sh.texture) : Scene::kOpaque);
        scene_.colour_uv.push_back(uv);
      }
      if (has_alpha_) {
        uint32_t slot = Scene::kOpaque;
        if (a.alpha && a.texture >= 0) {
          AlphaTriangle at{};
          for (int c = 0; c < 3; ++c)
            if (!ReadTexcoord(a.uv, t[c], at.uv[c])) return Error(what + ": unsupported TEXCOORD type");
          at.texture = static_cast<uint32_t>(a.texture);
          at.cutoff = a.cutoff;
          at.alpha_scale = a.scale;
          slot = static_cast<uint32_t>(scene_.alpha_triangles.size());
          scene_.alpha_triangles.push_back(at);
        }
        scene_.alpha_slot.push_back(slot);
      }
    }
    return absl::OkStatus();
  }

  /// One primitive in world space: its positions, triangles, shading and alpha test, or
  /// nothing (with a warning) when it is not triangles or is fully transparent.
  absl::Status AddPrimitive(const tinygltf::Primitive& prim, const Mat4& world, const std::string& what) {
    int mode = prim.mode < 0 ? TINYGLTF_MODE_TRIANGLES : prim.mode;
    if (mode != TINYGLTF_MODE_TRIANGLES && mode != TINYGLTF_MODE_TRIANGLE_STRIP && mode != TINYGLTF_MODE_TRIANGLE_FAN) {
      scene_.Warn(absl::StrCat(what, ": mode ", mode, " is not triangles; skipped"));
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
    const tinygltf::Material* mat = prim.material >= 0 && prim.material < static_cast<int>(model_.materials.size())
                                        ? &model_.materials[prim.material] : nullptr;
    absl::StatusOr<PrimitiveAlpha> alpha = AlphaOf(prim, mat, pos->count, what);
    if (!alpha.ok()) return alpha.status();
    if (alpha->skip) return absl::OkStatus();
    // The first alpha-tested primitive gives every earlier triangle an opaque slot, and
    // every later triangle a slot of its own (even when it is the very first primitive).
    if (alpha->alpha && alpha->texture >= 0 && !has_alpha_) {
      has_alpha_ = true;
      scene_.alpha_slot.assign(scene_.TriangleCount(), Scene::kOpaque);
    }
    if (absl::Status s = CheckRoom(pos->count, tris->size(), what); !s.ok()) return s;
    if (limits_.Cancelled()) return absl::CancelledError(absl::StrCat(path_, ": load cancelled"));
    uint32_t base = static_cast<uint32_t>(scene_.positions.size());
    if (absl::Status s = AddPositions(*pos, world, what); !s.ok()) return s;
    return AddTriangles(*tris, base, ShadingOf(prim, mat, pos->count, what), *alpha, what);
  }

  const tinygltf::Model& model_;
  std::string path_;
  const LoadLimits limits_;
  const bool strict_;
  bool has_alpha_ = false;
  Scene scene_;
  std::vector<bool> on_path_;
  std::vector<Reach> reach_;
  std::vector<uint8_t> state_;  // CountReach: 0 not seen, 1 on the current path, 2 counted
  uint64_t visits_ = 0;
  std::map<int, int> texture_of_image_;
  std::map<int, int> colour_of_image_;
};

}  // namespace

namespace {

/// A JSON document's peak parse cost per byte of text: tinygltf holds the text, nlohmann's
/// DOM (16-byte values plus containers; measured about 6x on number-heavy files), and the
/// decoded data: URIs.
constexpr uint64_t kJsonPeakFactor = 8;

/// The JSON chunk of a GLB (glTF 2.0 spec, 4.4): checks the header, returns the chunk.
absl::StatusOr<std::pair<const char*, size_t>> GlbJson(const std::string& bytes, const std::string& name) {
  auto u32 = [&](size_t at) { uint32_t x; std::memcpy(&x, bytes.data() + at, 4); return x; };
  if (bytes.size() < 20 || bytes.compare(0, 4, "glTF") != 0)
    return absl::InvalidArgumentError(absl::StrCat(name, ": not a GLB file (no 'glTF' header)"));
  uint64_t chunk = u32(12);
  if (u32(16) != 0x4E4F534Au || chunk > bytes.size() - 20)
    return absl::InvalidArgumentError(absl::StrCat(name, ": GLB JSON chunk of ", chunk, " bytes does not fit the file's ", bytes.size()));
  return std::pair<const char*, size_t>{bytes.data() + 20, static_cast<size_t>(chunk)};
}

}  // namespace

absl::StatusOr<Scene> LoadGltf(const FileSource& files, const std::string& path, const LoadLimits& limits) {
  absl::StatusOr<std::string> bytes = files.Read(path, limits.max_load_bytes);
  if (!bytes.ok()) return bytes.status();
  std::string ext = absl::AsciiStrToLower(std::filesystem::path(path).extension().string());
  bool binary = ext == ".glb";
  std::pair<const char*, size_t> json{bytes->data(), bytes->size()};
  if (binary) {
    auto chunk = GlbJson(*bytes, path);
    if (!chunk.ok()) return chunk.status();
    json = *chunk;
  }
  if (int depth = JsonDepth(json.first, json.second, limits.max_json_depth); depth > limits.max_json_depth)
    return absl::InvalidArgumentError(absl::StrCat(path, ": JSON nested deeper than ", limits.max_json_depth, " levels"));
  GltfIo io;
  io.files = &files;
  io.main = path;
  io.limits = limits;
  io.bytes_read = json.second * kJsonPeakFactor + (bytes->size() - json.second) * 2;  // a GLB's BIN chunk is copied once
  if (io.bytes_read > limits.max_load_bytes)
    return absl::ResourceExhaustedError(absl::StrCat(path, ": parsing ", bytes->size(), " bytes needs about ", io.bytes_read,
                                                     " bytes of memory; the load budget left by --memory-budget-mib is ", limits.max_load_bytes));
  tinygltf::TinyGLTF loader;
  loader.SetImageLoader(KeepEncodedImage, &io);
  loader.SetFsCallbacks({FsFileExists, FsExpand, FsReadWholeFile, FsWriteWholeFile, &io});
  tinygltf::Model model;
  std::string err, warn;
  bool ok = false;
  try {
    const auto* data = reinterpret_cast<const unsigned char*>(bytes->data());
    ok = binary ? loader.LoadBinaryFromMemory(&model, &err, &warn, data, static_cast<unsigned>(bytes->size()), kUploadPrefix)
                : loader.LoadASCIIFromString(&model, &err, &warn, bytes->data(), static_cast<unsigned>(bytes->size()), kUploadPrefix);
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(absl::StrCat(path, ": out of memory while parsing"));
  } catch (const std::exception& e) {
    err = e.what();
  }
  bytes->clear();
  bytes->shrink_to_fit();
  if (!io.refused.ok() && (files.Strict() || !ok)) return absl::InvalidArgumentError(io.refused.message());
  if (!ok && !io.missing.ok()) return absl::InvalidArgumentError(io.missing.message());
  if (!ok) {
    while (!err.empty() && (err.back() == '\n' || err.back() == ' ')) err.pop_back();
    if (err.size() > 500) err = err.substr(0, 500) + "...";
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", err.empty() ? "cannot parse glTF" : err));
  }
  if (limits.Cancelled()) return absl::CancelledError(absl::StrCat(path, ": load cancelled"));
  GltfReader reader(model, path, limits, files.Strict());
  absl::StatusOr<Scene> scene = reader.Read();
  if (scene.ok() && !warn.empty()) {
    size_t start = 0;
    while (start < warn.size()) {
      size_t end = warn.find('\n', start);
      if (end == std::string::npos) end = warn.size();
      if (end > start) scene->Warn(warn.substr(start, end - start));
      start = end + 1;
    }
  }
  return scene;
}

}  // namespace srdh
