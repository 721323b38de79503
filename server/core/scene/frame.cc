#include "core/scene/frame.h"

#include <emmintrin.h>

#include <algorithm>
#include <cmath>
#include <limits>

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
  if (extent < 0x1p-30) f.exponent = -std::ilogb(extent);
  if (extent > 0x1p60) f.exponent = 59 - std::ilogb(extent);  // extent * 2^exponent in [2^59, 2^60)
  if (!f.Identity()) {
    f.reason = absl::StrFormat("%s%s%s: coordinates up to %g for an extent of %g", f.centre[0] || f.centre[1] || f.centre[2] ? "relative to the centre" : "",
                               f.exponent && (f.centre[0] || f.centre[1] || f.centre[2]) ? ", " : "",
                               f.exponent ? absl::StrCat("scaled by 2^", f.exponent) : "", magnitude, extent);
  }
  return f;
}

namespace {

/// The limit ParseRays holds world rays to (Embree's FLT_LARGE), held in the frame too.
constexpr double kLimit = 1.844e18;
/// A direction whose largest component is below this is rescaled (exactly) before tracing.
constexpr double kShortDirection = 0x1p-32;

/// Whether the segment o + t d, t in [tmin, tmax], meets `box` widened by `margin` on every
/// side, in double.
bool SegmentMeetsBox(const double o[3], const double d[3], double tmin, double tmax, const Bounds3& box, double margin) {
  for (int a = 0; a < 3; ++a) {
    const double lo = double{box.min[a]} - margin, hi = double{box.max[a]} + margin;
    if (d[a] == 0) {
      if (o[a] < lo || o[a] > hi) return false;
      continue;
    }
    double t0 = (lo - o[a]) / d[a], t1 = (hi - o[a]) / d[a];
    if (t0 > t1) std::swap(t0, t1);
    tmin = std::max(tmin, t0);
    tmax = std::min(tmax, t1);
    if (tmin > tmax) return false;
  }
  return true;
}

}  // namespace

namespace {
/// Whether ToLocal leaves every ray of an identity frame as it is: no direction too short or too
/// long for float's tests (the loop's rescaling rule), checked in one branch-free SSE2 pass
/// that keeps the shortest and the longest of the rays' largest direction components (and
/// whether any was NaN), compared in double once at the end.
bool NoneRescaled(std::span<const Ray> rays) {
  const __m128 abs_mask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  __m128 shortest = _mm_set1_ps(1), longest = _mm_set1_ps(1), nan = _mm_setzero_ps();
  for (const Ray& r : rays) {
    const __m128 m = _mm_and_ps(_mm_loadu_ps(&r.dir.x), abs_mask);
    const __m128 l = _mm_max_ss(_mm_max_ss(m, _mm_shuffle_ps(m, m, 1)), _mm_movehl_ps(m, m));
    nan = _mm_or_ps(nan, _mm_cmpunord_ps(m, m));  // before the max, which drops a NaN
    shortest = _mm_min_ss(shortest, l);
    longest = _mm_max_ss(longest, l);
  }
  const double lo = _mm_cvtss_f32(shortest), hi = _mm_cvtss_f32(longest);
  return !(_mm_movemask_ps(nan) & 7) && lo >= kShortDirection && hi <= kLimit;
}
}  // namespace

absl::Status SceneFrame::ToLocal(std::span<Ray> rays, Moves* moves) const {
  const bool identity = Identity();
  if (identity && NoneRescaled(rays)) return absl::OkStatus();  // nearly every call of nearly every scene
  const double scale = std::ldexp(1.0, exponent);  // a power of two: the products are exact (ldexp's)
  for (size_t i = 0; i < rays.size(); ++i) {
    Ray& r = rays[i];
    double o[3], d[3];
    double longest = 0;
    for (int a = 0; a < 3; ++a) {
      o[a] = (double{r.org[a]} - centre[a]) * scale;
      d[a] = double{r.dir[a]} * scale;
      longest = std::max(longest, std::fabs(d[a]));
    }
    double tmin = r.tmin, tmax = r.tmax;
    // A direction too short or (moved into a tiny scene's frame) too long for float's tests:
    // scaled to a largest component in [1, 2), and t by the inverse, both exact in double.
    int k = 0;
    if (longest < kShortDirection || longest > kLimit) k = -std::ilogb(longest);
    if (identity && k == 0) continue;  // nearly every ray of nearly every scene: untouched
    if (k != 0) {
      for (double& c : d) c = std::ldexp(c, k);
      tmin = std::ldexp(tmin, -k);
      tmax = std::ldexp(tmax, -k);
      if (moves) {
        if (moves->t_exponent.empty()) moves->t_exponent.assign(rays.size(), 0);
        moves->t_exponent[i] = static_cast<int16_t>(k);
      }
    }
    bool far = false;
    for (double c : o) far |= !(std::fabs(c) <= kLimit);
    if (far || tmin > std::numeric_limits<float>::max()) {
      // From beyond float's range: a miss when the segment passes outside the scene's bounds,
      // the move's rounding (a few ulps of the origin, in double) as margin.
      double magnitude = std::max({std::fabs(o[0]), std::fabs(o[1]), std::fabs(o[2])});
      if (SegmentMeetsBox(o, d, tmin, tmax, local_bounds, magnitude * 0x1p-48 + 1e-300))
        return absl::InvalidArgumentError(absl::StrCat("ray ", i, ": starts beyond float's range in the scene's frame (", Describe(),
                                                       ") and passes through the scene's bounds; start it nearer the scene"));
      if (!moves) return absl::InternalError("SceneFrame::ToLocal: a ray from beyond float's range, and nowhere to note its miss");
      moves->misses.push_back(static_cast<uint32_t>(i));
      // A ray that misses on every tree: from outside the bounds, pointing away, of length 0.
      for (int a = 0; a < 3; ++a) {
        r.org[a] = local_bounds.max[a] + 1;
        r.dir[a] = 1;
      }
      r.tmin = r.tmax = 0;
      continue;
    }
    for (int a = 0; a < 3; ++a) {
      r.org[a] = static_cast<float>(o[a]);
      r.dir[a] = static_cast<float>(d[a]);
    }
    r.tmin = static_cast<float>(tmin);
    r.tmax = static_cast<float>(tmax);  // may round to inf: the world tmax lies beyond float in the frame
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
  scene.frame.local_bounds = scene.ComputeBounds();
}

}  // namespace srdh
