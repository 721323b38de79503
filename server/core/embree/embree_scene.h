// The same scene in Embree's own BVH: the baseline to beat and a reference in tests.
#pragma once

#include <embree3/rtcore.h>

#include <cstdint>
#include <memory>
#include <span>
#include <vector>

#include "absl/status/statusor.h"
#include "core/rays/ray.h"
#include "core/scene/scene.h"

namespace srdh {

/// Which of Embree's occlusion entry points to use. STACK.md trap 10: the incoherent
/// stream is usually the fastest on pixel-ordered shadow rays, packets next.
enum class EmbreeVariant { kOccluded1, kOccluded16, kOccluded1M };

struct EmbreeOptions {
  bool robust = false;  ///< RTC_SCENE_FLAG_ROBUST (what the reference fixtures used)
  /// RTC_SCENE_FLAG_CONTEXT_FILTER_FUNCTION, needed by AllHits1.
  bool context_filter = false;
};

/// An Embree scene over a Scene's triangles, alpha masks applied by filter functions.
/// The Scene must outlive this object (the filters read its alpha data).
class EmbreeScene {
 public:
  static absl::StatusOr<std::unique_ptr<EmbreeScene>> Create(const Scene& scene,
                                                            const EmbreeOptions& options = {});
  ~EmbreeScene();
  EmbreeScene(const EmbreeScene&) = delete;
  EmbreeScene& operator=(const EmbreeScene&) = delete;

  /// Build time of rtcCommitScene, in ms.
  double build_ms() const { return build_ms_; }

  bool Occluded1(const Ray& ray) const;
  /// Answers `rays` into `occluded` (one byte per ray) with the chosen entry point; with
  /// `opaque`, alpha-tested triangles are solid (AlphaMode::kOpaque).
  void Occluded(std::span<const Ray> rays, EmbreeVariant variant, uint8_t* occluded, bool opaque = false) const;
  Hit Intersect1(const Ray& ray) const;
  /// Appends every triangle the ray hits in [tmin, tmax] (alpha honoured) to `out`.
  void AllHits1(const Ray& ray, std::vector<uint32_t>* out) const;
  bool has_context_filter() const { return context_filter_; }

 private:
  EmbreeScene() = default;
  RTCScene scene_ = nullptr;
  double build_ms_ = 0;
  bool context_filter_ = false;
};

}  // namespace srdh
