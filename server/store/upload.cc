#include "store/upload.h"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <filesystem>
#include <set>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"
#include "core/scene/file_source.h"
#include "core/scene/loaders.h"
#include "store/posix_file.h"

namespace srdh::service {
namespace fs = std::filesystem;

PendingUpload::~PendingUpload() {
  if (fd_ >= 0) ::close(fd_);
  std::error_code ec;
  if (!keep_) fs::remove_all(paths_.dir(), ec);  // the whole upload-N directory, not only files/
}

absl::Status PendingUpload::Begin(const std::string& main_file, std::vector<StoredFile> files, const std::string& name) {
  if (begun_) return absl::InvalidArgumentError("header: sent twice");
  begun_ = true;
  name_ = name;
  main_file_ = main_file;
  if (files.empty()) return absl::InvalidArgumentError("header.files: empty (and no raw positions)");
  if (files.size() > kMaxUploadFiles)
    return absl::InvalidArgumentError(absl::StrCat("header.files: ", files.size(), " files; an upload holds at most ", kMaxUploadFiles));
  uint64_t total = 0;
  bool has_main = false;
  std::set<std::string> seen;
  for (size_t i = 0; i < files.size(); ++i) {
    if (!SafeRelativePath(files[i].path))
      return absl::InvalidArgumentError(absl::StrCat("header.files[", i, "].path: '", files[i].path.substr(0, 200), "' must be relative, without '..'"));
    if (!seen.insert(files[i].path).second)
      return absl::InvalidArgumentError(absl::StrCat("header.files[", i, "].path: '", files[i].path, "' twice"));
    // Checked: sizes of 2^63 + 2^63 must not wrap to 0 and slip under the limit.
    if (!CheckedAdd(total, files[i].size, &total) || total > limits_.max_scene_bytes)
      return absl::ResourceExhaustedError(absl::StrCat("scene size limit: the header declares more than ", limits_.max_scene_bytes,
                                                       " bytes (--max-scene-mib ", limits_.max_scene_bytes >> 20, ") by file ", i));
    has_main |= files[i].path == main_file;
  }
  if (!has_main) return absl::InvalidArgumentError(absl::StrCat("header.main_file: '", main_file.substr(0, 200), "' is not among header.files"));
  if (!IsSceneFileName(main_file))
    return absl::InvalidArgumentError(absl::StrCat("header.main_file: '", main_file.substr(0, 200), "' is not a .gltf, .glb or .obj file"));
  files_ = std::move(files);
  return absl::OkStatus();
}

absl::Status PendingUpload::BeginRaw(std::string positions, std::string indices, const std::string& name) {
  if (begun_) return absl::InvalidArgumentError("header: sent twice");
  begun_ = raw_ = true;
  name_ = name;
  if (positions.size() + indices.size() > limits_.max_scene_bytes)
    return absl::ResourceExhaustedError(absl::StrCat("scene size limit: ", positions.size() + indices.size(), " bytes exceeds --max-scene-mib ", limits_.max_scene_bytes >> 20));
  files_ = {{kRawPositions, positions.size()}, {kRawIndices, indices.size()}};
  for (int i = 0; i < 2; ++i) {
    const std::string& data = i == 0 ? positions : indices;
    if (absl::Status s = WriteTextAtomically(paths_.File(files_[i].path), data); !s.ok()) return s;
  }
  current_ = files_.size();
  return absl::OkStatus();
}

absl::Status PendingUpload::CloseCurrent() {
  if (fd_ < 0) return absl::OkStatus();
  if (::fsync(fd_) != 0) return Errno(absl::StrCat("file '", files_[current_].path, "': fsync failed"));
  ::close(fd_);
  fd_ = -1;
  if (written_ != files_[current_].size)
    return absl::InvalidArgumentError(absl::StrCat("file '", files_[current_].path, "': ", written_, " bytes sent, header said ", files_[current_].size));
  ++current_;
  written_ = 0;
  return absl::OkStatus();
}

void PendingUpload::SkipEmptyFiles() {
  while (fd_ < 0 && current_ < files_.size() && files_[current_].size == 0) {
    fs::path p = paths_.File(files_[current_].path);
    std::error_code ec;
    fs::create_directories(p.parent_path(), ec);
    WriteFileAtomically(p.string(), {}).IgnoreError();  // a missing file fails the hash check
    ++current_;
  }
}

absl::Status PendingUpload::Append(const std::string& path, const std::string& data) {
  if (!begun_) return absl::InvalidArgumentError("the first chunk must be the header");
  if (raw_) return absl::InvalidArgumentError("a raw-triangle upload takes no file data");
  while (current_ < files_.size() && files_[current_].path != path) {
    if (fd_ >= 0) {
      if (absl::Status s = CloseCurrent(); !s.ok()) return s;
    } else if (files_[current_].size == 0) {
      SkipEmptyFiles();
    } else {
      return absl::InvalidArgumentError(absl::StrCat("data for '", path, "' but '", files_[current_].path, "' comes first"));
    }
  }
  if (current_ >= files_.size()) return absl::InvalidArgumentError(absl::StrCat("data for '", path, "', which is not (or no longer) expected"));
  if (fd_ < 0) {
    fs::path p = paths_.File(path);
    std::error_code ec;
    fs::create_directories(p.parent_path(), ec);
    fd_ = ::open(p.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_NOFOLLOW | O_CLOEXEC, 0600);
    if (fd_ < 0) return Errno(absl::StrCat("file '", path, "': cannot create"));
  }
  if (written_ + data.size() > files_[current_].size)
    return absl::InvalidArgumentError(absl::StrCat("file '", path, "': more bytes than the header's ", files_[current_].size));
  size_t done = 0;
  while (done < data.size()) {
    ssize_t w = ::write(fd_, data.data() + done, data.size() - done);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) return Errno(absl::StrCat("file '", path, "': write failed"));
    done += static_cast<size_t>(w);
  }
  written_ += data.size();
  return absl::OkStatus();
}

absl::Status PendingUpload::Finish() {
  if (!begun_) return absl::InvalidArgumentError("upload: no header");
  if (raw_) return absl::OkStatus();
  if (absl::Status s = CloseCurrent(); !s.ok()) return s;
  SkipEmptyFiles();
  if (current_ < files_.size())
    return absl::InvalidArgumentError(absl::StrCat("upload ended before file '", files_[current_].path, "' was sent"));
  return absl::OkStatus();
}

}  // namespace srdh::service
