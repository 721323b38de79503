#include "core/scene/frame.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/scene/scene.h"

namespace srdh {

SceneFrame SceneFrame::Choose(const Scene& scene, const ChooseOptions& options) {
  SceneFrame f;
  Bounds3 b = scene.ComputeBounds();
  double extent = 0, magnitude = 0;
  for (int a = 0; a < 3; ++a) {
    extent = std::max(extent, double{b.max[a]} - double{b.min[a]});
    magnitude = std::max({magnitude, std::fabs(double{b.min[a]}), std::fabs(double{b.max[a]})});
  }
  if (!(extent > 0)) return f;  // one point, or nothing: nothing to gain
  if (options.rebase_far && magnitude >= kFarRatio * extent) {
    // The centre is a float, so a position minus it is (nearly always) exact in float.
    for (int a = 0; a < 3; ++a) f.centre[a] = static_cast<float>((double{b.min[a]} + double{b.max[a]}) / 2);
  }
  if (extent < 0x1p-30 || extent > 0x1p60) f.exponent = -std::ilogb(extent);
  if (!f.Identity()) {
    f.reason = absl::StrFormat("%s%s%s: coordinates up to %g for an extent of %g", f.centre[0] || f.centre[1] || f.centre[2] ? "relative to the centre" : "",
                               f.exponent && (f.centre[0] || f.centre[1] || f.centre[2]) ? ", " : "",
                               f.exponent ? absl::StrCat("scaled by 2^", f.exponent) : "", magnitude, extent);
  }
  return f;
}

absl::Status SceneFrame::ToLocal(std::span<Ray> rays) const {
  if (Identity()) return absl::OkStatus();
  const double scale = std::ldexp(1.0, exponent);  // a power of two: the products are exact (ldexp's)
  for (size_t i = 0; i < rays.size(); ++i) {
    Ray& r = rays[i];
    for (int a = 0; a < 3; ++a) {
      r.org[a] = static_cast<float>((double{r.org[a]} - centre[a]) * scale);
      r.dir[a] = static_cast<float>(double{r.dir[a]} * scale);
    }
    // The limits ParseRays holds world rays to (Embree's FLT_LARGE, a non-zero direction)
    // hold for the moved ray too.
    constexpr float kLimit = 1.844e18f;
    auto beyond = [&](const Vec3& v) { return !(std::fabs(v.x) <= kLimit && std::fabs(v.y) <= kLimit && std::fabs(v.z) <= kLimit); };
    if (beyond(r.org) || beyond(r.dir) || (r.dir.x == 0 && r.dir.y == 0 && r.dir.z == 0))
      return absl::InvalidArgumentError(absl::StrCat("ray ", i, ": beyond float's range in the scene's frame (", Describe(),
                                                     "): its direction, moved there, is zero or beyond +-1.844e18"));
  }
  return absl::OkStatus();
}

Vec3 SceneFrame::PointToWorld(Vec3 p) const {
  Vec3 out;
  for (int a = 0; a < 3; ++a) out[a] = static_cast<float>(std::ldexp(double{p[a]}, -exponent) + centre[a]);
  return out;
}

Bounds3 SceneFrame::BoundsToWorld(const Bounds3& b) const {
  if (Identity()) return b;
  Bounds3 out;
  out.Extend(PointToWorld(b.min));
  out.Extend(PointToWorld(b.max));
  return out;
}

std::string SceneFrame::Describe() const {
  if (Identity()) return reason;
  return absl::StrFormat("centre (%.9g, %.9g, %.9g), scale 2^%d; %s", centre[0], centre[1], centre[2], exponent, reason);
}

std::vector<std::string> DescribeSceneChoices(const Scene& scene) {
  std::vector<std::string> out;
  out.push_back("frame: " + scene.frame.Describe());
  size_t alpha = 0;
  for (uint32_t t = 0; t < scene.TriangleCount(); ++t) alpha += scene.IsAlphaTested(t);
  if (alpha == 0) {
    out.push_back("alpha: no alpha-tested triangle, so no texture coordinates are kept and no alpha code runs");
  } else {
    out.push_back(absl::StrCat("alpha: ", alpha, " of ", scene.TriangleCount(), " triangles alpha-tested, ", scene.alpha_textures.size(),
                               " masks; texture coordinates kept for those triangles only"));
  }
  out.push_back("child boxes: full float; quantized boxes are not implemented (the wide kernels are bound by the node chain's latency, not by box bytes)");
  return out;
}

void ApplySceneFrame(Scene& scene, const SceneFrame::ChooseOptions& options) {
  SceneFrame f = SceneFrame::Choose(scene, options);
  if (!f.Identity())
    for (Vec3& p : scene.positions)
      for (int a = 0; a < 3; ++a) p[a] = static_cast<float>(std::ldexp(double{p[a]} - f.centre[a], f.exponent));
  scene.frame = std::move(f);
}

}  // namespace srdh
