#include "core/util/scene_id.h"

#include <algorithm>

#include "core/util/sha256.h"

namespace srdh {

std::string CanonicalManifest(const std::string& main_file, std::vector<FileDigest> files) {
  std::sort(files.begin(), files.end(), [](const FileDigest& a, const FileDigest& b) { return a.path < b.path; });
  std::string text = "srdh-scene-v2\nmain " + main_file + "\n";
  for (const FileDigest& f : files) text += f.sha256 + " " + std::to_string(f.size) + " " + f.path + "\n";
  return text;
}

std::string SceneIdOf(const std::string& main_file, const std::vector<FileDigest>& files) {
  std::string text = CanonicalManifest(main_file, files);
  Sha256 h;
  h.Update(text.data(), text.size());
  return h.HexDigest();
}

}  // namespace srdh
