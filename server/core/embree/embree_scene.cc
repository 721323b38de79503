#include "core/embree/embree_scene.h"

#include <chrono>
#include <cstring>
#include <vector>

#include "core/embree/device.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

/// Every intersect context we hand Embree starts with this: `opaque` asks the alpha filter
/// to let every hit stand (AlphaMode::kOpaque).
struct AlphaContext {
  RTCIntersectContext ctx;  // first member: Embree passes &ctx to the filters
  bool opaque = false;
};

AlphaContext MakeContext(bool opaque) {
  AlphaContext c;
  rtcInitIntersectContext(&c.ctx);
  c.opaque = opaque;
  return c;
}

/// Rejects hits that an alpha mask cuts away; used for both intersect and occluded.
void AlphaFilter(const RTCFilterFunctionNArguments* args) {
  if (reinterpret_cast<const AlphaContext*>(args->context)->opaque) return;
  const auto* scene = static_cast<const Scene*>(args->geometryUserPtr);
  for (unsigned int i = 0; i < args->N; ++i) {
    if (args->valid[i] != -1) continue;
    uint32_t prim = RTCHitN_primID(args->hit, args->N, i);
    float u = RTCHitN_u(args->hit, args->N, i);
    float v = RTCHitN_v(args->hit, args->N, i);
    if (!scene->AlphaPasses(prim, u, v)) args->valid[i] = 0;
  }
}

/// An intersect context that carries where AllHits1 records hits.
struct RecordingContext {
  AlphaContext alpha;  // first member: Embree passes &alpha.ctx to the filters
  std::vector<uint32_t>* out;
};

/// Records each hit that survived the geometry's alpha filter, then rejects it so that the
/// occlusion query continues to the next hit.
void RecordAndReject(const RTCFilterFunctionNArguments* args) {
  auto* rc = reinterpret_cast<RecordingContext*>(args->context);
  for (unsigned int i = 0; i < args->N; ++i) {
    if (args->valid[i] != -1) continue;
    rc->out->push_back(RTCHitN_primID(args->hit, args->N, i));
    args->valid[i] = 0;
  }
}

RTCRay ToRtc(const Ray& r) {
  RTCRay x;
  x.org_x = r.org.x; x.org_y = r.org.y; x.org_z = r.org.z; x.tnear = r.tmin;
  x.dir_x = r.dir.x; x.dir_y = r.dir.y; x.dir_z = r.dir.z; x.time = 0;
  x.tfar = r.tmax; x.mask = 0xffffffffu; x.id = 0; x.flags = 0;
  return x;
}

}  // namespace

absl::StatusOr<std::unique_ptr<EmbreeScene>> EmbreeScene::Create(const Scene& scene,
                                                                  const EmbreeOptions& options) {
  absl::StatusOr<RTCDevice> device = SharedEmbreeDevice();
  if (!device.ok()) return device.status();
  ClearEmbreeError();
  auto start = std::chrono::steady_clock::now();
  std::unique_ptr<EmbreeScene> out(new EmbreeScene());
  out->scene_ = rtcNewScene(*device);
  int flags = (options.robust ? RTC_SCENE_FLAG_ROBUST : 0) |
              (options.context_filter ? RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION : 0);
  rtcSetSceneFlags(out->scene_, static_cast<RTCSceneFlags>(flags));
  out->context_filter_ = options.context_filter;
  RTCGeometry geom = rtcNewGeometry(*device, RTC_GEOMETRY_TYPE_TRIANGLE);
  // Embree's own buffers: it may read 16 bytes at the last vertex, which ours lack.
  auto* v = static_cast<float*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3,
                                                        sizeof(Vec3), scene.positions.size()));
  auto* ix = static_cast<uint32_t*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                                            3 * sizeof(uint32_t), scene.TriangleCount()));
  if (!v || !ix) {
    rtcReleaseGeometry(geom);
    absl::Status s = TakeEmbreeError("rtcSetNewGeometryBuffer");
    return s.ok() ? absl::ResourceExhaustedError("Embree could not allocate the scene buffers") : s;
  }
  std::memcpy(v, scene.positions.data(), scene.positions.size() * sizeof(Vec3));
  std::memcpy(ix, scene.indices.data(), scene.indices.size() * sizeof(uint32_t));
  if (scene.HasAlpha()) {
    rtcSetGeometryUserData(geom, const_cast<Scene*>(&scene));
    rtcSetGeometryIntersectFilterFunction(geom, AlphaFilter);
    rtcSetGeometryOccludedFilterFunction(geom, AlphaFilter);
  }
  rtcCommitGeometry(geom);
  rtcAttachGeometry(out->scene_, geom);
  rtcReleaseGeometry(geom);
  rtcCommitScene(out->scene_);
  if (absl::Status s = TakeEmbreeError("rtcCommitScene"); !s.ok()) return s;
  out->build_ms_ = MsSince(start);
  return out;
}

EmbreeScene::~EmbreeScene() {
  if (scene_) rtcReleaseScene(scene_);
}

bool EmbreeScene::Occluded1(const Ray& ray) const {
  AlphaContext ac = MakeContext(false);
  RTCRay r = ToRtc(ray);
  rtcOccluded1(scene_, &ac.ctx, &r);
  return r.tfar < 0;  // Embree sets tfar to -inf on a hit
}

void EmbreeScene::Occluded(std::span<const Ray> rays, EmbreeVariant variant, uint8_t* occluded, bool opaque) const {
  AlphaContext ac = MakeContext(opaque);
  RTCIntersectContext& ctx = ac.ctx;
  switch (variant) {
    case EmbreeVariant::kOccluded1:
      for (size_t i = 0; i < rays.size(); ++i) {
        RTCRay r = ToRtc(rays[i]);
        rtcOccluded1(scene_, &ctx, &r);
        occluded[i] = r.tfar < 0;
      }
      return;
    case EmbreeVariant::kOccluded16: {
      alignas(64) RTCRay16 packet;
      alignas(64) int valid[16];
      for (size_t base = 0; base < rays.size(); base += 16) {
        size_t n = std::min<size_t>(16, rays.size() - base);
        for (size_t k = 0; k < 16; ++k) {
          valid[k] = k < n ? -1 : 0;
          const Ray& r = rays[base + (k < n ? k : 0)];
          packet.org_x[k] = r.org.x; packet.org_y[k] = r.org.y; packet.org_z[k] = r.org.z;
          packet.tnear[k] = r.tmin; packet.dir_x[k] = r.dir.x; packet.dir_y[k] = r.dir.y;
          packet.dir_z[k] = r.dir.z; packet.time[k] = 0; packet.tfar[k] = r.tmax;
          packet.mask[k] = 0xffffffffu; packet.id[k] = 0; packet.flags[k] = 0;
        }
        rtcOccluded16(valid, scene_, &ctx, &packet);
        for (size_t k = 0; k < n; ++k) occluded[base + k] = packet.tfar[k] < 0;
      }
      return;
    }
    case EmbreeVariant::kOccluded1M: {
      ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT;
      constexpr size_t kChunk = 256;
      RTCRay buf[kChunk];
      for (size_t base = 0; base < rays.size(); base += kChunk) {
        size_t n = std::min(kChunk, rays.size() - base);
        for (size_t k = 0; k < n; ++k) buf[k] = ToRtc(rays[base + k]);
        rtcOccluded1M(scene_, &ctx, buf, static_cast<unsigned int>(n), sizeof(RTCRay));
        for (size_t k = 0; k < n; ++k) occluded[base + k] = buf[k].tfar < 0;
      }
      return;
    }
  }
}

void EmbreeScene::AllHits1(const Ray& ray, std::vector<uint32_t>* out) const {
  RecordingContext rc;
  rc.alpha = MakeContext(false);
  rc.alpha.ctx.filter = RecordAndReject;
  rc.out = out;
  RTCRay r = ToRtc(ray);
  rtcOccluded1(scene_, &rc.alpha.ctx, &r);
}

Hit EmbreeScene::Intersect1(const Ray& ray) const {
  AlphaContext ac = MakeContext(false);
  RTCIntersectContext& ctx = ac.ctx;
  RTCRayHit rh;
  rh.ray = ToRtc(ray);
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
  rtcIntersect1(scene_, &ctx, &rh);
  Hit h;
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) return h;
  h.t = rh.ray.tfar;
  h.triangle = rh.hit.primID;
  h.u = rh.hit.u;
  h.v = rh.hit.v;
  return h;
}

}  // namespace srdh
