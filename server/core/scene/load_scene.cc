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

std::string LowerExtension(const std::string& p) {
  return absl::AsciiStrToLower(fs::path(p).extension().string());
}

}  // namespace

bool IsSceneFileName(const std::string& name) {
  std::string ext = LowerExtension(name);
  return ext == ".gltf" || ext == ".glb" || ext == ".obj";
}

absl::StatusOr<std::string> ResolveScenePath(const std::string& path) {
  std::error_code ec;
  fs::file_status st = fs::status(path, ec);
  if (ec || !fs::exists(st)) return absl::NotFoundError(absl::StrCat(path, ": no such file or directory"));
  if (fs::is_directory(st)) {
    std::vector<std::string> found;
    for (const auto& entry : fs::directory_iterator(path, ec)) {
      if (entry.is_regular_file() && IsSceneFileName(entry.path().string()))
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
  if (!IsSceneFileName(path))
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": unknown scene extension '", LowerExtension(path), "' (expected .gltf, .glb or .obj)"));
  return path;
}

absl::StatusOr<Scene> LoadScene(const FileSource& files, const std::string& name, const LoadLimits& limits) {
  if (!IsSceneFileName(name))
    return absl::InvalidArgumentError(absl::StrCat(
        name, ": unknown scene extension '", LowerExtension(name), "' (expected .gltf, .glb or .obj)"));
  absl::StatusOr<Scene> scene;
  try {
    scene = LowerExtension(name) == ".obj" ? LoadObj(files, name, limits) : LoadGltf(files, name, limits);
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(absl::StrCat(name, ": out of memory while loading"));
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": cannot load: ", e.what()));
  }
  if (!scene.ok()) return scene.status();
  if (absl::Status s = scene->Validate(); !s.ok()) return s;
  return scene;
}

absl::StatusOr<Scene> LoadScene(const std::string& path, const LoadLimits& limits) {
  absl::StatusOr<std::string> file = ResolveScenePath(path);
  if (!file.ok()) return file.status();
  return LoadScene(LocalFileSource(), *file, limits);
}

}  // namespace srdh
