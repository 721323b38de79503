// The file-system seam of the scene loaders. A loader opens only what its FileSource hands
// it: the server's source is the closed set of files of one upload, the tools' source is the
// local file system. No loader calls open() on a path it read from a file.
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace srdh {

/// Limits a loader keeps while it reads one scene. Every size it computes from the input is
/// checked against these before anything of that size is allocated.
struct LoadLimits {
  /// Bytes the loader may hold at once while decoding: parsed JSON, buffers, encoded and
  /// decoded images, the scene itself. Estimated before each allocation.
  uint64_t max_load_bytes = 8ull << 30;
  /// Texels of one alpha mask (width x height), checked from the image header before decoding.
  uint64_t max_texture_texels = 1ull << 26;
  /// JSON nesting depth of a glTF document, checked before it is parsed (tinygltf 2.7
  /// recurses once per level; 15000 levels overflow the stack).
  int max_json_depth = 64;
  /// Triangles of the scene, checked as each primitive or shape is added (node instancing
  /// lets a small file name billions).
  uint64_t max_triangles = 50'000'000;
  /// The flag (and why) that max_triangles comes from, as a refusal names it.
  std::string triangle_limit_flag = "--max-triangles";
  /// Node instances a glTF scene may expand to: every path from a root to a node counts
  /// once, so a node graph that shares children (a DAG) is counted, with its triangles,
  /// before anything is expanded.
  uint64_t max_node_visits = 1'000'000;
  /// Asked between steps of a load; true stops it with CANCELLED (the server's: the call's
  /// deadline passed, the client went away, or the server is shutting down).
  std::function<bool()> cancelled;
  bool Cancelled() const { return cancelled && cancelled(); }
  /// Also keep what only shading needs: base-colour textures and their texture coordinates
  /// (Scene::colour_textures). Renderers ask for it; the server does not.
  bool shading = false;
};

/// Where a scene's files come from. Names are the source's own: relative paths inside an
/// upload, or file-system paths for local files.
class FileSource {
 public:
  virtual ~FileSource() = default;

  /// The name that `reference`, written inside the file named `referrer`, points at.
  /// INVALID_ARGUMENT naming the reference when it leaves the source (absolute, '..' above
  /// the root, a URI scheme); NOT_FOUND when it stays inside but names no file of the source.
  /// `reference` is already decoded (no %xx escapes).
  virtual absl::StatusOr<std::string> Resolve(const std::string& referrer, const std::string& reference) const = 0;

  /// The whole file, at most `max_bytes` of it (RESOURCE_EXHAUSTED beyond). Only regular
  /// files are read; symlinks, FIFOs and devices are refused without being opened for I/O.
  virtual absl::StatusOr<std::string> Read(const std::string& name, uint64_t max_bytes) const = 0;

  /// Whether a reference that does not resolve fails the load (an upload: a closed set) or
  /// only warns (local files, where a missing texture is treated as opaque).
  virtual bool Strict() const = 0;
};

/// The files of one upload: a directory the store wrote, and the list of relative paths the
/// upload's header declared. Nothing outside that list resolves, whatever the directory holds.
class UploadFileSource final : public FileSource {
 public:
  /// `root` is the directory holding the files; `files` maps relative path to declared size.
  UploadFileSource(std::string root, std::map<std::string, uint64_t> files)
      : root_(std::move(root)), files_(std::move(files)) {}

  absl::StatusOr<std::string> Resolve(const std::string& referrer, const std::string& reference) const override;
  absl::StatusOr<std::string> Read(const std::string& name, uint64_t max_bytes) const override;
  bool Strict() const override { return true; }

 private:
  std::string root_;
  std::map<std::string, uint64_t> files_;
};

/// The local file system, for srdh-tool and the tests: references resolve against the
/// referrer's directory, as the formats define them. Still refuses non-regular files.
class LocalFileSource final : public FileSource {
 public:
  absl::StatusOr<std::string> Resolve(const std::string& referrer, const std::string& reference) const override;
  absl::StatusOr<std::string> Read(const std::string& name, uint64_t max_bytes) const override;
  bool Strict() const override { return false; }
};

/// Files held in memory, with the closed-set rules of an upload: for the fuzz targets and
/// tests, and for any client that hands over bytes rather than paths.
class MemoryFileSource final : public FileSource {
 public:
  explicit MemoryFileSource(std::map<std::string, std::string> files) : files_(std::move(files)) {}
  absl::StatusOr<std::string> Resolve(const std::string& referrer, const std::string& reference) const override;
  absl::StatusOr<std::string> Read(const std::string& name, uint64_t max_bytes) const override;
  bool Strict() const override { return true; }

 private:
  std::map<std::string, std::string> files_;
};

/// Lexically normalises `reference` relative to the directory of `referrer` (both relative
/// paths with '/' separators). Fails, naming the reference, on absolute paths, URI schemes
/// (file:, http:, ...), backslashes, NUL bytes, and '..' that climbs above the root.
absl::StatusOr<std::string> NormalizeInside(const std::string& referrer, const std::string& reference);

/// Reads a regular file without following a symlink in its last component and without
/// blocking on a FIFO; at most `max_bytes`. `display` names it in messages.
absl::StatusOr<std::string> ReadRegularFile(const std::string& path, uint64_t max_bytes, const std::string& display);

/// The deepest nesting of JSON arrays and objects in `text`, stopping early once it passes
/// `limit` (strings and escapes are skipped properly).
int JsonDepth(const char* text, size_t size, int limit);

/// Checked arithmetic for sizes computed from input: false on overflow.
/// Opens `path` (O_RDONLY unless `flags` say otherwise) only if it is a regular file, never
/// blocking on the way: a FIFO or a device put in its place cannot pin the thread. -1 with
/// errno set otherwise (EINVAL: not a regular file).
int OpenRegularFile(const std::string& path, int flags = 0);

inline bool CheckedMul(uint64_t a, uint64_t b, uint64_t* out) { return !__builtin_mul_overflow(a, b, out); }
inline bool CheckedAdd(uint64_t a, uint64_t b, uint64_t* out) { return !__builtin_add_overflow(a, b, out); }

}  // namespace srdh
