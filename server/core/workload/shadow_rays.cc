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

/// Two uniform numbers in [0, 1) for (seed, pixel, light).
void Sample2(uint64_t seed, uint32_t pixel, size_t light, float* a, float* b) {
  uint64_t h = SplitMix64(seed ^ SplitMix64((uint64_t{pixel} << 8) | light));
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
  float diagonal = scene.ComputeBounds().Diagonal();
  size_t nl = view.lights.size();
  size_t pixels = static_cast<size_t>(res) * res;
  // Per pixel and light: the ray, or dir = 0 for none; compacted afterwards.
  std::vector<Ray> slots(pixels * nl, Ray{});
  std::vector<uint8_t> hit(pixels, 0);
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
          Vec3 c0 = scene.Vertex(h.triangle, 0), c1 = scene.Vertex(h.triangle, 1), c2 = scene.Vertex(h.triangle, 2);
          Vec3 p;
          for (int a = 0; a < 3; ++a)
            p[a] = static_cast<float>((1.0 - h.u - h.v) * c0[a] + double{h.u} * c1[a] + double{h.v} * c2[a]);
          Vec3 n = Normalize(Cross(c1 - c0, c2 - c0));
          if (Dot(n, primary.dir) > 0) n = -n;
          Vec3 origin = OffsetOrigin(p, n, diagonal);
          for (size_t l = 0; l < nl; ++l) {
            float s, t;
            Sample2(options.seed, pixel, l, &s, &t);
            Ray r;
            if (ShadowRayTo(view.lights[l], origin, n, s, t, &r)) slots[pixel * nl + l] = r;
          }
        }
      }
    });
  });
  ShadowRaySet out;
  out.resolution = res;
  for (size_t pixel = 0; pixel < pixels; ++pixel) {
    out.primary_hits += hit[pixel];
    for (size_t l = 0; l < nl; ++l) {
      const Ray& r = slots[pixel * nl + l];
      if (r.dir.x == 0 && r.dir.y == 0 && r.dir.z == 0) continue;
      out.rays.push_back(r);
      out.pixel_of_ray.push_back(static_cast<uint32_t>(pixel));
    }
  }
  return out;
}

}  // namespace srdh
