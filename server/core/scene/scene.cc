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

Vec3 ColourTexture::Sample(float u, float v) const {
  if (width <= 0 || height <= 0) return {1, 1, 1};
  float x = (u - std::floor(u)) * width - 0.5f, y = (v - std::floor(v)) * height - 0.5f;
  float fx = std::floor(x), fy = std::floor(y);
  float wx = x - fx, wy = y - fy;
  auto wrap = [](int i, int n) { return ((i % n) + n) % n; };
  int x0 = wrap(static_cast<int>(fx), width), x1 = wrap(static_cast<int>(fx) + 1, width);
  int y0 = wrap(static_cast<int>(fy), height), y1 = wrap(static_cast<int>(fy) + 1, height);
  auto at = [&](int tx, int ty) {
    const float* p = &rgb[3 * (static_cast<size_t>(ty) * width + tx)];
    return Vec3{p[0], p[1], p[2]};
  };
  return (1 - wy) * ((1 - wx) * at(x0, y0) + wx * at(x1, y0)) + wy * ((1 - wx) * at(x0, y1) + wx * at(x1, y1));
}

Vec3 Scene::BaseColour(uint32_t triangle, float u, float v) const {
  Vec3 c = triangle < base_colour.size() ? base_colour[triangle] : Vec3{1, 1, 1};
  if (triangle >= colour_texture.size() || colour_texture[triangle] >= colour_textures.size()) return c;
  const std::array<float, 6>& uv = colour_uv[triangle];
  float w = 1.0f - u - v;
  Vec3 t = colour_textures[colour_texture[triangle]].Sample(w * uv[0] + u * uv[2] + v * uv[4], w * uv[1] + u * uv[3] + v * uv[5]);
  return {c.x * t.x, c.y * t.y, c.z * t.z};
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

void Scene::Warn(std::string warning) {
  for (const std::string& w : warnings)
    if (w == warning) return;
  if (warnings.size() >= kMaxWarnings) {
    ++warnings_dropped;
    return;
  }
  warnings.push_back(std::move(warning));
}

size_t Scene::MemoryBytes() const {
  size_t bytes = positions.size() * sizeof(Vec3) + indices.size() * sizeof(uint32_t) +
                 alpha_slot.size() * sizeof(uint32_t) +
                 alpha_triangles.size() * sizeof(AlphaTriangle) + base_colour.size() * sizeof(Vec3);
  for (const AlphaTexture& t : alpha_textures) bytes += t.alpha.size();
  bytes += colour_texture.size() * sizeof(uint32_t) + colour_uv.size() * sizeof(colour_uv[0]);
  for (const ColourTexture& t : colour_textures) bytes += t.rgb.size() * sizeof(float);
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

namespace {
/// Embree's FLT_LARGE: the bound ParseRays holds ray origins and directions to.
constexpr float kMaxCoordinate = 1.844e18f;
}  // namespace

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
    // Rays are held to the same bound (ParseRays): geometry beyond it lies where no ray's
    // origin may be, and one such vertex would push the scene's frame so far down that the
    // products of every ordinary triangle's tests underflow.
    for (int a = 0; a < 3; ++a)
      if (std::fabs(positions[i][a]) > kMaxCoordinate)
        return absl::InvalidArgumentError(absl::StrCat(source, ": vertex ", i, " has a coordinate beyond +-1.844e18 (", positions[i].x, ", ",
                                                       positions[i].y, ", ", positions[i].z,
                                                       "), the range ray origins and directions are held to (Embree's limit)"));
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
  if (!colour_texture.empty() && (colour_texture.size() != TriangleCount() || colour_uv.size() != TriangleCount()))
    return absl::InternalError(absl::StrCat(source, ": colour texture table size mismatch"));
  for (uint32_t t : colour_texture)
    if (t != kOpaque && t >= colour_textures.size())
      return absl::InternalError(absl::StrCat(source, ": colour texture out of range"));
  return absl::OkStatus();
}

}  // namespace srdh
