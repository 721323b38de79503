#include "reference_tracer.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <utility>

namespace srdh::testing {
namespace {

constexpr double kU = 0x1p-24;  // float's unit roundoff
// Safety factor over the first-order bound below: the float tests order their operations
// differently (Moller-Trumbore forms edges and triple products, the watertight test shears),
// and each keeps a few more roundings than the model counts.
constexpr double kSafety = 8;
constexpr double kInf = std::numeric_limits<double>::infinity();

struct D3 {
  double v[3];
  double operator[](int i) const { return v[i]; }
};

D3 ToD(const Vec3& p) { return {{p.x, p.y, p.z}}; }

/// One triangle against one ray: whether a float test must hit it (certain), may hit it
/// (possible), and where.
struct Candidate {
  bool certain = false;
  bool possible = false;
  double t = 0, t_err = kInf;
  double b1 = 0, b2 = 0;    ///< barycentrics of corners 1 and 2
  double bary_err = 1;      ///< their error bound
};

struct Sheared {
  int kx, ky, kz;
  double sx, sy, sz;
  D3 org;
};

Sheared Shear(const Ray& r) {
  Sheared s;
  D3 d = ToD(r.dir);
  double ax = std::fabs(d[0]), ay = std::fabs(d[1]), az = std::fabs(d[2]);
  s.kz = ax > ay ? (ax > az ? 0 : 2) : (ay > az ? 1 : 2);
  s.kx = s.kz == 2 ? 0 : s.kz + 1;
  s.ky = s.kx == 2 ? 0 : s.kx + 1;
  if (d[s.kz] < 0) std::swap(s.kx, s.ky);
  s.sx = d[s.kx] / d[s.kz];
  s.sy = d[s.ky] / d[s.kz];
  s.sz = 1.0 / d[s.kz];
  s.org = ToD(r.org);
  return s;
}

Candidate TestTriangle(const Sheared& s, const Ray& ray, const Vec3& pa, const Vec3& pb, const Vec3& pc,
                       double margin) {
  struct P {
    double x, y, z, err, mag;
  };
  auto transform = [&](const Vec3& p) {
    D3 q = ToD(p);
    double rx = q[s.kx] - s.org[s.kx], ry = q[s.ky] - s.org[s.ky], rz = q[s.kz] - s.org[s.kz];
    P out;
    out.x = rx - s.sx * rz;
    out.y = ry - s.sy * rz;
    out.z = s.sz * rz;
    // The float subtraction from the origin, the shear's product and its subtraction each
    // round once (per coordinate, relative to what they act on).
    out.err = 4 * kU * (std::fabs(rx) + std::fabs(ry) + (std::fabs(s.sx) + std::fabs(s.sy)) * std::fabs(rz));
    out.mag = std::fabs(out.x) + std::fabs(out.y);
    return out;
  };
  const P a = transform(pa), b = transform(pb), c = transform(pc);
  const double U = c.x * b.y - c.y * b.x, V = a.x * c.y - a.y * c.x, W = b.x * a.y - b.y * a.x;
  auto edge_err = [](const P& p, const P& q) {
    return kSafety * (p.mag * q.err + q.mag * p.err + 2 * kU * p.mag * q.mag);
  };
  const double eU = edge_err(b, c), eV = edge_err(c, a), eW = edge_err(a, b);
  const double det = U + V + W;
  const double m = margin * std::fabs(det);
  Candidate out;
  bool pos_certain = U > eU && V > eV && W > eW, neg_certain = U < -eU && V < -eV && W < -eW;
  bool pos_possible = U >= -(eU + m) && V >= -(eV + m) && W >= -(eW + m);
  bool neg_possible = U <= eU + m && V <= eV + m && W <= eW + m;
  bool inside_certain = pos_certain || neg_certain, inside_possible = pos_possible || neg_possible;
  if (!inside_possible) return out;
  const double det_err = eU + eV + eW;
  double tmin = ray.tmin, tmax = ray.tmax;
  if (std::fabs(det) <= det_err) {
    // Degenerate within the bound (a zero-area triangle, or a ray in its plane): a float test
    // may compute any t, or none.
    out.possible = true;
    return out;
  }
  const double T = U * a.z + V * b.z + W * c.z;
  out.t = T / det;
  out.t_err = kSafety * (eU * std::fabs(a.z) + eV * std::fabs(b.z) + eW * std::fabs(c.z) +
                         2 * kU * (std::fabs(U * a.z) + std::fabs(V * b.z) + std::fabs(W * c.z))) / std::fabs(det) +
              det_err / std::fabs(det) * std::fabs(out.t);
  out.b1 = V / det;
  out.b2 = W / det;
  out.bary_err = det_err / std::fabs(det) + 4 * kU;
  bool t_certain = out.t - out.t_err >= tmin && out.t + out.t_err <= tmax;
  bool t_possible = out.t + out.t_err >= tmin && out.t - out.t_err <= tmax;
  out.certain = inside_certain && t_certain;
  out.possible = inside_possible && t_possible;
  return out;
}

enum class Alpha { kPasses, kFails, kEither };

/// The alpha mask's decision at the hit, or kEither when the barycentrics' error bound reaches
/// a texel whose decision differs.
Alpha AlphaAt(const Scene& scene, uint32_t triangle, const Candidate& c) {
  if (!scene.IsAlphaTested(triangle)) return Alpha::kPasses;
  const AlphaTriangle& at = scene.alpha_triangles[scene.alpha_slot[triangle]];
  const AlphaTexture& tex = scene.alpha_textures[at.texture];
  double b0 = 1 - c.b1 - c.b2;
  double u = b0 * at.uv[0][0] + c.b1 * at.uv[1][0] + c.b2 * at.uv[2][0];
  double v = b0 * at.uv[0][1] + c.b1 * at.uv[1][1] + c.b2 * at.uv[2][1];
  double span_u = 0, span_v = 0;
  for (int k = 0; k < 3; ++k) span_u += std::fabs(at.uv[k][0]), span_v += std::fabs(at.uv[k][1]);
  // Barycentric error spreads over the corners' coordinates; float interpolation rounds 4 times.
  double du = c.bary_err * span_u + 8 * kU * (std::fabs(u) + span_u);
  double dv = c.bary_err * span_v + 8 * kU * (std::fabs(v) + span_v);
  if (du * tex.width >= 1 || dv * tex.height >= 1) return Alpha::kEither;
  bool any_pass = false, any_fail = false;
  for (int i = -1; i <= 1; ++i)
    for (int j = -1; j <= 1; ++j) {
      bool passes = tex.Sample(static_cast<float>(u + i * du), static_cast<float>(v + j * dv)) * at.alpha_scale >= at.cutoff;
      (passes ? any_pass : any_fail) = true;
    }
  return any_pass && any_fail ? Alpha::kEither : any_pass ? Alpha::kPasses : Alpha::kFails;
}

}  // namespace

const char* VerdictName(Verdict v) {
  switch (v) {
    case Verdict::kFree: return "free";
    case Verdict::kOccluded: return "occluded";
    case Verdict::kAmbiguous: return "ambiguous";
  }
  return "?";
}

Verdict ReferenceOccluded(const Scene& scene, const Ray& ray, const ReferenceOptions& options) {
  const Sheared s = Shear(ray);
  bool possible = false;
  for (uint32_t t = 0; t < scene.TriangleCount(); ++t) {
    Candidate c = TestTriangle(s, ray, scene.Vertex(t, 0), scene.Vertex(t, 1), scene.Vertex(t, 2), options.edge_margin);
    if (!c.possible) continue;
    Alpha alpha = options.alpha && c.certain ? AlphaAt(scene, t, c)
                  : options.alpha && scene.IsAlphaTested(t) ? Alpha::kEither
                                                              : Alpha::kPasses;
    if (alpha == Alpha::kFails) continue;
    if (c.certain && alpha == Alpha::kPasses) return Verdict::kOccluded;
    possible = true;
  }
  return possible ? Verdict::kAmbiguous : Verdict::kFree;
}

ReferenceHit ReferenceClosestHit(const Scene& scene, const Ray& ray) {
  const Sheared s = Shear(ray);
  struct Seen {
    uint32_t triangle;
    Candidate c;
    bool certain;
  };
  std::vector<Seen> seen;
  double best = kInf, best_err = 0;
  uint32_t best_tri = 0;
  for (uint32_t t = 0; t < scene.TriangleCount(); ++t) {
    Candidate c = TestTriangle(s, ray, scene.Vertex(t, 0), scene.Vertex(t, 1), scene.Vertex(t, 2), 0);
    if (!c.possible) continue;
    Alpha alpha = c.certain ? AlphaAt(scene, t, c) : scene.IsAlphaTested(t) ? Alpha::kEither : Alpha::kPasses;
    if (alpha == Alpha::kFails) continue;
    bool certain = c.certain && alpha == Alpha::kPasses;
    seen.push_back({t, c, certain});
    if (certain && c.t < best) best = c.t, best_err = c.t_err, best_tri = t;
  }
  ReferenceHit hit;
  hit.valid = best < kInf;
  hit.t = best;
  hit.triangle = best_tri;
  for (const Seen& x : seen) {
    if (hit.valid && x.triangle == best_tri) continue;
    // Another surface the float test may pick first, at a t that is not the same.
    double lo = x.c.t - x.c.t_err;
    bool nearer = !hit.valid || lo <= best + best_err;
    bool same_t = hit.valid && std::fabs(x.c.t - best) <= 1e-4 * best && x.c.t_err <= 1e-4 * best;
    if (nearer && !same_t) hit.ambiguous = true;
  }
  return hit;
}

}  // namespace srdh::testing
