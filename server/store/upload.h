// An upload in progress: files stream into a private staging directory (staging/<replica>/
// upload-<n>/files/) in the order its header named them; nothing is visible until the store
// commits it (SceneStore::Commit), which renames the finished directory into place.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "core/trace/trace.h"
#include "store/layout.h"
#include "store/limits.h"
#include "store/manifest.h"

namespace srdh::service {

/// Most files in one upload.
inline constexpr size_t kMaxUploadFiles = 4096;

class PendingUpload {
 public:
  ~PendingUpload();
  PendingUpload(const PendingUpload&) = delete;
  PendingUpload& operator=(const PendingUpload&) = delete;

  /// The header: which files follow (checked against the limits first).
  absl::Status Begin(const std::string& main_file, std::vector<StoredFile> files, const std::string& name);
  absl::Status BeginRaw(std::string positions, std::string indices, const std::string& name);
  /// The scene's default precision (UploadHeader.default_precision); for content already
  /// stored, it replaces the stored default.
  void SetDefaultPrecision(std::optional<Precision> p) { precision_ = p; }
  /// The next bytes of `path`, which must be the current or the next file of the header.
  absl::Status Append(const std::string& path, const std::string& data);

  /// The end of the stream: the last file closed and every file of the header written.
  absl::Status Finish();
  /// Where it is staged: a scene's directory in shape (files/, then its manifest and SAH
  /// tree beside them), removed whole when the upload fails.
  const ScenePaths& paths() const { return paths_; }
  const std::vector<StoredFile>& files() const { return files_; }
  const std::string& name() const { return name_; }
  /// The main file; empty for a raw-triangle upload.
  std::string main_file() const { return raw_ ? std::string() : main_file_; }
  bool raw() const { return raw_; }
  std::optional<Precision> precision() const { return precision_; }
  /// The staging directory was renamed into the store: nothing is left to remove.
  void Kept() { keep_ = true; }

 private:
  friend class SceneWriter;  // the one maker of uploads (StartUpload)
  PendingUpload(ScenePaths paths, const ServerLimits& limits) : paths_(std::move(paths)), limits_(limits) {}
  absl::Status CloseCurrent();
  /// Empty files need no data chunk: creates them and moves past them.
  void SkipEmptyFiles();
  ScenePaths paths_;
  const ServerLimits& limits_;
  std::string name_, main_file_;
  std::vector<StoredFile> files_;
  size_t current_ = 0;      ///< index of the file being written
  uint64_t written_ = 0;    ///< bytes of the current file so far
  int fd_ = -1;
  bool raw_ = false, begun_ = false, keep_ = false;
  std::optional<Precision> precision_;
};

}  // namespace srdh::service
