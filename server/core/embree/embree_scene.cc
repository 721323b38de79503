#include "core/embree/embree_scene.h"

#include <tbb/task_arena.h>
#include <emmintrin.h>

#include <algorithm>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstring>
#include <limits>
#include <new>
#include <vector>

#include "core/bvh/intersect.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/traverse.h"
#include "core/device/embree_device.h"
#include "core/util/timer.h"

namespace srdh {
namespace {

/// The interval handed to Embree is [tmin - w(tmin), tmax + w(tmax)] on the scaled ray, with
/// w(t) = kRelativeSlack t + kExtentSlack * (the scene's largest half extent); Embree's hits
/// inside [tmin + w(tmin), tmax - w(tmax)] stand without our test.
constexpr float kRelativeSlack = 0x1p-17f;
constexpr float kExtentSlack = 0x1p-16f;
/// Origins farther than this many largest half extents from the bounding box's centre (on
/// any axis) are answered by the reference tree: twice the largest extent outside the box.
constexpr float kReachHalfExtents = 5.0f;
/// Origins move back (where an interval reaches 0) only where 4 float steps of the largest
/// coordinate are at most this much of the scene's largest half extent.
constexpr float kMoveBackLimit = 0x1p-14f;
/// What Embree is given stays below this, within its FLT_LARGE (1.844e18).
constexpr float kLargest = 0x1p60f;

/// Embree's copy of each triangle is grown about its centroid so that its edges lie at least
/// this many largest half extents of the scene, plus 4 float steps of the largest coordinate
/// an origin handed to Embree can have, outside the triangle's own: beyond kEdgeMargin and the
/// rounding of either test's edge functions (a few float steps of the distance from the
/// origin, over the sine of the angle between ray and plane), so that Embree finds every
/// triangle our test accepts, at shared edges and vertices too. Growth is capped at twice the
/// size (a sliver may stay short of the margin).
constexpr double kGrowthPerHalfExtent = 0x1p-17;
constexpr double kMaxGrowth = 1.0;

/// One float step at |x|.
double Ulp(float x) {
  x = std::fabs(x);
  return static_cast<double>(std::nextafter(x, std::numeric_limits<float>::infinity()) - x);
}

/// Writes triangle `tri` grown about its centroid by `margin` (distance) at its narrowest
/// height, less `shift`, each coordinate rounded away from the centroid.
void GrowTriangle(const Scene& scene, uint32_t tri, double margin, const float* shift, float* out) {
  double p[3][3], c[3] = {0, 0, 0};
  for (int k = 0; k < 3; ++k) {
    const Vec3& v = scene.Vertex(tri, k);
    for (int a = 0; a < 3; ++a) p[k][a] = v[a], c[a] += p[k][a] / 3;
  }
  double e[3][3], longest = 0;
  for (int k = 0; k < 3; ++k) {
    double l = 0;
    for (int a = 0; a < 3; ++a) e[k][a] = p[(k + 1) % 3][a] - p[k][a], l += e[k][a] * e[k][a];
    longest = std::max(longest, std::sqrt(l));
  }
  const double nx = e[0][1] * e[2][2] - e[0][2] * e[2][1], ny = e[0][2] * e[2][0] - e[0][0] * e[2][2],
               nz = e[0][0] * e[2][1] - e[0][1] * e[2][0];
  const double twice_area = std::sqrt(nx * nx + ny * ny + nz * nz);
  // The narrowest height is 2 area / longest edge, and the centroid lies a third of it away
  // from that edge: a scale of 1 + 3 margin / height moves that edge out by `margin`.
  double grow = twice_area > 0 ? std::min(kMaxGrowth, 3 * margin * longest / twice_area) : 0;
  for (int k = 0; k < 3; ++k)
    for (int a = 0; a < 3; ++a) {
      const double centre = c[a] - shift[a], want = centre + (p[k][a] - c[a]) * (1 + grow);
      float f = static_cast<float>(want);
      if (want > centre && f < want) f = std::nextafter(f, std::numeric_limits<float>::infinity());
      if (want < centre && f > want) f = std::nextafter(f, -std::numeric_limits<float>::infinity());
      out[3 * k + a] = f;
    }
}

/// Every intersect context we hand Embree starts with this. Embree passes &ctx to the
/// filters, which find here the rays as the caller gave them (by RTCRay::id) and how a hit
/// is decided.
struct FilterContext {
  RTCIntersectContext ctx;  // first member
  const Scene* scene = nullptr;
  const Ray* rays = nullptr;  ///< rays[id] is the caller's ray of Embree's ray `id`
  bool robust = false;        ///< Precision::kRobust: the watertight test
  bool opaque = false;        ///< AlphaMode::kOpaque: every hit the test accepts stands
  /// Embree's hits at t in (inner_lo[i], inner_hi[i]), i = id - first_id, stand as Embree
  /// decided (alpha masks aside): there our test's t is surely in [tmin, tmax]. Elsewhere, and
  /// with exact_edges everywhere, our test decides.
  const float* inner_lo = nullptr;
  const float* inner_hi = nullptr;
  unsigned int first_id = 0;
  std::vector<uint32_t>* record = nullptr;  ///< AllHits1: where hits go
};

FilterContext MakeContext(const Scene* scene, const Ray* rays, Precision precision, bool opaque) {
  FilterContext c;
  rtcInitIntersectContext(&c.ctx);
  c.scene = scene;
  c.rays = rays;
  c.robust = precision == Precision::kRobust;
  c.opaque = opaque;
  return c;
}

/// Our triangle test (intersect.h) on scene triangle `prim` and the caller's ray, with the
/// ray's own tmin and tmax: exactly what our trees' leaves compute.
bool OurTest(const Scene& scene, uint32_t prim, const Ray& ray, bool robust, float* t, float* u, float* v) {
  const Vec3& a = scene.positions[scene.indices[3 * prim]];
  const Vec3& b = scene.positions[scene.indices[3 * prim + 1]];
  const Vec3& c = scene.positions[scene.indices[3 * prim + 2]];
  if (robust) {
    WatertightRay w(ray);
    return IntersectTriangleWatertight(w, a, b, c, w.tmax, t, u, v);
  }
  LeafTriangle tri{a, b, c, prim};
  RayPrecomp r(ray);
  return IntersectTriangle(tri, r, r.tmax, t, u, v);
}

/// The geometry's filter, for intersect and occluded. A candidate Embree found inside the
/// interval's inner part stands if the alpha mask keeps it at Embree's barycentrics (where it
/// has one); elsewhere only if our test accepts it on the caller's ray and the alpha mask keeps
/// it at our barycentrics.
void TestAgain(const RTCFilterFunctionNArguments* args) {
  const auto* fc = reinterpret_cast<const FilterContext*>(args->context);
  const Scene& scene = *fc->scene;
  for (unsigned int i = 0; i < args->N; ++i) {
    if (args->valid[i] != -1) continue;
    const unsigned int id = RTCRayN_id(args->ray, args->N, i);
    const float t_hit = RTCRayN_tfar(args->ray, args->N, i);  // the candidate's distance
    const uint32_t prim = RTCHitN_primID(args->hit, args->N, i);
    const unsigned int k = id - fc->first_id;
    if (t_hit > fc->inner_lo[k] && t_hit < fc->inner_hi[k]) {
      if (!fc->opaque && !scene.AlphaPasses(prim, RTCHitN_u(args->hit, args->N, i), RTCHitN_v(args->hit, args->N, i)))
        args->valid[i] = 0;
      continue;
    }
    float t, u, v;
    if (!OurTest(scene, prim, fc->rays[id], fc->robust, &t, &u, &v) || (!fc->opaque && !scene.AlphaPasses(prim, u, v)))
      args->valid[i] = 0;
  }
}

/// Records each hit that survived the geometry's filter, then rejects it so that the
/// occlusion query continues to the next hit.
void RecordAndReject(const RTCFilterFunctionNArguments* args) {
  auto* fc = reinterpret_cast<const FilterContext*>(args->context);
  for (unsigned int i = 0; i < args->N; ++i) {
    if (args->valid[i] != -1) continue;
    fc->record->push_back(RTCHitN_primID(args->hit, args->N, i));
    args->valid[i] = 0;
  }
}

/// The leaf action of the reference tree's traversals, in either precision: stop at the first
/// hit, record every hit, or keep the nearest, as our trees' leaves do.
struct ReferenceLeaf {
  enum class Mode { kAny, kAll, kNearest };
  const Bvh& bvh;
  const Scene& scene;
  WatertightRay w;
  bool robust;
  bool opaque;
  Mode mode;
  float t_max;
  std::vector<uint32_t>* out = nullptr;
  Hit best;
  float TMax() const { return t_max; }
  template <class Visit>
  bool operator()(const Node& node, const RayPrecomp& r, Visit&) {
    const LeafTriangle* tri = bvh.triangles.data() + node.offset;
    for (uint32_t i = 0; i < node.count; ++i) {
      float t, u, v;
      bool hit = robust ? IntersectTriangleWatertight(w, tri[i].v0, tri[i].v1, tri[i].v2, t_max, &t, &u, &v)
                        : IntersectTriangle(tri[i], r, t_max, &t, &u, &v);
      if (!hit || (!opaque && tri[i].AlphaTested() && !scene.AlphaPasses(tri[i].SceneId(), u, v))) continue;
      if (mode == Mode::kAny) return true;
      if (mode == Mode::kAll) {
        out->push_back(tri[i].SceneId());
      } else {
        t_max = t;
        best = {t, tri[i].SceneId(), u, v};
      }
    }
    return false;
  }
};

/// The widening of every slab and of the ray's interval in the reference tree's box tests,
/// relative to each distance: far beyond the rounding of either the slabs or the triangle
/// test's t, at any origin. (IntersectBox clips to the exact [tmin, tmax], which can cull the
/// leaf of a triangle whose computed t is exactly tmax.)
constexpr float kReferenceBoxSlack = 0x1p-10f;

float Lower(float t) { return t - kReferenceBoxSlack * std::fabs(t); }
float Upper(float t) { return t + kReferenceBoxSlack * std::fabs(t); }

/// Whether the ray may hit something in `b` (min xyz, max xyz) within [tmin, t_max], widened.
bool ReferenceBox(const float* b, const RayPrecomp& r, float t_max) {
  float lo = Lower(r.tmin), hi = Upper(t_max);
  for (int a = 0; a < 3; ++a) {
    float n = (b[3 * r.dir_neg[a] + a] - r.org[a]) * r.inv_dir[a];
    float f = (b[3 * (1 - r.dir_neg[a]) + a] - r.org[a]) * r.inv_dir[a];
    lo = MaxOrSecond(Lower(n), lo);  // 0 * inf (a ray in the slab's plane) drops the plane
    hi = MinOrSecond(Upper(f), hi);
  }
  return lo <= hi;
}

/// Any hit, every hit or the nearest on the reference tree, every triangle decided by our
/// test; no order is needed (the nearest keeps the smallest t).
ReferenceLeaf RunReference(const Bvh& bvh, const Scene& scene, const Ray& ray, Precision precision, bool opaque,
                           ReferenceLeaf::Mode mode, std::vector<uint32_t>* out, bool* any) {
  RayPrecomp r(ray);
  ReferenceLeaf leaf{bvh, scene, WatertightRay(ray), precision == Precision::kRobust, opaque, mode, r.tmax, out};
  NoTraversalVisit none;
  *any = false;
  std::vector<uint32_t> stack = {0};
  while (!stack.empty()) {
    const Node& node = bvh.nodes[stack.back()];
    const uint32_t index = stack.back();
    stack.pop_back();
    if (!ReferenceBox(node.bounds, r, leaf.TMax())) continue;
    if (!node.IsLeaf()) {
      stack.push_back(node.offset);
      stack.push_back(index + 1);
      continue;
    }
    if (leaf(node, r, none)) {
      *any = true;
      return leaf;
    }
  }
  *any = leaf.best.Valid() || (out && !out->empty());
  return leaf;
}

/// The rays Embree was not given (`ours`: indices into `rays`), answered any-hit on the
/// reference tree `ref`; without one (it could not be built) they are answered unoccluded.
void AnswerOnReference(const Bvh* ref, const Scene& scene, std::span<const Ray> rays, const std::vector<uint32_t>& ours,
                       Precision precision, bool opaque, uint8_t* occluded) {
  for (uint32_t i : ours) {
    bool any = false;
    if (ref) RunReference(*ref, scene, rays[i], precision, opaque, ReferenceLeaf::Mode::kAny, nullptr, &any);
    occluded[i] = any;
  }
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
  out->source_ = &scene;
  out->robust_ = options.robust;
  out->precision_ = options.precision;
  out->given_reference_ = options.reference;
  Bounds3 box = scene.ComputeBounds();
  float half = 0;
  for (int a = 0; a < 3; ++a) {
    out->centre_[a] = 0.5f * box.min[a] + 0.5f * box.max[a];
    // Embree's copy is moved by `shift` on the axes where the scene lies within a factor of 2
    // of its centre (a small scene far from 0): there every vertex minus the shift is exact,
    // and Embree's tests work on small numbers. Its non-robust box test, which subtracts
    // products of the origin, loses boxes of such a scene otherwise. Not for robust mode
    // without exact_edges: there Embree's own test decides inside the interval, and rounding
    // at the scene's own coordinates, as ours does, keeps its answers nearer ours.
    const bool one_side = (box.min[a] > 0 && box.max[a] <= 2 * box.min[a]) || (box.max[a] < 0 && box.min[a] >= 2 * box.max[a]);
    out->shift_[a] = one_side && (options.exact_edges || !options.robust) ? out->centre_[a] : 0.0f;
    half = std::max(half, 0.5f * (box.max[a] - box.min[a]));
  }
  out->reach_ = kReachHalfExtents * half;
  out->slack_ = kExtentSlack * half;
  float largest = 0;  // the largest origin component Embree can be given
  for (int a = 0; a < 3; ++a)
    largest = std::max({largest, std::fabs(box.min[a] - out->shift_[a]), std::fabs(box.max[a] - out->shift_[a])});
  largest += 2 * out->reach_;
  out->back_ = std::max(static_cast<float>(4 * Ulp(largest)), out->slack_);
  // Moving an origin back rounds it by up to half a float step, off the caller's line: only
  // where float steps are fine against the scene (or triangles are grown to cover it).
  out->move_back_ = options.exact_edges || out->back_ <= kMoveBackLimit * half;
  out->check_largest_ = !(largest <= 0.5f * kLargest);
  out->exact_edges_ = options.exact_edges;
  int flags = (options.robust ? RTC_SCENE_FLAG_ROBUST : 0) | (options.context_filter ? RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION : 0);
  rtcSetSceneFlags(out->scene_, static_cast<RTCSceneFlags>(flags));
  out->context_filter_ = options.context_filter;
  RTCGeometry geom = rtcNewGeometry(*device, RTC_GEOMETRY_TYPE_TRIANGLE);
  // Embree's own buffers (it may read 16 bytes at the last vertex, which ours lack): the
  // scene's vertices less the shift, or with exact_edges each triangle's own three, grown.
  const size_t n = scene.TriangleCount(), vertices = options.exact_edges ? 3 * n : scene.positions.size();
  auto* v = static_cast<float*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3,
                                                        sizeof(Vec3), vertices));
  auto* ix = static_cast<uint32_t*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                                            3 * sizeof(uint32_t), n));
  if (!v || !ix) {
    rtcReleaseGeometry(geom);
    absl::Status s = TakeEmbreeError("rtcSetNewGeometryBuffer");
    return s.ok() ? absl::ResourceExhaustedError("Embree could not allocate the scene buffers") : s;
  }
  if (options.exact_edges) {
    // Our test rounds at the scale of the caller's coordinates: the largest an origin given to
    // Embree can have.
    float ours = 0;
    for (int a = 0; a < 3; ++a) ours = std::max({ours, std::fabs(box.min[a]), std::fabs(box.max[a])});
    ours += kReachHalfExtents * half;
    const double margin = kGrowthPerHalfExtent * half + 4.0 * Ulp(ours);
    for (size_t t = 0; t < n; ++t) {
      GrowTriangle(scene, static_cast<uint32_t>(t), margin, out->shift_, v + 9 * t);
      for (int c = 0; c < 3; ++c) ix[3 * t + c] = static_cast<uint32_t>(3 * t + c);
    }
  } else {
    for (size_t i = 0; i < scene.positions.size(); ++i)
      for (int a = 0; a < 3; ++a) v[3 * i + a] = scene.positions[i][a] - out->shift_[a];  // exact (see shift_)
    std::memcpy(ix, scene.indices.data(), scene.indices.size() * sizeof(uint32_t));
  }
  rtcSetGeometryIntersectFilterFunction(geom, TestAgain);
  rtcSetGeometryOccludedFilterFunction(geom, TestAgain);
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

[[gnu::always_inline]] inline bool EmbreeScene::Query(const Ray& ray, unsigned int id, RTCRay* out, float* inner_lo, float* inner_hi) const {
  // The ray's 32 bytes are laid out as RTCRay's first 32: origin, tmin, direction, tmax.
  static_assert(offsetof(Ray, tmin) == 12 && offsetof(Ray, dir) == 16 && offsetof(Ray, tmax) == 28);
  const __m128 org_tmin = _mm_loadu_ps(&ray.org.x), dir_tmax = _mm_loadu_ps(&ray.dir.x);
  const __m128 abs_mask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  // An origin farther than reach_ from the centre on any axis goes to the reference tree.
  const __m128 off = _mm_and_ps(_mm_sub_ps(org_tmin, _mm_loadu_ps(centre_)), abs_mask);
  if ((_mm_movemask_ps(_mm_cmple_ps(off, _mm_set1_ps(reach_))) & 7) != 7) return false;
  // The largest direction component, m. Below FLT_MIN the direction is zero to both tests
  // (denormals are flushed where they run).
  const __m128 ad = _mm_and_ps(dir_tmax, abs_mask);
  const __m128 m4 = _mm_max_ps(ad, _mm_max_ps(_mm_shuffle_ps(ad, ad, _MM_SHUFFLE(3, 0, 2, 1)), _mm_shuffle_ps(ad, ad, _MM_SHUFFLE(3, 1, 0, 2))));
  const float m = _mm_cvtss_f32(m4);
  if (!(m >= std::numeric_limits<float>::min())) return false;
  // m in [2^e, 2^(e+1)) with e in [-126, 60] (ValidateRays bounds the direction by 1.844e18):
  // 2^-e and 2^e are normal floats, and multiplying by them is exact.
  const uint32_t biased = std::bit_cast<uint32_t>(m) >> 23;  // e + 127
  const float down = std::bit_cast<float>((254 - biased) << 23), up = std::bit_cast<float>(biased << 23);
  const __m128 dir = _mm_mul_ps(dir_tmax, _mm_setr_ps(down, down, down, up));  // tmax scaled in lane 3
  const float tmin = ray.tmin * up, tmax = _mm_cvtss_f32(_mm_shuffle_ps(dir, dir, _MM_SHUFFLE(3, 3, 3, 3)));
  // Embree asserts that origin and direction are within FLT_LARGE (1.844e18); t values
  // beyond 2^60 are not given to it either. No hit lies that far along a ray whose origin is
  // near the scene, but the reference tree says so.
  if (!(tmin <= kLargest)) return false;
  const float w_lo = kRelativeSlack * tmin + slack_, w_hi = kRelativeSlack * tmax + slack_;
  float lo = tmin - w_lo, back = 0;
  __m128 org = _mm_sub_ps(org_tmin, _mm_loadu_ps(shift_));
  if (!(lo > 0) && move_back_) {
    // Embree asserts tnear >= 0 and counts a hit only at t > tnear: the origin moves back
    // along the ray instead, by twice the part below 0 and at least 4 float steps of the
    // largest origin component Embree can be given (back_), so that a triangle through the
    // origin itself (t = 0) lies strictly inside Embree's interval (with exact_edges, the
    // moved origin's rounding stays within the triangles' growth).
    back = std::max(-2 * lo, back_);
    org = _mm_sub_ps(org, _mm_mul_ps(_mm_set1_ps(back), dir));
    lo = 0;
  }
  lo = std::max(lo, 0.0f);
  // org's lane 3 (tmin, less back * tmax) is replaced by tnear.
  alignas(16) float o4[4];
  _mm_store_ps(o4, org);
  if (check_largest_ && !(std::fabs(o4[0]) <= kLargest && std::fabs(o4[1]) <= kLargest && std::fabs(o4[2]) <= kLargest))
    return false;
  out->org_x = o4[0]; out->org_y = o4[1]; out->org_z = o4[2]; out->tnear = lo;
  _mm_storeu_ps(&out->dir_x, dir);
  out->time = 0;
  out->tfar = tmax + w_hi + back; out->mask = 0xffffffffu; out->id = id; out->flags = 0;
  // Embree's t of the inner part: the scaled one, plus how far the origin moved back. None
  // where the direction is below 2^-40 or above 2^40: there our test's products can underflow
  // (flushed to 0) where Embree's, on the scaled ray, do not.
  const bool ordinary = biased >= 127 - 40 && biased <= 127 + 40;
  *inner_lo = exact_edges_ || !ordinary ? std::numeric_limits<float>::infinity() : tmin + w_lo + back;
  *inner_hi = (std::isinf(tmax) ? tmax : tmax - w_hi) + back;
  return true;
}

bool EmbreeScene::AnsweredByReference(const Ray& ray) const {
  RTCRay r;
  float lo, hi;
  return !Query(ray, 0, &r, &lo, &hi);
}

const Bvh* EmbreeScene::Reference() const {
  if (given_reference_) return given_reference_.get();
  std::call_once(own_reference_once_, [this] {
    // Isolated: a worker waiting for the build must not pick up another chunk of the same
    // batch, which would wait on this once_flag inside it.
    tbb::this_task_arena::isolate([this] {
      try {
        absl::StatusOr<Bvh> bvh = BuildSahBvh(*source_);
        if (bvh.ok()) {
          own_reference_ = std::make_shared<const Bvh>(std::move(*bvh));
          own_reference_bytes_ = own_reference_->MemoryBytes();
        }
      } catch (const std::bad_alloc&) {
      }
    });
  });
  return own_reference_.get();
}

size_t EmbreeScene::OwnReferenceBytes() const { return own_reference_bytes_; }

bool EmbreeScene::Occluded1(const Ray& ray) const {
  uint8_t occ = 0;
  Occluded(std::span<const Ray>(&ray, 1), EmbreeVariant::kOccluded1, &occ);
  return occ != 0;
}

void EmbreeScene::Occluded(std::span<const Ray> rays, EmbreeVariant variant, uint8_t* occluded, bool opaque,
                           std::optional<Precision> precision_or) const {
  const Precision precision = precision_or.value_or(this->precision());
  FlushToZeroScope flush_to_zero;  // as our trees run, and as Embree wants
  FilterContext fc = MakeContext(source_, rays.data(), precision, opaque);
  RTCIntersectContext& ctx = fc.ctx;
  std::vector<uint32_t> ours;  // rays the reference tree answers
  switch (variant) {
    case EmbreeVariant::kOccluded1: {
      float lo, hi;
      fc.inner_lo = &lo, fc.inner_hi = &hi;
      for (size_t i = 0; i < rays.size(); ++i) {
        const unsigned int id = static_cast<unsigned int>(i);
        RTCRay r;
        if (!Query(rays[i], id, &r, &lo, &hi)) {
          ours.push_back(id);
          continue;
        }
        fc.first_id = id;
        rtcOccluded1(scene_, &ctx, &r);
        occluded[i] = r.tfar < 0;  // Embree sets tfar to -inf on a hit
      }
      break;
    }
    case EmbreeVariant::kOccluded16: {
      alignas(64) RTCRay16 packet;
      alignas(64) int valid[16];
      float lo[16], hi[16];
      fc.inner_lo = lo, fc.inner_hi = hi;
      for (size_t base = 0; base < rays.size(); base += 16) {
        const size_t n = std::min<size_t>(16, rays.size() - base);
        bool any = false;
        fc.first_id = static_cast<unsigned int>(base);
        for (size_t k = 0; k < 16; ++k) {
          const unsigned int id = static_cast<unsigned int>(base + k);
          RTCRay r;
          const bool embree = k < n && Query(rays[id], id, &r, &lo[k], &hi[k]);
          if (k < n && !embree) ours.push_back(id);
          // An inactive lane holds finite values and tnear > tfar, which is how Embree's packet
          // path (a stream of 16 where the CPU has no 16-wide kernel) tells inactive lanes.
          if (!embree) r = RTCRay{0, 0, 0, 1, 1, 0, 0, 0, 0, 0xffffffffu, static_cast<unsigned int>(base), 0};
          valid[k] = embree ? -1 : 0;
          any |= embree;
          packet.org_x[k] = r.org_x; packet.org_y[k] = r.org_y; packet.org_z[k] = r.org_z; packet.tnear[k] = r.tnear;
          packet.dir_x[k] = r.dir_x; packet.dir_y[k] = r.dir_y; packet.dir_z[k] = r.dir_z; packet.time[k] = 0;
          packet.tfar[k] = r.tfar; packet.mask[k] = r.mask; packet.id[k] = r.id; packet.flags[k] = 0;
        }
        if (any) rtcOccluded16(valid, scene_, &ctx, &packet);
        for (size_t k = 0; k < n; ++k)
          if (valid[k]) occluded[base + k] = packet.tfar[k] < 0;
      }
      break;
    }
    case EmbreeVariant::kOccluded1M: {
      ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_INCOHERENT;
      constexpr size_t kChunk = 256;
      RTCRay buf[kChunk];
      float lo[kChunk], hi[kChunk];
      fc.inner_lo = lo, fc.inner_hi = hi;
      for (size_t base = 0; base < rays.size(); base += kChunk) {
        const size_t n = std::min(kChunk, rays.size() - base);
        size_t m = 0;
        fc.first_id = static_cast<unsigned int>(base);
        for (size_t k = 0; k < n; ++k) {
          const unsigned int id = static_cast<unsigned int>(base + k);
          if (Query(rays[id], id, &buf[m], &lo[k], &hi[k])) ++m;
          else ours.push_back(id);
        }
        if (m) rtcOccluded1M(scene_, &ctx, buf, static_cast<unsigned int>(m), sizeof(RTCRay));
        for (size_t k = 0; k < m; ++k) occluded[buf[k].id] = buf[k].tfar < 0;
      }
      break;
    }
  }
  if (ours.empty()) return;
  AnswerOnReference(Reference(), *source_, rays, ours, precision, opaque, occluded);
}

void EmbreeScene::AllHits1(const Ray& ray, std::vector<uint32_t>* out) const {
  FlushToZeroScope flush_to_zero;
  RTCRay r;
  float lo, hi;
  if (!Query(ray, 0, &r, &lo, &hi)) {
    bool any;
    if (const Bvh* ref = Reference()) RunReference(*ref, *source_, ray, precision(), false, ReferenceLeaf::Mode::kAll, out, &any);
    return;
  }
  FilterContext fc = MakeContext(source_, &ray, precision(), false);
  lo = std::numeric_limits<float>::infinity();  // our test decides every candidate
  fc.inner_lo = &lo, fc.inner_hi = &hi;
  fc.ctx.filter = RecordAndReject;
  fc.record = out;
  rtcOccluded1(scene_, &fc.ctx, &r);
}

Hit EmbreeScene::Intersect1(const Ray& ray) const {
  FlushToZeroScope flush_to_zero;
  RTCRayHit rh;
  float lo, hi;
  if (!Query(ray, 0, &rh.ray, &lo, &hi)) {
    const Bvh* ref = Reference();
    if (!ref) return Hit{};
    bool any;
    return RunReference(*ref, *source_, ray, precision(), false, ReferenceLeaf::Mode::kNearest, nullptr, &any).best;
  }
  FilterContext fc = MakeContext(source_, &ray, precision(), false);
  lo = std::numeric_limits<float>::infinity();  // our test decides every candidate
  fc.inner_lo = &lo, fc.inner_hi = &hi;
  rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
  rh.hit.primID = RTC_INVALID_GEOMETRY_ID;
  rtcIntersect1(scene_, &fc.ctx, &rh);
  Hit h;
  if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) return h;
  // Every candidate was tested with ours (no inner part): t, u, v from it, in the caller's units.
  if (!OurTest(*source_, rh.hit.primID, ray, precision_ == Precision::kRobust, &h.t, &h.u, &h.v)) return h;
  h.triangle = rh.hit.primID;
  return h;
}

}  // namespace srdh
