#include "store/scene_files.h"

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <map>

#include "absl/strings/str_cat.h"
#include "core/bvh/tree_file.h"
#include "core/rays/ray_io.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"

namespace srdh::service {

std::vector<std::string> CleanWarnings(const Scene& scene, const std::string& root) {
  std::vector<std::string> out;
  std::vector<std::string> in = scene.warnings;
  if (scene.warnings_dropped > 0) in.push_back(absl::StrCat(scene.warnings_dropped, " more warnings not kept (the first ", Scene::kMaxWarnings, " distinct ones are)"));
  for (std::string w : in) {
    for (size_t at; (at = w.find(root + "/")) != std::string::npos;) w.erase(at, root.size() + 1);
    for (size_t at; (at = w.find(root)) != std::string::npos;) w.replace(at, root.size(), "<upload>");
    if (std::find(out.begin(), out.end(), w) == out.end()) out.push_back(std::move(w));
  }
  return out;
}

UploadFileSource SourceOf(const ScenePaths& scene, const std::vector<StoredFile>& files) {
  std::map<std::string, uint64_t> set;
  for (const StoredFile& f : files) set[f.path] = f.size;
  return UploadFileSource(scene.Files(), std::move(set));
}

absl::StatusOr<Scene> LoadRaw(const ScenePaths& scene) {
  auto pos = ReadFileBytes(scene.File(kRawPositions));
  auto idx = ReadFileBytes(scene.File(kRawIndices));
  if (!pos.ok()) return pos.status();
  if (!idx.ok()) return idx.status();
  if (pos->size() % 12 != 0) return absl::InvalidArgumentError(absl::StrCat("positions: ", pos->size(), " bytes is not a whole number of float32 xyz"));
  if (idx->size() % 12 != 0) return absl::InvalidArgumentError(absl::StrCat("indices: ", idx->size(), " bytes is not a whole number of uint32 triangles"));
  Scene s;
  s.source = "raw triangles";
  s.positions.resize(pos->size() / 12);
  s.indices.resize(idx->size() / 4);
  if (!pos->empty()) std::memcpy(s.positions.data(), pos->data(), pos->size());
  if (!idx->empty()) std::memcpy(s.indices.data(), idx->data(), idx->size());
  if (absl::Status st = s.Validate(); !st.ok()) return st;
  return s;
}

void PublishStoredTreeOrAbove(SceneEntry& entry, const std::shared_ptr<SceneSnapshot>& first, bool wide_for_rays) {
  const std::string tree_path = entry.paths().SrdhTree(), &id = entry.id();
  if (std::filesystem::exists(tree_path)) {
    std::vector<Ray> rays = entry.MergedRaySet();
    absl::StatusOr<std::shared_ptr<SceneSnapshot>> next =
        WithStoredTree(*first, tree_path, id, wide_for_rays ? std::span<const Ray>(rays) : std::span<const Ray>());
    if (next.ok()) {
      ChooseAutoTree(**next, rays);
      entry.Publish(*next);
      entry.MarkBuilt();
      return;
    }
    std::fprintf(stderr, "srdh-server: scene %s: stored SRDH tree not used (rebuilt from the ray set instead): %s\n", id.c_str(),
                 std::string(next.status().message()).c_str());
  }
  if (uint64_t highest = HighestTreeVersion(tree_path); highest >= first->version) {
    auto above = std::make_shared<SceneSnapshot>(*first);
    SetVersion(*above, highest + 1);
    entry.Publish(above);
  }
}

}  // namespace srdh::service
