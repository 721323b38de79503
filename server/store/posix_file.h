// The store's file-system helpers: errors as a client may see them, durable renames, and a
// file's stamp (how a replica notices another's write).
#pragma once

#include <cstdint>
#include <string>

#include "absl/status/status.h"

namespace srdh::service {

/// A failed system call (errno): RESOURCE_EXHAUSTED when the disk is full, INTERNAL
/// otherwise; the message names what failed as the client knows it, never a server path.
absl::Status Errno(const std::string& what);

/// fsync on a directory, so that a rename inside it is durable.
void SyncDir(const std::string& dir);

/// Writes `text` to `path` atomically (temp file, fsync, rename: core/rays/ray_io.h).
absl::Status WriteTextAtomically(const std::string& path, const std::string& text);

/// A file's modification time and size, to notice another replica's write.
struct FileStamp {
  int64_t mtime_ns = -1;
  uint64_t size = 0;
  uint64_t inode = 0, device = 0;  ///< an atomic rename gives the file a new inode
  bool operator==(const FileStamp&) const = default;
};
/// The stamp of `path`; FileStamp{} when it cannot be read.
FileStamp StampOf(const std::string& path);

}  // namespace srdh::service
