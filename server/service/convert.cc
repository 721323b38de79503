#include "service/convert.h"
#include "engine/query_engine.h"

#include <filesystem>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"

namespace srdh::service {

namespace {
std::vector<std::string>& HiddenPrefixes() {
  static std::vector<std::string> prefixes;
  return prefixes;
}
}  // namespace

void HidePathsInMessages(const std::string& data_dir) {
  std::error_code ec;
  for (std::string p : {data_dir, std::filesystem::absolute(data_dir, ec).lexically_normal().string()}) {
    while (p.size() > 1 && p.back() == '/') p.pop_back();
    if (!p.empty() && p != "." ) HiddenPrefixes().push_back(p);
  }
}

grpc::Status ToGrpc(const absl::Status& s) {
  if (s.ok()) return grpc::Status::OK;
  std::string msg(s.message());
  for (const std::string& p : HiddenPrefixes())
    for (size_t at; (at = msg.find(p)) != std::string::npos;) msg.replace(at, p.size(), "<data-dir>");
  // gRPC puts the message in trailing metadata, whose hard limit turns a long message into
  // RESOURCE_EXHAUSTED "metadata size exceeds hard limit"; echoed input is cut here.
  if (msg.size() > kMaxStatusMessageBytes) msg = msg.substr(0, kMaxStatusMessageBytes) + "... (message truncated)";
  return grpc::Status(static_cast<grpc::StatusCode>(s.code()), msg);
}

absl::StatusOr<std::vector<Ray>> UnpackRays(const std::string& bytes, const char* field) {
  return ParseRays({reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size()}, field);
}

std::string PackBits(const std::vector<uint8_t>& occluded) {
  std::string bits((occluded.size() + 7) / 8, '\0');
  for (size_t i = 0; i < occluded.size(); ++i)
    if (occluded[i]) bits[i / 8] = static_cast<char>(bits[i / 8] | (1 << (i % 8)));
  return bits;
}

std::optional<Kernel> ToKernel(v1::Kernel k) {
  switch (k) {
    case v1::KERNEL_FRONT_TO_BACK: return Kernel::kFrontToBack;
    case v1::KERNEL_BACK_TO_FRONT: return Kernel::kBackToFront;
    case v1::KERNEL_LEFT_FIRST: return Kernel::kLeftFirst;
    case v1::KERNEL_RIGHT_FIRST: return Kernel::kRightFirst;
    case v1::KERNEL_RANDOM: return Kernel::kRandom;
    default: return std::nullopt;
  }
}

const char* TreeName(v1::Tree t) { return TreeIdName(static_cast<TreeId>(t)); }

void FillSceneInfo(const SceneEntry& e, v1::SceneInfo* out) {
  std::shared_ptr<const SceneSnapshot> s = e.Snapshot();
  out->set_scene_id(e.id());
  out->set_name(e.name());
  out->set_resident(true);
  out->set_memory_bytes(SnapshotBytes(*s) + e.LocalRaySetSize() * sizeof(Ray));
  out->set_triangles(s->scene->TriangleCount());
  Bounds3 b = s->scene->frame.BoundsToWorld(s->scene->ComputeBounds());
  for (int a = 0; a < 3; ++a) {
    out->mutable_bounds()->add_min(b.min[a]);
    out->mutable_bounds()->add_max(b.max[a]);
  }
  out->set_sah_build_ms(s->sah_build_ms);
  out->set_version(s->version);
  out->set_has_srdh(s->srdh != nullptr);
  out->set_ray_set_size(e.RaySetSize());
  out->set_scene_bytes(s->scene->MemoryBytes());
  out->set_tree_bytes(s->sah->MemoryBytes() + (s->srdh ? s->srdh->MemoryBytes() : 0));
  for (const std::string& w : e.warnings) out->add_warnings(w);
  for (const std::string& c : DescribeSceneChoices(*s->scene)) out->add_choices(c);
  std::optional<Precision> p = e.DefaultPrecision();
  out->set_default_precision(!p ? v1::PRECISION_DEFAULT : *p == Precision::kRobust ? v1::PRECISION_ROBUST : v1::PRECISION_FAST);
  out->add_choices(!p ? "precision: the server's --precision for queries that do not say"
                      : *p == Precision::kRobust ? "precision: robust for queries that do not say (this scene's default, set at upload)"
                                                 : "precision: fast for queries that do not say (this scene's default, set at upload)");
}

}  // namespace srdh::service

namespace srdh::service {
static_assert(static_cast<int>(TreeId::kAuto) == v1::TREE_AUTO && static_cast<int>(TreeId::kSrdh) == v1::TREE_SRDH &&
                  static_cast<int>(TreeId::kSah) == v1::TREE_SAH && static_cast<int>(TreeId::kEmbree) == v1::TREE_EMBREE,
              "TreeId mirrors srdh.v1.Tree");
}  // namespace srdh::service
