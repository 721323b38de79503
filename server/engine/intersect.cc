#include "engine/intersect.h"

#include <cmath>
#include <limits>

#include "absl/strings/str_cat.h"

#include "core/trace/trace.h"

namespace srdh::service {

IntersectResult AnswerIntersect(const SceneSnapshot& snap, std::span<const Ray> rays, int threads) {
  std::vector<Hit> found(rays.size());
  snap.sah_wide->Intersect(*snap.scene, rays, {.threads = threads}, found.data());
  size_t n = found.size();
  IntersectResult r;
  r.t.resize(n);
  r.triangle.resize(n);
  r.uv.assign(2 * n, 0.0f);
  r.normal.assign(3 * n, 0.0f);
  const Scene& scene = *snap.scene;
  for (size_t i = 0; i < n; ++i) {
    const Hit& h = found[i];
    bool valid = h.Valid();
    r.t[i] = valid ? h.t : std::numeric_limits<float>::infinity();
    r.triangle[i] = valid ? h.triangle : Hit::kNone;
    if (!valid) continue;
    r.uv[2 * i] = h.u;
    r.uv[2 * i + 1] = h.v;
    Vec3 nrm = Normalize(Cross(scene.Vertex(h.triangle, 1) - scene.Vertex(h.triangle, 0), scene.Vertex(h.triangle, 2) - scene.Vertex(h.triangle, 0)));
    r.normal[3 * i] = nrm.x, r.normal[3 * i + 1] = nrm.y, r.normal[3 * i + 2] = nrm.z;
  }
  return r;
}

absl::Status HitsToWorld(const SceneFrame::Moves& moves, IntersectResult* hits) {
  for (size_t i = 0; i < moves.t_exponent.size() && i < hits->size(); ++i) {
    if (moves.t_exponent[i] == 0 || !hits->valid(i)) continue;
    double t = std::ldexp(double{hits->t[i]}, moves.t_exponent[i]);
    if (!(t <= std::numeric_limits<float>::max()))
      return absl::InvalidArgumentError(absl::StrCat("ray ", i, ": its closest hit lies at t = ", t,
                                                     ", beyond float's range (its direction is that short): lengthen the direction"));
    hits->t[i] = static_cast<float>(t);
  }
  return absl::OkStatus();
}

void DropRays(std::span<const uint32_t> indices, std::vector<Ray>* rays) {
  if (indices.empty()) return;
  size_t out = 0, next = 0;
  for (size_t i = 0; i < rays->size(); ++i) {
    if (next < indices.size() && indices[next] == i) {
      ++next;
      continue;
    }
    (*rays)[out++] = (*rays)[i];
  }
  rays->resize(out);
}

}  // namespace srdh::service
