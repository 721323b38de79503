#include "core/scene/scene.h"

#include <cmath>

#include "absl/strings/str_cat.h"

namespace srdh {

float AlphaTexture::Sample(float u, float v) const {
  if (width <= 0 || height <= 0) return 1.0f;
  float fu = u - std::floor(u);
  float fv = v - std::floor(v);
  int x = std::min(width - 1, static_cast<int>(fu * width));
  int y = std::min(height - 1, static_cast<int>(fv * height));
  return alpha[static_cast<size_t>(y) * width + x] * (1.0f / 255.0f);
}

Bounds3 Scene::ComputeBounds() const {
  Bounds3 b;
  for (uint32_t i : indices) b.Extend(positions[i]);
  return b;
}

Bounds3 Scene::TriangleBounds(uint32_t triangle) const {
  Bounds3 b;
  for (int c = 0; c < 3; ++c) b.Extend(Vertex(triangle, c));
  return b;
}

size_t Scene::MemoryBytes() const {
  size_t bytes = positions.size() * sizeof(Vec3) + indices.size() * sizeof(uint32_t) +
                 alpha_slot.size() * sizeof(uint32_t) +
                 alpha_triangles.size() * sizeof(AlphaTriangle) + base_colour.size() * sizeof(Vec3);
  for (const AlphaTexture& t : alpha_textures) bytes += t.alpha.size();
  return bytes;
}

bool Scene::AlphaPasses(uint32_t triangle, float b1, float b2) const {
  if (!IsAlphaTested(triangle)) return true;
  const AlphaTriangle& a = alpha_triangles[alpha_slot[triangle]];
  float b0 = 1.0f - b1 - b2;
  float u = b0 * a.uv[0][0] + b1 * a.uv[1][0] + b2 * a.uv[2][0];
  float v = b0 * a.uv[0][1] + b1 * a.uv[1][1] + b2 * a.uv[2][1];
  return alpha_textures[a.texture].Sample(u, v) * a.alpha_scale >= a.cutoff;
}

absl::Status Scene::Validate() const {
  if (indices.empty()) return absl::InvalidArgumentError(absl::StrCat(source, ": no triangles"));
  if (indices.size() % 3 != 0)
    return absl::InvalidArgumentError(absl::StrCat(source, ": index count is not a multiple of 3"));
  if (indices.size() / 3 >= 0x7fffffffu)
    return absl::InvalidArgumentError(absl::StrCat(source, ": too many triangles"));
  for (size_t i = 0; i < positions.size(); ++i) {
    if (!IsFinite(positions[i]))
      return absl::InvalidArgumentError(absl::StrCat(
          source, ": vertex ", i, " has a NaN or infinite coordinate (", positions[i].x, ", ",
          positions[i].y, ", ", positions[i].z, ")"));
  }
  for (size_t i = 0; i < indices.size(); ++i) {
    if (indices[i] >= positions.size())
      return absl::InvalidArgumentError(absl::StrCat(source, ": triangle ", i / 3, " uses vertex ",
                                                     indices[i], " but there are only ",
                                                     positions.size(), " vertices"));
  }
  if (HasAlpha()) {
    if (alpha_slot.size() != TriangleCount())
      return absl::InternalError(absl::StrCat(source, ": alpha table size mismatch"));
    for (uint32_t s : alpha_slot) {
      if (s != kOpaque && (s >= alpha_triangles.size() ||
                           alpha_triangles[s].texture >= alpha_textures.size()))
        return absl::InternalError(absl::StrCat(source, ": alpha slot out of range"));
    }
  }
  return absl::OkStatus();
}

}  // namespace srdh
