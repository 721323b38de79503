// The scene's frame: where its positions are stored relative to, and at what power-of-two
// scale. Chosen per scene by what the scene needs (SceneFrame::Choose), so that float
// arithmetic near the scene has the precision of a scene at the origin at unit size:
// - far from the origin (its coordinates at least kFarRatio times its extent), positions are
//   stored relative to the centre of its bounds, and each ray's origin is moved there in
//   double before tracing;
// - tiny (its extent below 2^-30), positions and ray directions are scaled up by a power of
//   two, exactly, to about unit size: the products the ray/triangle tests form then stay in
//   float's normal range;
// - huge (its extent above 2^60), scaled down by the least power of two that brings the
//   extent to 2^60 or less, so that its small triangles keep the precision of a scene at
//   unit scale (one far triangle does not change the answers about the rest).
// A ray's t is the same in both frames. Every other scene keeps its coordinates as they are
// (the identity frame), bit for bit.
//
// Each ray is moved into the frame in double (ToLocal), and then:
// - its direction is scaled by a power of two so that its largest component lies in [1, 2)
//   when it was below 2^-32 (and tmin, tmax by the inverse power), exactly: a direction of
//   1e-37 is traced as one of about 1, where the triangle tests' products do not underflow;
// - a ray whose origin lies beyond float's range in the frame (the world ray starts more
//   than about 2^60 scene extents away) is answered a miss when its segment passes outside
//   the scene's bounds (checked in double, with the rounding of the move as margin), and
//   refused, naming it, when it would pass through them: nothing float can trace.
#pragma once

#include <cstdint>
#include <span>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "core/geometry.h"
#include "core/ray.h"

namespace srdh {

struct Scene;

struct SceneFrame {
  /// Coordinates count as far when their magnitude is this many times the scene's extent.
  static constexpr double kFarRatio = 1024;
  double centre[3] = {0, 0, 0};  ///< subtracted (in double) from world coordinates
  int exponent = 0;              ///< then multiplied by 2^exponent
  /// The scene's bounds in this frame (set by ApplySceneFrame): what a ray from beyond
  /// float's range is checked against.
  Bounds3 local_bounds;
  std::string reason = "identity: coordinates near the origin at a normal scale";

  bool Identity() const { return exponent == 0 && centre[0] == 0 && centre[1] == 0 && centre[2] == 0; }

  struct ChooseOptions {
    /// Also store a far scene (coordinates at least kFarRatio times its extent) relative to
    /// the centre of its bounds.
    bool rebase_far = false;
  };
  /// The frame `scene` needs, from its world positions.
  static SceneFrame Choose(const Scene& scene, const ChooseOptions& options);
  static SceneFrame Choose(const Scene& scene) { return Choose(scene, ChooseOptions{}); }

  /// What ToLocal did to the rays that the answers depend on.
  struct Moves {
    /// t in world = t in the frame * 2^t_exponent[i] (a direction rescaled); empty: all 0.
    std::vector<int16_t> t_exponent;
    /// The rays answered as misses (an origin beyond float's range whose segment passes
    /// outside the scene's bounds), ascending; each is replaced by a ray that misses every tree.
    std::vector<uint32_t> misses;
  };
  /// Moves `rays` from world coordinates into this frame, in place (see above). Fails, naming
  /// the ray, when one cannot be traced in float.
  absl::Status ToLocal(std::span<Ray> rays, Moves* moves = nullptr) const;
  Vec3 PointToWorld(Vec3 local) const;
  Bounds3 BoundsToWorld(const Bounds3& local) const;
  /// One line for srdh-tool info and GetScene: the frame and why.
  std::string Describe() const;
};

/// What srdh chose to model for `scene` and why, one line each: its frame, its alpha data
/// (a scene without alpha-tested triangles runs no alpha code), its child boxes.
std::vector<std::string> DescribeSceneChoices(const Scene& scene);

/// Chooses the scene's frame and rewrites its positions into it (scene.frame says which).
void ApplySceneFrame(Scene& scene, const SceneFrame::ChooseOptions& options = {});

}  // namespace srdh
