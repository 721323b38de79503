#include "core/bvh/tree_file.h"
#include "core/bvh/traverse.h"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <vector>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "core/rays/ray_io.h"
#include "core/scene/file_source.h"
#include "core/util/sha256.h"

namespace srdh {
namespace {

constexpr char kMagic1[8] = {'S', 'R', 'D', 'H', 'T', 'R', 'E', '1'};
constexpr char kMagic[8] = {'S', 'R', 'D', 'H', 'T', 'R', 'E', '2'};
constexpr uint32_t kFormat1 = 1, kFormat = 2;
constexpr size_t kDigest = 64;  // SHA-256 as hex digits
constexpr uint64_t kNoVersion = ~uint64_t{0};

/// Format 1's whole header; format 2's, before its checksum.
struct Fields {
  char magic[8];
  uint32_t format;
  uint32_t sah_kernel;
  uint64_t version;
  uint64_t nodes;
  uint64_t triangles;
  int32_t depth;
  uint32_t zero;
  char scene_id[64];
};
static_assert(sizeof(Fields) == 112);

struct Header {
  Fields f;
  char digest[kDigest];  ///< SHA-256 of `f`
};
static_assert(sizeof(Header) == 176);

std::string Digest(const void* data, size_t size) {
  Sha256 h;
  h.Update(data, size);
  return h.HexDigest();
}

bool IsFormat1(const Fields& f) { return std::memcmp(f.magic, kMagic1, sizeof kMagic1) == 0 && f.format == kFormat1; }

absl::Status CheckVersion(uint64_t v) {
  if (v == 0 || v == kNoVersion) return absl::DataLossError(absl::StrCat("tree file: version ", v, " is not a tree's"));
  return absl::OkStatus();
}

/// A format 2 header, its checksum and version checked.
absl::Status CheckHeader(const Header& h) {
  if (IsFormat1(h.f))
    return absl::DataLossError("tree file: format 1, written before its header was checksummed: refused (the tree is rebuilt)");
  if (std::memcmp(h.f.magic, kMagic, sizeof kMagic) != 0 || h.f.format != kFormat) return absl::DataLossError("tree file: not an srdh tree (format 2)");
  if (std::string(h.digest, kDigest) != Digest(&h.f, sizeof h.f))
    return absl::DataLossError("tree file: header checksum mismatch (its version and sizes cannot be trusted)");
  return CheckVersion(h.f.version);
}

/// The first `size` bytes of `path`; NOT_FOUND without a file, DATA_LOSS when shorter.
absl::StatusOr<std::string> ReadPrefix(const std::string& path, size_t size) {
  int fd = OpenRegularFile(path);  // never blocks: a FIFO in its place is refused
  if (fd < 0 && errno == EINVAL) return absl::DataLossError("tree file: not a regular file");
  if (fd < 0) return absl::NotFoundError("tree file: none");
  std::string out(size, '\0');
  ssize_t n = ::pread(fd, out.data(), size, 0);
  ::close(fd);
  if (n < 0) return absl::DataLossError("tree file: unreadable");
  out.resize(static_cast<size_t>(n));
  return out;
}

constexpr absl::string_view kRecordTag = "srdh-tree-version";

}  // namespace

std::vector<uint8_t> EncodeTreeFile(const Bvh& tree, uint64_t version, Kernel sah_kernel, const std::string& scene_id) {
  Header h{};
  std::memcpy(h.f.magic, kMagic, sizeof kMagic);
  h.f.format = kFormat;
  h.f.sah_kernel = static_cast<uint32_t>(sah_kernel);
  h.f.version = version;
  h.f.nodes = tree.nodes.size();
  h.f.triangles = tree.triangles.size();
  h.f.depth = tree.depth;
  std::memcpy(h.f.scene_id, scene_id.data(), std::min<size_t>(scene_id.size(), sizeof h.f.scene_id));
  std::string header_digest = Digest(&h.f, sizeof h.f);
  std::memcpy(h.digest, header_digest.data(), kDigest);
  std::vector<uint8_t> out(sizeof h + tree.nodes.size() * sizeof(Node) + tree.triangles.size() * 4);
  uint8_t* p = out.data();
  std::memcpy(p, &h, sizeof h);
  p += sizeof h;
  std::memcpy(p, tree.nodes.data(), tree.nodes.size() * sizeof(Node));
  p += tree.nodes.size() * sizeof(Node);
  for (const LeafTriangle& t : tree.triangles) {
    uint32_t id = t.id;  // the scene id with its alpha bit
    std::memcpy(p, &id, 4);
    p += 4;
  }
  std::string digest = Digest(out.data(), out.size());
  out.insert(out.end(), digest.begin(), digest.end());
  return out;
}

absl::Status WriteTreeFile(const std::string& path, const Bvh& tree, uint64_t version, Kernel sah_kernel,
                           const std::string& scene_id) {
  if (absl::Status v = CheckVersion(version); !v.ok()) return absl::InvalidArgumentError(v.message());
  return WriteFileAtomically(path, EncodeTreeFile(tree, version, sah_kernel, scene_id));
}

absl::StatusOr<uint64_t> ReadTreeFileVersion(const std::string& path) {
  absl::StatusOr<std::string> prefix = ReadPrefix(path, sizeof(Header));
  if (!prefix.ok()) return prefix.status();
  Header h{};
  std::memcpy(&h, prefix->data(), std::min(prefix->size(), sizeof h));
  if (prefix->size() >= sizeof(Fields) && IsFormat1(h.f)) return CheckHeader(h);
  if (prefix->size() < sizeof h) return absl::DataLossError("tree file: truncated (no header)");
  if (absl::Status s = CheckHeader(h); !s.ok()) return s;
  return h.f.version;
}

absl::StatusOr<uint64_t> RecoverTreeFileVersion(const std::string& path) {
  absl::StatusOr<std::string> prefix = ReadPrefix(path, sizeof(Fields));
  if (!prefix.ok()) return prefix.status();
  Fields f{};
  std::memcpy(&f, prefix->data(), std::min(prefix->size(), sizeof f));
  if (prefix->size() < sizeof f || !IsFormat1(f)) return ReadTreeFileVersion(path);
  // Format 1: the whole file's checksum is what covers its header.
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes(path);
  if (!bytes.ok()) return bytes.status();
  const std::vector<uint8_t>& b = *bytes;
  if (b.size() < sizeof f + kDigest || f.nodes > b.size() || f.triangles > b.size() ||
      b.size() != sizeof f + f.nodes * sizeof(Node) + f.triangles * 4 + kDigest)
    return absl::DataLossError("tree file: format 1, truncated or oversized");
  if (std::string(reinterpret_cast<const char*>(b.data()) + b.size() - kDigest, kDigest) != Digest(b.data(), b.size() - kDigest))
    return absl::DataLossError("tree file: format 1, checksum mismatch");
  if (absl::Status v = CheckVersion(f.version); !v.ok()) return v;
  return f.version;
}

absl::StatusOr<StoredTree> ReadTreeFile(const std::string& path, const Scene& scene, const std::string& scene_id) {
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes(path);
  if (!bytes.ok()) return bytes.status();
  return DecodeTreeFile(*bytes, scene, scene_id);
}

absl::StatusOr<StoredTree> DecodeTreeFile(std::span<const uint8_t> b, const Scene& scene, const std::string& scene_id) {
  Header h{};
  if (b.size() >= sizeof(Fields)) {
    std::memcpy(&h.f, b.data(), sizeof h.f);
    if (IsFormat1(h.f)) return CheckHeader(h);
  }
  if (b.size() < sizeof(Header) + kDigest) return absl::DataLossError("tree file: truncated (no header)");
  std::memcpy(&h, b.data(), sizeof h);
  if (absl::Status s = CheckHeader(h); !s.ok()) return s;
  // Sizes are checked against the scene before anything is allocated: a tree has at most
  // 2n - 1 nodes and, without duplicates, n leaf triangles.
  const uint64_t n = scene.TriangleCount();
  if (h.f.triangles != n || h.f.nodes == 0 || h.f.nodes > 2 * n) return absl::DataLossError("tree file: its sizes do not fit this scene");
  if (b.size() != sizeof h + h.f.nodes * sizeof(Node) + h.f.triangles * 4 + kDigest) return absl::DataLossError("tree file: truncated or oversized");
  if (std::string(reinterpret_cast<const char*>(b.data()) + b.size() - kDigest, kDigest) != Digest(b.data(), b.size() - kDigest))
    return absl::DataLossError("tree file: checksum mismatch");
  if (std::string(h.f.scene_id, sizeof h.f.scene_id) != scene_id.substr(0, sizeof h.f.scene_id)) return absl::DataLossError("tree file: for another scene");
  if (h.f.sah_kernel > static_cast<uint32_t>(Kernel::kBackToFront)) return absl::DataLossError("tree file: unknown SAH order");
  StoredTree out;
  out.version = h.f.version;
  out.sah_kernel = static_cast<Kernel>(h.f.sah_kernel);
  out.bvh.depth = h.f.depth;
  out.bvh.nodes.resize(h.f.nodes);
  std::memcpy(out.bvh.nodes.data(), b.data() + sizeof h, h.f.nodes * sizeof(Node));
  out.bvh.triangles.reserve(h.f.triangles);
  const uint8_t* ids = b.data() + sizeof h + h.f.nodes * sizeof(Node);
  for (uint64_t i = 0; i < h.f.triangles; ++i) {
    uint32_t id;
    std::memcpy(&id, ids + 4 * i, 4);
    if ((id & ~LeafTriangle::kAlphaBit) >= n) return absl::DataLossError(absl::StrCat("tree file: leaf triangle ", i, " names triangle ", id));
    out.bvh.triangles.push_back(MakeLeafTriangle(scene, id & ~LeafTriangle::kAlphaBit));  // vertices from the scene
  }
  for (const Node& node : out.bvh.nodes)
    if (!node.IsLeaf() && node.order > static_cast<uint8_t>(Kernel::kBackToFront)) return absl::DataLossError("tree file: a node's order is unknown");
  if (absl::Status s = ValidateBvh(out.bvh, scene); !s.ok()) return absl::DataLossError(absl::StrCat("tree file: ", s.message()));
  // The traversals' stacks hold kMaxTreeDepth levels: a deeper tree is never traversed.
  if (out.bvh.depth > kMaxTreeDepth) return absl::DataLossError(absl::StrCat("tree file: depth ", out.bvh.depth, " is over the traversal's ", kMaxTreeDepth));
  return out;
}

std::string TreeVersionRecordPath(const std::string& tree_path) { return tree_path + ".version"; }

absl::Status WriteTreeVersionRecord(const std::string& tree_path, uint64_t version) {
  if (absl::Status v = CheckVersion(version); !v.ok()) return absl::InvalidArgumentError(v.message());
  std::string body = absl::StrCat(kRecordTag, " ", version);
  std::string text = absl::StrCat(body, " ", Digest(body.data(), body.size()), "\n");
  return WriteFileAtomically(TreeVersionRecordPath(tree_path), {reinterpret_cast<const uint8_t*>(text.data()), text.size()});
}

absl::StatusOr<uint64_t> ReadTreeVersionRecord(const std::string& tree_path) {
  std::string path = TreeVersionRecordPath(tree_path);
  absl::StatusOr<std::string> text = ReadPrefix(path, 256);
  if (!text.ok()) return absl::NotFoundError("tree version record: none");
  std::vector<std::string> words = absl::StrSplit(*text, absl::ByAnyChar(" \n"), absl::SkipEmpty());
  uint64_t v = 0;
  if (words.size() != 3 || words[0] != kRecordTag || !absl::SimpleAtoi(words[1], &v) ||
      words[2] != Digest(absl::StrCat(kRecordTag, " ", words[1]).data(), kRecordTag.size() + 1 + words[1].size()))
    return absl::DataLossError("tree version record: damaged");
  if (absl::Status s = CheckVersion(v); !s.ok()) return absl::DataLossError(absl::StrCat("tree version record: version ", v, " is not a tree's"));
  return v;
}

uint64_t HighestTreeVersion(const std::string& tree_path, std::vector<std::string>* notes) {
  uint64_t best = 0;
  absl::StatusOr<uint64_t> file = RecoverTreeFileVersion(tree_path);
  if (file.ok()) best = std::max(best, *file);
  else if (notes && file.status().code() != absl::StatusCode::kNotFound) notes->push_back(std::string(file.status().message()));
  absl::StatusOr<uint64_t> record = ReadTreeVersionRecord(tree_path);
  if (record.ok()) best = std::max(best, *record);
  else if (notes && record.status().code() != absl::StatusCode::kNotFound) notes->push_back(std::string(record.status().message()));
  return best;
}

}  // namespace srdh
