// Shared by the libFuzzer targets: one input holds several files, split at kSeparator, named
// by the target's list (the first is the scene file). deploy/fuzz.sh makes seeds the same way.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "core/scene/file_source.h"

namespace srdh::fuzz {

inline const std::string kSeparator("\xff\x00\xff\x00--srdh-file--", 17);

inline std::map<std::string, std::string> SplitFiles(const uint8_t* data, size_t size, const std::vector<std::string>& names) {
  std::string in(reinterpret_cast<const char*>(data), size);
  std::map<std::string, std::string> files;
  size_t start = 0;
  for (size_t i = 0; i < names.size(); ++i) {
    size_t end = i + 1 < names.size() ? in.find(kSeparator, start) : std::string::npos;
    files[names[i]] = in.substr(start, end == std::string::npos ? std::string::npos : end - start);
    if (end == std::string::npos) break;
    start = end + kSeparator.size();
  }
  return files;
}

/// Limits small enough that a fuzzer's inputs cannot ask for more than its RSS limit.
inline LoadLimits FuzzLimits() {
  LoadLimits l;
  l.max_load_bytes = 256ull << 20;
  l.max_texture_texels = 1 << 20;
  l.max_triangles = 1 << 20;
  l.max_node_visits = 1 << 16;
  return l;
}

}  // namespace srdh::fuzz
