#include "store/content_hash.h"

#include <unistd.h>

#include <cerrno>

#include "absl/strings/str_cat.h"
#include "core/scene/file_source.h"
#include "core/util/scene_id.h"
#include "core/util/sha256.h"

namespace srdh::service {

absl::StatusOr<std::string> HashFiles(const ScenePaths& scene, const std::vector<StoredFile>& files, const std::string& main_file) {
  std::vector<FileDigest> digests;
  std::vector<char> buf(1 << 20);
  for (const StoredFile& f : files) {
    int fd = OpenRegularFile(scene.File(f.path));
    if (fd < 0) return absl::DataLossError(absl::StrCat(f.path, errno == EINVAL ? ": not a regular file" : ": missing"));
    Sha256 one;
    uint64_t total = 0;
    for (;;) {
      ssize_t n = ::read(fd, buf.data(), buf.size());
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) break;
      one.Update(buf.data(), static_cast<size_t>(n));
      total += static_cast<uint64_t>(n);
    }
    ::close(fd);
    if (total != f.size) return absl::DataLossError(absl::StrCat(f.path, ": ", total, " bytes, expected ", f.size));
    digests.push_back({f.path, one.HexDigest(), f.size});
  }
  return SceneIdOf(main_file, digests);
}

}  // namespace srdh::service
