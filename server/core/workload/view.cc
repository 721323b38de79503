#include "core/workload/view.h"

#include <nlohmann/json.hpp>

#include <cmath>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"

namespace srdh {
namespace {

using nlohmann::json;

absl::StatusOr<Vec3> GetVec3(const json& o, const char* key, const std::string& where) {
  auto it = o.find(key);
  if (it == o.end() || !it->is_array() || it->size() != 3)
    return absl::InvalidArgumentError(absl::StrCat(where, ".", key, ": expected an array of 3 numbers"));
  Vec3 v;
  for (int i = 0; i < 3; ++i) {
    if (!(*it)[i].is_number())
      return absl::InvalidArgumentError(absl::StrCat(where, ".", key, "[", i, "]: not a number"));
    v[i] = (*it)[i].get<float>();
  }
  if (!IsFinite(v)) return absl::InvalidArgumentError(absl::StrCat(where, ".", key, ": not finite"));
  return v;
}

absl::StatusOr<Light> ParseLight(const json& o, const std::string& where) {
  if (!o.is_object() || !o.contains("type") || !o["type"].is_string())
    return absl::InvalidArgumentError(absl::StrCat(where, ": expected an object with a string 'type'"));
  std::string type = o["type"].get<std::string>();
  Light l;
  if (type == "point") {
    l.type = Light::Type::kPoint;
    auto p = GetVec3(o, "position", where);
    if (!p.ok()) return p.status();
    l.position = *p;
  } else if (type == "quad") {
    l.type = Light::Type::kQuad;
    auto c = GetVec3(o, "corner", where);
    auto e1 = GetVec3(o, "edge1", where);
    auto e2 = GetVec3(o, "edge2", where);
    if (!c.ok()) return c.status();
    if (!e1.ok()) return e1.status();
    if (!e2.ok()) return e2.status();
    l.corner = *c, l.edge1 = *e1, l.edge2 = *e2;
  } else if (type == "directional") {
    l.type = Light::Type::kDirectional;
    auto d = GetVec3(o, "direction", where);
    if (!d.ok()) return d.status();
    if (Length(*d) == 0) return absl::InvalidArgumentError(absl::StrCat(where, ".direction: zero"));
    l.direction = Normalize(*d);
    l.angle_deg = o.value("angle_deg", 0.0f);
  } else if (type == "environment") {
    l.type = Light::Type::kEnvironment;
  } else {
    return absl::InvalidArgumentError(absl::StrCat(where, ".type: unknown light type '", type,
                                                   "' (point, quad, directional, environment)"));
  }
  return l;
}

}  // namespace

absl::StatusOr<View> ParseView(const std::string& json_text, const std::string& what) {
  json doc = json::parse(json_text, nullptr, /*allow_exceptions=*/false);
  if (doc.is_discarded()) return absl::InvalidArgumentError(absl::StrCat(what, ": not valid JSON"));
  if (!doc.is_object() || !doc.contains("camera") || !doc["camera"].is_object())
    return absl::InvalidArgumentError(absl::StrCat(what, ": no 'camera' object"));
  const json& cam = doc["camera"];
  View view;
  std::string where = absl::StrCat(what, ": camera");
  auto eye = GetVec3(cam, "eye", where);
  auto target = GetVec3(cam, "target", where);
  if (!eye.ok()) return eye.status();
  if (!target.ok()) return target.status();
  view.camera.eye = *eye;
  view.camera.target = *target;
  view.camera.up = cam.contains("up") ? GetVec3(cam, "up", where).value_or(Vec3{0, 1, 0}) : Vec3{0, 1, 0};
  if (!cam.contains("vfov_deg") || !cam["vfov_deg"].is_number())
    return absl::InvalidArgumentError(absl::StrCat(where, ".vfov_deg: expected a number"));
  view.camera.vfov_deg = cam["vfov_deg"].get<float>();
  if (!(view.camera.vfov_deg > 0 && view.camera.vfov_deg < 180))
    return absl::InvalidArgumentError(absl::StrCat(where, ".vfov_deg: must be in (0, 180)"));
  view.camera.width = cam.value("width", 1024);
  view.camera.height = cam.value("height", 1024);
  if (Length(*target - *eye) == 0)
    return absl::InvalidArgumentError(absl::StrCat(where, ": eye and target coincide"));
  if (!doc.contains("lights") || !doc["lights"].is_array() || doc["lights"].empty())
    return absl::InvalidArgumentError(absl::StrCat(what, ": no 'lights' array"));
  for (size_t i = 0; i < doc["lights"].size(); ++i) {
    auto l = ParseLight(doc["lights"][i], absl::StrCat(what, ": lights[", i, "]"));
    if (!l.ok()) return l.status();
    view.lights.push_back(*l);
  }
  return view;
}

absl::StatusOr<View> LoadView(const std::string& path) {
  auto bytes = ReadFileBytes(path);
  if (!bytes.ok()) return bytes.status();
  return ParseView(std::string(bytes->begin(), bytes->end()), path);
}

}  // namespace srdh
