// Shadow rays from a view: primary hits, then one shadow ray per light per pixel.
#pragma once

#include <cstdint>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/ray.h"
#include "core/workload/view.h"
#include "core/scene/scene.h"

namespace srdh {

struct ShadowRayOptions {
  int resolution = 64;  ///< square frame, resolution x resolution pixels (centres)
  uint64_t seed = 1;    ///< for the light sample of each (pixel, light)
  int threads = 0;      ///< 0: all cores
  /// Shadow rays per (pixel, light), each to its own light sample (the first is the one a
  /// single sample gives). More signal from the same primary hits, for a sparse pre-render.
  int light_samples = 1;
  /// 1: also one diffuse bounce per pixel (cosine-weighted about the primary hit's normal),
  /// and from its hit light_samples shadow rays to every light: the shadow rays a second
  /// bounce of a path tracer casts.
  int bounces = 0;
};

/// Rays in pixel order (row 0 at the top); within a pixel, by sample then light in view order,
/// then the bounce's rays the same way.
struct ShadowRaySet {
  std::vector<Ray> rays;
  std::vector<uint32_t> pixel_of_ray;  ///< y * resolution + x, for per-pixel pictures
  int resolution = 0;
  size_t primary_hits = 0;
};

/// The camera ray through the centre of pixel (x, y) of a resolution^2 frame; the
/// vertical field of view is kept for the square frame.
Ray PrimaryRay(const Camera& camera, int resolution, int x, int y);

/// The origin offset against self-intersection. The hit point p is interpolated from the
/// triangle's corners in double and rounded once. It is moved along the geometric normal
/// n, turned to the side the primary ray came from, by
///   1e-4 * (scene box diagonal)                     (the reference fixtures' offset)
/// + 2 * sum_i |n_i| * ulp(|p_i|)                     (p's rounding, which dominates far
///                                                     from the origin, e.g. at 1e7)
/// and each coordinate is then rounded one more ulp away from the surface.
Vec3 OffsetOrigin(Vec3 p, Vec3 n, float scene_diagonal);

/// The shadow ray from `origin` (offset already) with surface normal `normal` towards
/// `light`, for the sample (s, t) in [0, 1)^2 (quad: the point on the quad; directional: in
/// its cone; environment: cosine-weighted about the normal). False when there is none.
bool ShadowRayToLight(const Light& light, Vec3 origin, Vec3 normal, float s, float t, Ray* out);

/// Shoots the primary rays with the closest-hit traversal of `bvh`, then one shadow ray
/// per light for every pixel that hit something:
/// - point: to the light, tmax = distance * (1 - 1e-4);
/// - quad: to a uniform point on the quad, same tmax;
/// - directional: within its cone (angle_deg), tmax = +inf;
/// - environment: cosine-distributed about the normal, tmax = +inf.
/// Directions are unit length.
absl::StatusOr<ShadowRaySet> GenerateShadowRays(const Scene& scene, const Bvh& bvh,
                                                const View& view, const ShadowRayOptions& options);

}  // namespace srdh
