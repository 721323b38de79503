// view.json: one camera and its lights (schema: docs/design.md, "Scenes and views").
#pragma once

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/geometry.h"

namespace srdh {

struct Camera {
  Vec3 eye, target, up;
  float vfov_deg = 45;
  int width = 1024, height = 1024;
};

struct Light {
  enum class Type { kPoint, kQuad, kDirectional, kEnvironment };
  Type type = Type::kPoint;
  Vec3 position;            ///< point
  Vec3 corner, edge1, edge2;  ///< quad: corner + s edge1 + t edge2, s, t in [0, 1]
  Vec3 direction;           ///< directional: towards the light
  float angle_deg = 0;      ///< directional: half-angle of the light's cone
};

struct View {
  Camera camera;
  std::vector<Light> lights;
};

/// Parses view.json text; the message names the field at fault. `what` names the source.
absl::StatusOr<View> ParseView(const std::string& json_text, const std::string& what);
absl::StatusOr<View> LoadView(const std::string& path);

}  // namespace srdh
