#include "engine/intersect.h"

#include <limits>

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

}  // namespace srdh::service
