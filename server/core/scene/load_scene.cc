#include <algorithm>
#include <filesystem>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "core/scene/loaders.h"

namespace srdh {
namespace fs = std::filesystem;
namespace {

std::string LowerExtension(const fs::path& p) {
  return absl::AsciiStrToLower(p.extension().string());
}

bool IsSceneExtension(const std::string& ext) {
  return ext == ".gltf" || ext == ".glb" || ext == ".obj";
}

}  // namespace

absl::StatusOr<std::string> ResolveScenePath(const std::string& path) {
  std::error_code ec;
  fs::file_status st = fs::status(path, ec);
  if (ec || !fs::exists(st)) return absl::NotFoundError(absl::StrCat(path, ": no such file or directory"));
  if (fs::is_directory(st)) {
    std::vector<std::string> found;
    for (const auto& entry : fs::directory_iterator(path, ec)) {
      if (entry.is_regular_file() && IsSceneExtension(LowerExtension(entry.path())))
        found.push_back(entry.path().string());
    }
    std::sort(found.begin(), found.end());
    if (found.empty())
      return absl::NotFoundError(absl::StrCat(path, ": directory holds no .gltf, .glb or .obj file"));
    if (found.size() > 1)
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": directory holds several scene files (", absl::StrJoin(found, ", "),
          "); name one"));
    return found.front();
  }
  std::string ext = LowerExtension(path);
  if (!IsSceneExtension(ext))
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": unknown scene extension '", ext, "' (expected .gltf, .glb or .obj)"));
  return path;
}

absl::StatusOr<Scene> LoadScene(const std::string& path) {
  absl::StatusOr<std::string> file = ResolveScenePath(path);
  if (!file.ok()) return file.status();
  std::string ext = LowerExtension(*file);
  absl::StatusOr<Scene> scene = ext == ".obj" ? LoadObj(*file) : LoadGltf(*file);
  if (!scene.ok()) return scene.status();
  if (absl::Status s = scene->Validate(); !s.ok()) return s;
  return scene;
}

}  // namespace srdh
