#include "core/workload/shadow_rays.h"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <cmath>
#include <numbers>

#include "absl/strings/str_cat.h"
#include "core/bvh/traverse.h"
#include "core/device/embree_device.h"
#include "core/util/hash.h"

namespace srdh {
namespace {

/// Two uniform numbers in [0, 1) for (seed, pixel, light), and a stream (0: the first light
/// sample; others: further samples and the bounce, independent of it).
void Sample2(uint64_t seed, uint32_t pixel, size_t light, float* a, float* b, uint64_t stream = 0) {
  uint64_t h = SplitMix64(seed ^ SplitMix64((uint64_t{pixel} << 8) | light));
  if (stream != 0) h = SplitMix64(h ^ SplitMix64(stream * 0x9e3779b97f4a7c15ull));
  *a = static_cast<float>(h >> 40) * 0x1p-24f;
  *b = static_cast<float>((h >> 16) & 0xffffff) * 0x1p-24f;
}

/// An orthonormal frame around unit n (Duff et al., "Building an Orthonormal Basis, Revisited").
void Frame(Vec3 n, Vec3* t, Vec3* b) {
  float sign = std::copysign(1.0f, n.z);
  float a = -1.0f / (sign + n.z);
  float c = n.x * n.y * a;
  *t = {1.0f + sign * n.x * n.x * a, sign * c, -sign * n.x};
  *b = {c, sign + n.y * n.y * a, -n.y};
}

Vec3 AroundAxis(Vec3 axis, float cos_theta, float phi) {
  Vec3 t, b;
  Frame(axis, &t, &b);
  float sin_theta = std::sqrt(std::max(0.0f, 1.0f - cos_theta * cos_theta));
  return Normalize(t * (sin_theta * std::cos(phi)) + b * (sin_theta * std::sin(phi)) + axis * cos_theta);
}

bool ShadowRayTo(const Light& light, Vec3 origin, Vec3 normal, float s, float t, Ray* out) {
  constexpr float kInf = std::numeric_limits<float>::infinity();
  constexpr float kTwoPi = 2.0f * std::numbers::pi_v<float>;
  Vec3 dir;
  float tmax = kInf;
  switch (light.type) {
    case Light::Type::kPoint:
    case Light::Type::kQuad: {
      Vec3 target = light.type == Light::Type::kPoint ? light.position
                                                      : light.corner + light.edge1 * s + light.edge2 * t;
      Vec3 to = target - origin;
      float dist = Length(to);
      if (!(dist > 0) || !std::isfinite(dist)) return false;
      dir = to * (1.0f / dist);
      tmax = dist * (1.0f - 1e-4f);
      break;
    }
    case Light::Type::kDirectional: {
      float cos_max = std::cos(light.angle_deg * std::numbers::pi_v<float> / 180.0f);
      dir = AroundAxis(light.direction, 1.0f - s * (1.0f - cos_max), kTwoPi * t);
      break;
    }
    case Light::Type::kEnvironment:
      dir = AroundAxis(normal, std::sqrt(1.0f - s), kTwoPi * t);  // cosine-weighted
      break;
  }
  *out = {origin, 0.0f, dir, tmax};
  return IsFinite(dir) && Length(dir) > 0;
}

}  // namespace

bool ShadowRayToLight(const Light& light, Vec3 origin, Vec3 normal, float s, float t, Ray* out) {
  return ShadowRayTo(light, origin, normal, s, t, out);
}

Ray PrimaryRay(const Camera& camera, int resolution, int x, int y) {
  Vec3 forward = Normalize(camera.target - camera.eye);
  Vec3 right = Normalize(Cross(forward, camera.up));
  Vec3 up = Cross(right, forward);
  float tan_half = std::tan(camera.vfov_deg * std::numbers::pi_v<float> / 360.0f);
  float sx = (2.0f * (x + 0.5f) / resolution - 1.0f) * tan_half;
  float sy = (1.0f - 2.0f * (y + 0.5f) / resolution) * tan_half;
  Vec3 dir = Normalize(forward + right * sx + up * sy);
  return {camera.eye, 0.0f, dir, std::numeric_limits<float>::infinity()};
}

Vec3 OffsetOrigin(Vec3 p, Vec3 n, float scene_diagonal) {
  float ulp_term = 0;
  for (int a = 0; a < 3; ++a) {
    float mag = std::fabs(p[a]);
    ulp_term += std::fabs(n[a]) * (std::nextafter(mag, std::numeric_limits<float>::infinity()) - mag);
  }
  float eps = 1e-4f * scene_diagonal + 2.0f * ulp_term;
  Vec3 o = p + n * eps;
  for (int a = 0; a < 3; ++a) {
    if (n[a] > 0) o[a] = std::nextafter(o[a], std::numeric_limits<float>::infinity());
    else if (n[a] < 0) o[a] = std::nextafter(o[a], -std::numeric_limits<float>::infinity());
  }
  return o;
}

absl::StatusOr<ShadowRaySet> GenerateShadowRays(const Scene& scene, const Bvh& bvh,
                                                const View& view, const ShadowRayOptions& options) {
  int res = options.resolution;
  if (res <= 0 || res > 16384)
    return absl::InvalidArgumentError(absl::StrCat("resolution ", res, " is outside 1..16384"));
  if (options.light_samples < 1 || options.light_samples > 64)
    return absl::InvalidArgumentError(absl::StrCat("light_samples ", options.light_samples, " is outside 1..64"));
  if (options.bounces < 0 || options.bounces > 1) return absl::InvalidArgumentError(absl::StrCat("bounces ", options.bounces, " is not 0 or 1"));
  float diagonal = scene.ComputeBounds().Diagonal();
  const size_t nl = view.lights.size(), ns = static_cast<size_t>(options.light_samples);
  const size_t per_hit = nl * ns, per_pixel = per_hit * (1 + options.bounces);
  size_t pixels = static_cast<size_t>(res) * res;
  // Per pixel: its rays, or dir = 0 for none; compacted afterwards.
  std::vector<Ray> slots(pixels * per_pixel, Ray{});
  std::vector<uint8_t> hit(pixels, 0);
  // The surface point and normal (facing the incoming ray) of a hit.
  auto surface = [&](const Hit& h, const Ray& in, Vec3* origin, Vec3* normal) {
    Vec3 c0 = scene.Vertex(h.triangle, 0), c1 = scene.Vertex(h.triangle, 1), c2 = scene.Vertex(h.triangle, 2);
    Vec3 p;
    for (int a = 0; a < 3; ++a) p[a] = static_cast<float>((1.0 - h.u - h.v) * c0[a] + double{h.u} * c1[a] + double{h.v} * c2[a]);
    Vec3 n = Normalize(Cross(c1 - c0, c2 - c0));
    if (Dot(n, in.dir) > 0) n = -n;
    *origin = OffsetOrigin(p, n, diagonal);
    *normal = n;
  };
  auto shadow_rays = [&](uint32_t pixel, Vec3 origin, Vec3 n, uint64_t stream0, Ray* out) {
    for (size_t k = 0; k < ns; ++k)
      for (size_t l = 0; l < nl; ++l) {
        float s, t;
        Sample2(options.seed, pixel, l, &s, &t, stream0 + k);
        Ray r;
        if (ShadowRayTo(view.lights[l], origin, n, s, t, &r)) out[k * nl + l] = r;
      }
  };
  tbb::task_arena arena(options.threads > 0 ? options.threads : tbb::task_arena::automatic);
  arena.execute([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, res), [&](const tbb::blocked_range<int>& rows) {
      FlushToZeroScope flush_to_zero;
      TraversalCounters counters;
      for (int y = rows.begin(); y < rows.end(); ++y) {
        for (int x = 0; x < res; ++x) {
          uint32_t pixel = static_cast<uint32_t>(y) * res + x;
          Ray primary = PrimaryRay(view.camera, res, x, y);
          Hit h = Intersect(bvh, scene, primary, counters);
          if (!h.Valid()) continue;
          hit[pixel] = 1;
          Vec3 origin, n;
          surface(h, primary, &origin, &n);
          shadow_rays(pixel, origin, n, 0, &slots[pixel * per_pixel]);
          if (options.bounces == 0) continue;
          float s, t;
          Sample2(options.seed, pixel, 255, &s, &t, 1000);
          Ray bounce{origin, 0.0f, AroundAxis(n, std::sqrt(1.0f - s), 2.0f * std::numbers::pi_v<float> * t),
                     std::numeric_limits<float>::infinity()};
          Hit h2 = Intersect(bvh, scene, bounce, counters);
          if (!h2.Valid()) continue;
          Vec3 origin2, n2;
          surface(h2, bounce, &origin2, &n2);
          shadow_rays(pixel, origin2, n2, 2000, &slots[pixel * per_pixel + per_hit]);
        }
      }
    });
  });
  ShadowRaySet out;
  out.resolution = res;
  for (size_t pixel = 0; pixel < pixels; ++pixel) {
    out.primary_hits += hit[pixel];
    for (size_t l = 0; l < per_pixel; ++l) {
      const Ray& r = slots[pixel * per_pixel + l];
      if (r.dir.x == 0 && r.dir.y == 0 && r.dir.z == 0) continue;
      out.rays.push_back(r);
      out.pixel_of_ray.push_back(static_cast<uint32_t>(pixel));
    }
  }
  return out;
}

}  // namespace srdh
