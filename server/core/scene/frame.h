// The scene's frame: where its positions are stored relative to, and at what power-of-two
// scale. Chosen per scene by what the scene needs (SceneFrame::Choose), so that float
// arithmetic near the scene has the precision of a scene at the origin at unit size:
// - far from the origin (its coordinates at least kFarRatio times its extent), positions are
//   stored relative to the centre of its bounds, and each ray's origin is moved there in
//   double before tracing;
// - tiny or huge (its extent outside [2^-30, 2^60]), positions and ray directions are scaled
//   by a power of two, exactly: the products the ray/triangle tests form then stay in
//   float's normal range. A ray's t is the same in both frames.
// Every other scene keeps its coordinates as they are (the identity frame), bit for bit.
#pragma once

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

  /// Moves `rays` from world coordinates into this frame, in place. Fails, naming the ray,
  /// when a moved direction overflows float.
  absl::Status ToLocal(std::span<Ray> rays) const;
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
