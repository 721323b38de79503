// The scene model: only what visibility needs.
#pragma once

#include <array>
#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "core/geometry.h"
#include "core/scene/frame.h"

namespace srdh {

/// An alpha mask, one byte per texel (0 = transparent, 255 = opaque), row 0 at the top
/// (glTF's texture-coordinate convention; OBJ's v is flipped at load time to match).
struct AlphaTexture {
  std::string name;  ///< where it came from, for messages
  int width = 0;
  int height = 0;
  std::vector<uint8_t> alpha;  ///< width * height texels

  /// Nearest-texel lookup with repeat wrapping (the reference fixtures' rule).
  float Sample(float u, float v) const;
};

/// A base-colour texture for shading: linear RGB floats (decoded from sRGB), row 0 at the top.
struct ColourTexture {
  std::string name;
  int width = 0;
  int height = 0;
  std::vector<float> rgb;  ///< 3 * width * height

  /// Bilinear lookup with repeat wrapping.
  Vec3 Sample(float u, float v) const;
};

/// Per-triangle data kept only for triangles of alpha-tested materials.
struct AlphaTriangle {
  float uv[3][2];         ///< texture coordinates of the three corners (24 bytes)
  uint32_t texture;       ///< index into Scene::alpha_textures
  float cutoff;           ///< texel alpha * alpha_scale >= cutoff counts as a hit
  float alpha_scale;      ///< glTF baseColorFactor alpha; 1 for OBJ
};
static_assert(sizeof(AlphaTriangle) == 36);

/// The alpha cutoff used for glTF alphaMode BLEND and OBJ map_d: visibility is binary, so a
/// blended surface is treated as a mask at this cutoff (the reference fixtures use 0.5 too).
inline constexpr float kDefaultAlphaCutoff = 0.5f;

/// World-space triangles (float32 positions, uint32 indices) plus, for alpha-tested
/// materials only, texture coordinates and an alpha mask.
struct Scene {
  static constexpr uint32_t kOpaque = 0xffffffffu;

  std::string source;            ///< the file it was loaded from
  std::vector<Vec3> positions;   ///< world space
  std::vector<uint32_t> indices; ///< three per triangle
  /// Empty when every triangle is opaque; otherwise one entry per triangle: kOpaque or an
  /// index into alpha_triangles.
  std::vector<uint32_t> alpha_slot;
  std::vector<AlphaTriangle> alpha_triangles;
  std::vector<AlphaTexture> alpha_textures;
  /// Shading only (renderers; visibility never reads it): each triangle's base colour as
  /// linear RGB, from the glTF material's baseColorFactor or the OBJ material's Kd. Empty
  /// when the file names none; otherwise one entry per triangle.
  std::vector<Vec3> base_colour;
  /// Shading only, loaded with LoadLimits::shading: base-colour textures (glTF
  /// baseColorTexture, OBJ map_Kd), and per triangle its texture (kOpaque for none) and the
  /// texture coordinates of its three corners. Empty when no material has one.
  std::vector<ColourTexture> colour_textures;
  std::vector<uint32_t> colour_texture;
  std::vector<std::array<float, 6>> colour_uv;
  /// The frame `positions` are stored in (core/scene/frame.h): the identity unless
  /// ApplySceneFrame chose one; rays must then be moved into it (SceneFrame::ToLocal).
  SceneFrame frame;
  /// Non-fatal problems met while loading (a missing texture, an ignored primitive mode):
  /// each once, at most kMaxWarnings; the rest are counted in warnings_dropped.
  std::vector<std::string> warnings;
  uint64_t warnings_dropped = 0;
  static constexpr size_t kMaxWarnings = 64;
  /// Adds a warning unless it is already there or the list is full (then it is counted).
  void Warn(std::string warning);

  size_t TriangleCount() const { return indices.size() / 3; }
  bool HasAlpha() const { return !alpha_slot.empty(); }
  bool IsAlphaTested(uint32_t triangle) const {
    return HasAlpha() && alpha_slot[triangle] != kOpaque;
  }
  Vec3 Vertex(uint32_t triangle, int corner) const {
    return positions[indices[3 * triangle + corner]];
  }
  /// The base colour at barycentric (u, v) of `triangle`: base_colour times its texture.
  Vec3 BaseColour(uint32_t triangle, float u, float v) const;
  Bounds3 ComputeBounds() const;
  Bounds3 TriangleBounds(uint32_t triangle) const;
  /// Bytes held by the scene (positions, indices, alpha data).
  size_t MemoryBytes() const;

  /// Whether a hit on `triangle` at barycentrics (b1, b2) counts, i.e. is not cut away by
  /// an alpha mask. b1 weights corner 1 and b2 corner 2 (Moller-Trumbore's and Embree's u, v).
  bool AlphaPasses(uint32_t triangle, float b1, float b2) const;

  /// Checks what every loader must guarantee: at least one triangle, indices in range,
  /// finite positions, consistent alpha data. The message names the first fault.
  absl::Status Validate() const;
};

}  // namespace srdh
