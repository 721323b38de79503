// The same scene in Embree's own BVH: the baseline to beat and a reference in tests.
//
// Hits mean what they mean on our trees: our triangle test (intersect.h; FAST:
// IntersectTriangle, ROBUST: IntersectTriangleWatertight, by EmbreeOptions::precision or
// the call's) accepts t in [tmin, tmax], both ends inclusive, on the ray exactly as the caller
// gave it, in the float mode every traversal runs in (flush-to-zero). Embree's own test has
// another convention (tnear exclusive) and rounds otherwise, so each ray is handed to Embree
//  - with its direction scaled by a power of two so that its largest component lies in [1, 2),
//    tmin and tmax inversely (our test gives exactly the same answer on the scaled ray;
//    Embree, which flushes denormals to zero, sees no tiny or huge values);
//  - with its interval widened by w = 2^-17 of each end plus 2^-16 of the scene's largest
//    half extent (beyond the rounding of either test's t except within a few degrees of
//    grazing). Embree asserts tnear >= 0 and counts only t > tnear, so where the widened
//    interval reaches 0 the origin moves back along the ray instead, by at least 4 float
//    steps, and a triangle through the origin is found; not where 4 float steps of the
//    scene's coordinates exceed 2^-14 of its size (a room at 1e7: moving the origin would
//    round it off the ray), where a triangle exactly through the origin may be missed.
// The geometry's filter then decides each candidate: inside [tmin + w, tmax - w] (in Embree's
// t) Embree's hit stands, alpha masks applied at its barycentrics; nearer the ends, and for a
// direction below 2^-40 or above 2^40 (where our test's products can underflow) everywhere,
// our test decides, alpha masks at our barycentrics. So at the ends of the interval every variant
// (rtcOccluded1, rtcOccluded16, rtcOccluded1M) answers exactly as our trees' triangle test;
// which triangle a ray through a shared edge or vertex hits (or whether it slips through, as
// Embree's non-robust mode can), and FAST's kEdgeMargin outside silhouette edges, are
// Embree's own.
// With EmbreeOptions::exact_edges our test decides every candidate, and Embree holds each
// triangle grown about its centroid (edges moved out by 2^-17 of the largest half extent plus
// 4 float steps of the largest coordinate, at most to twice the size), so that Embree finds
// every triangle our test accepts: answers are exactly ours at edges and vertices too.
// With exact_edges or Embree's non-robust mode, the scene and every ray are moved by the
// scene's centre on the axes where the scene lies within a factor of 2 of it (small and far
// from 0: the vertices move exactly, and Embree's box tests do not work on large numbers).
// Rays Embree is not given, answered by our own binary tree (EmbreeOptions::reference) with
// box tests widened by 2^-10 of each distance and our triangle test: an origin more than
// twice the scene's largest extent outside its bounding box (there the rounding of origin
// minus vertex decides the test, and no candidate search in other arithmetic reproduces it),
// a direction below FLT_MIN in every component, and values above 2^60 after scaling (Embree
// asserts that origins and directions stay below 1.844e18).
// Not covered: grazing rays, where either test's rounding can exceed the margins, and (with
// exact_edges) slivers whose growth is capped.
#pragma once

#include <embree3/rtcore.h>

#include <atomic>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "core/bvh/bvh.h"
#include "core/ray.h"
#include "core/scene/scene.h"

namespace srdh {

/// Which of Embree's occlusion entry points to use. The incoherent stream is usually the
/// fastest on pixel-ordered shadow rays, packets next.
enum class EmbreeVariant { kOccluded1, kOccluded16, kOccluded1M };

struct EmbreeOptions {
  bool robust = false;  ///< RTC_SCENE_FLAG_ROBUST (what the reference fixtures used)
  /// RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION, needed by AllHits1.
  bool context_filter = false;
  /// The triangle test that decides where ours does (FAST or ROBUST, see the top of this file)
  /// when a call names none; our trees' default, whatever `robust` says of Embree's own test.
  Precision precision = Precision::kFast;
  /// Answers exactly ours at shared edges and vertices too (grown triangles, every candidate
  /// tested with our test): for tests and references, slower.
  bool exact_edges = false;
  /// Our binary tree of the same scene, for the rays Embree is not given (see above). When
  /// null, the first such ray builds one (BuildSahBvh), kept as long as this object.
  std::shared_ptr<const Bvh> reference;
};

/// An Embree scene over a Scene's triangles, alpha masks applied by filter functions.
/// The Scene must outlive this object (the filters read its triangles and alpha data).
class EmbreeScene {
 public:
  static absl::StatusOr<std::unique_ptr<EmbreeScene>> Create(const Scene& scene,
                                                            const EmbreeOptions& options = {});
  ~EmbreeScene();
  EmbreeScene(const EmbreeScene&) = delete;
  EmbreeScene& operator=(const EmbreeScene&) = delete;

  /// Build time of rtcCommitScene, in ms.
  double build_ms() const { return build_ms_; }

  /// The triangle test that decides where ours does when a call names none
  /// (EmbreeOptions::precision).
  Precision precision() const { return precision_; }

  bool Occluded1(const Ray& ray) const;
  /// Answers `rays` into `occluded` (one byte per ray) with the chosen entry point; with
  /// `opaque`, alpha-tested triangles are solid (AlphaMode::kOpaque).
  void Occluded(std::span<const Ray> rays, EmbreeVariant variant, uint8_t* occluded, bool opaque = false,
                std::optional<Precision> precision = std::nullopt) const;
  /// The nearest hit (t, u, v from our test on the triangle Embree found nearest).
  Hit Intersect1(const Ray& ray) const;
  /// Appends every triangle the ray hits in [tmin, tmax] (alpha honoured) to `out`.
  void AllHits1(const Ray& ray, std::vector<uint32_t>* out) const;
  bool has_context_filter() const { return context_filter_; }
  bool exact_edges() const { return exact_edges_; }

  /// Whether `ray` is answered by our own tree rather than handed to Embree.
  bool AnsweredByReference(const Ray& ray) const;
  /// Bytes of the reference tree this object built for itself (0 until it needed one).
  size_t OwnReferenceBytes() const;

 private:
  EmbreeScene() = default;
  /// Embree's query of `ray` (id `id`): direction and t scaled, the origin less the shift (and
  /// moved back where the widened interval reaches 0), the widened interval; and the inner
  /// part of it in Embree's t (empty with exact_edges). False: the reference tree answers.
  bool Query(const Ray& ray, unsigned int id, RTCRay* out, float* inner_lo, float* inner_hi) const;
  /// The reference tree, built on first use when none was given (null if that failed).
  const Bvh* Reference() const;

  RTCScene scene_ = nullptr;
  const Scene* source_ = nullptr;
  double build_ms_ = 0;
  bool context_filter_ = false;
  bool robust_ = false;
  Precision precision_ = Precision::kFast;
  bool exact_edges_ = false;
  float centre_[4] = {0, 0, 0, 0};  ///< (lane 3 unused: 16 bytes for one load)
  float shift_[4] = {0, 0, 0, 0};   ///< Embree's copy of the scene, and every ray, is moved by -shift_
  float reach_ = 0;  ///< origins with |org - centre| beyond this on any axis go to the reference
  float slack_ = 0;  ///< the absolute part of the interval's widening
  float back_ = 0;   ///< the least an origin moves back where the interval reaches 0
  bool check_largest_ = false;  ///< origins within reach_ may exceed what Embree takes
  bool move_back_ = false;      ///< origins move back where an interval reaches 0
  std::shared_ptr<const Bvh> given_reference_;
  mutable std::once_flag own_reference_once_;
  mutable std::shared_ptr<const Bvh> own_reference_;
  mutable std::atomic<size_t> own_reference_bytes_{0};
};

}  // namespace srdh
