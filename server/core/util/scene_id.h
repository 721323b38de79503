// The content id of an upload, as the server makes it and any client can compute it: the
// SHA-256 of a canonical manifest, so that the id does not depend on the order in which the
// files are sent.
//
//   srdh-scene-v2\n
//   main <main file path>\n                       ("" for a raw positions/indices upload)
//   <sha256 of the file, 64 hex> <size in bytes> <path>\n    one line per file, sorted by
//                                                             path (bytewise)
//
// The id is the SHA-256 of those bytes, as 64 lowercase hex digits. Paths are the upload's
// relative paths with '/' separators, as sent in the upload header.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace srdh {

struct FileDigest {
  std::string path;
  std::string sha256;  ///< 64 lowercase hex digits of the file's bytes
  uint64_t size = 0;
};

/// The canonical manifest text above.
std::string CanonicalManifest(const std::string& main_file, std::vector<FileDigest> files);
/// Its SHA-256: the scene id.
std::string SceneIdOf(const std::string& main_file, const std::vector<FileDigest>& files);

}  // namespace srdh
