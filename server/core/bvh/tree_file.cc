#include "core/bvh/tree_file.h"

#include <fcntl.h>
#include <unistd.h>

#include <cstring>
#include <vector>

#include "absl/strings/str_cat.h"
#include "core/rays/ray_io.h"
#include "core/util/sha256.h"

namespace srdh {
namespace {

constexpr char kMagic[8] = {'S', 'R', 'D', 'H', 'T', 'R', 'E', '1'};
constexpr uint32_t kFormat = 1;

struct Header {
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
static_assert(sizeof(Header) == 112);

std::string Digest(const uint8_t* data, size_t size) {
  Sha256 h;
  h.Update(data, size);
  return h.HexDigest();
}

}  // namespace

absl::Status WriteTreeFile(const std::string& path, const Bvh& tree, uint64_t version, Kernel sah_kernel,
                           const std::string& scene_id) {
  Header h{};
  std::memcpy(h.magic, kMagic, sizeof kMagic);
  h.format = kFormat;
  h.sah_kernel = static_cast<uint32_t>(sah_kernel);
  h.version = version;
  h.nodes = tree.nodes.size();
  h.triangles = tree.triangles.size();
  h.depth = tree.depth;
  std::memcpy(h.scene_id, scene_id.data(), std::min<size_t>(scene_id.size(), sizeof h.scene_id));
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
  return WriteFileAtomically(path, out);
}

absl::StatusOr<uint64_t> ReadTreeFileVersion(const std::string& path) {
  int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return absl::NotFoundError("tree file: none");
  Header h;
  ssize_t n = ::pread(fd, &h, sizeof h, 0);
  ::close(fd);
  if (n != static_cast<ssize_t>(sizeof h) || std::memcmp(h.magic, kMagic, sizeof kMagic) != 0 || h.format != kFormat)
    return absl::DataLossError("tree file: not an srdh tree (format 1)");
  return h.version;
}

absl::StatusOr<StoredTree> ReadTreeFile(const std::string& path, const Scene& scene, const std::string& scene_id) {
  absl::StatusOr<std::vector<uint8_t>> bytes = ReadFileBytes(path);
  if (!bytes.ok()) return bytes.status();
  const std::vector<uint8_t>& b = *bytes;
  constexpr size_t kDigest = 64;
  if (b.size() < sizeof(Header) + kDigest) return absl::DataLossError("tree file: truncated (no header)");
  Header h;
  std::memcpy(&h, b.data(), sizeof h);
  if (std::memcmp(h.magic, kMagic, sizeof kMagic) != 0 || h.format != kFormat) return absl::DataLossError("tree file: not an srdh tree (format 1)");
  // Sizes are checked against the scene before anything is allocated: a tree has at most
  // 2n - 1 nodes and, without duplicates, n leaf triangles.
  const uint64_t n = scene.TriangleCount();
  if (h.triangles != n || h.nodes == 0 || h.nodes > 2 * n) return absl::DataLossError("tree file: its sizes do not fit this scene");
  if (b.size() != sizeof h + h.nodes * sizeof(Node) + h.triangles * 4 + kDigest) return absl::DataLossError("tree file: truncated or oversized");
  if (std::string(reinterpret_cast<const char*>(b.data()) + b.size() - kDigest, kDigest) != Digest(b.data(), b.size() - kDigest))
    return absl::DataLossError("tree file: checksum mismatch");
  if (std::string(h.scene_id, sizeof h.scene_id) != scene_id.substr(0, sizeof h.scene_id)) return absl::DataLossError("tree file: for another scene");
  if (h.sah_kernel > static_cast<uint32_t>(Kernel::kBackToFront)) return absl::DataLossError("tree file: unknown SAH order");
  StoredTree out;
  out.version = h.version;
  out.sah_kernel = static_cast<Kernel>(h.sah_kernel);
  out.bvh.depth = h.depth;
  out.bvh.nodes.resize(h.nodes);
  std::memcpy(out.bvh.nodes.data(), b.data() + sizeof h, h.nodes * sizeof(Node));
  out.bvh.triangles.reserve(h.triangles);
  const uint8_t* ids = b.data() + sizeof h + h.nodes * sizeof(Node);
  for (uint64_t i = 0; i < h.triangles; ++i) {
    uint32_t id;
    std::memcpy(&id, ids + 4 * i, 4);
    if ((id & ~LeafTriangle::kAlphaBit) >= n) return absl::DataLossError(absl::StrCat("tree file: leaf triangle ", i, " names triangle ", id));
    out.bvh.triangles.push_back(MakeLeafTriangle(scene, id & ~LeafTriangle::kAlphaBit));  // vertices from the scene
  }
  for (const Node& node : out.bvh.nodes)
    if (!node.IsLeaf() && node.order > static_cast<uint8_t>(Kernel::kBackToFront)) return absl::DataLossError("tree file: a node's order is unknown");
  if (absl::Status s = ValidateBvh(out.bvh, scene); !s.ok()) return absl::DataLossError(absl::StrCat("tree file: ", s.message()));
  return out;
}

}  // namespace srdh
