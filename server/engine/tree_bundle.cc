#include "engine/tree_bundle.h"

#include "engine/next_snapshot.h"

#include <cstring>

#include "absl/strings/str_cat.h"
#include "core/bvh/traverse.h"
#include "core/bvh/tree_file.h"
#include "core/util/sha256.h"
#include "engine/query_engine.h"

namespace srdh::service {
namespace {

constexpr char kMagic[8] = {'S', 'R', 'D', 'H', 'B', 'N', 'D', '1'};
constexpr uint32_t kFormat = 1;
constexpr size_t kDigest = 64;
constexpr size_t kMaxReason = 4096;
constexpr uint32_t Tag(const char (&t)[5]) { return uint32_t(t[0]) | uint32_t(t[1]) << 8 | uint32_t(t[2]) << 16 | uint32_t(t[3]) << 24; }
constexpr uint32_t kMeta = Tag("META"), kSahTree = Tag("SAHT"), kSahWide = Tag("SAHW"), kSrdhTree = Tag("SRDT"), kSrdhWide = Tag("SRDW");

void Put(std::vector<uint8_t>& out, const void* p, size_t n) {
  const uint8_t* b = static_cast<const uint8_t*>(p);
  out.insert(out.end(), b, b + n);
}
template <class T>
void PutValue(std::vector<uint8_t>& out, T v) {
  Put(out, &v, sizeof v);
}

/// Reads a bundle front to back; every read is checked against what is left.
class Cursor {
 public:
  explicit Cursor(std::span<const uint8_t> b) : b_(b) {}
  size_t left() const { return b_.size() - at_; }
  bool Take(void* out, size_t n) {
    if (n > left()) return false;
    if (n) std::memcpy(out, b_.data() + at_, n);
    at_ += n;
    return true;
  }
  template <class T>
  bool Value(T* v) {
    return Take(v, sizeof *v);
  }
  std::span<const uint8_t> Span(size_t n) {
    std::span<const uint8_t> s = b_.subspan(at_, n);
    at_ += n;
    return s;
  }

 private:
  std::span<const uint8_t> b_;
  size_t at_ = 0;
};

absl::Status Loss(absl::string_view what) { return absl::DataLossError(absl::StrCat("tree bundle: ", what)); }

template <int W>
void PutWide(std::vector<uint8_t>& out, const WideBvh<W>& w) {
  PutValue<uint32_t>(out, W);
  PutValue<int32_t>(out, w.depth);
  for (uint64_t v : {uint64_t(w.nodes.size()), uint64_t(w.packs.size()), w.leaves, w.triangles, w.per_octant_nodes, w.hot_rays, w.hot_stopped})
    PutValue(out, v);
  Put(out, w.hot_count, sizeof w.hot_count);
  Put(out, w.nodes.data(), w.nodes.size() * sizeof(WideNode<W>));
  for (const TrianglePack& p : w.packs) Put(out, p.id, sizeof p.id);
  Put(out, w.hot.data(), w.hot.size() * sizeof(OccluderLeaf));
}

void PutWideTree(std::vector<uint8_t>& out, const WideTree& t) {
  if (t.w8) PutWide(out, *t.w8);
  else if (t.w4) PutWide(out, *t.w4);
}

void PutPart(std::vector<uint8_t>& out, uint32_t tag, const std::vector<uint8_t>& part) {
  PutValue(out, tag);
  PutValue<uint32_t>(out, 0);
  PutValue<uint64_t>(out, part.size());
  Put(out, part.data(), part.size());
}

std::vector<uint8_t> MetaPart(const SceneSnapshot& snap) {
  std::vector<uint8_t> m;
  PutValue<uint64_t>(m, snap.version);
  PutValue<int32_t>(m, static_cast<int32_t>(snap.auto_tree));
  PutValue<int32_t>(m, snap.auto_layout ? static_cast<int32_t>(*snap.auto_layout) : -1);
  PutValue<uint32_t>(m, static_cast<uint32_t>(snap.sah_kernel));
  PutValue<uint32_t>(m, 0);
  PutValue<uint64_t>(m, snap.scene->TriangleCount());
  std::string digest = SceneDigest(*snap.scene);
  Put(m, digest.data(), kDigest);
  std::string reason = snap.auto_reason.substr(0, kMaxReason);
  PutValue<uint32_t>(m, reason.size());
  PutValue<uint32_t>(m, 0);
  Put(m, reason.data(), reason.size());
  return m;
}

/// A pack's lanes from their ids, the corners taken from the scene; false when an id names no
/// triangle of it, or its alpha bit is not the scene's.
bool FillPack(const Scene& scene, TrianglePack& p) {
  for (int lane = 0; lane < 4; ++lane) {
    uint32_t id = p.id[lane];
    if (id == kWideEmpty) continue;
    uint32_t tri = id & ~LeafTriangle::kAlphaBit;
    if (tri >= scene.TriangleCount()) return false;
    LeafTriangle t = MakeLeafTriangle(scene, tri);
    if (t.id != id) return false;
    for (int a = 0; a < 3; ++a) {
      p.v0[a][lane] = t.v0[a];
      p.v1[a][lane] = t.v1[a];
      p.v2[a][lane] = t.v2[a];
    }
  }
  return true;
}

/// Every node but the root reached from exactly one slot, no deeper than the traversals'
/// stacks allow (ValidateWide checks each link's range, not that the tree is one tree).
template <int W>
absl::Status CheckWideReach(const WideBvh<W>& w) {
  std::vector<uint8_t> reached(w.nodes.size(), 0);
  std::vector<std::pair<uint32_t, int>> stack = {{0, 1}};
  reached[0] = 1;
  while (!stack.empty()) {
    auto [i, level] = stack.back();
    stack.pop_back();
    if (level > kMaxTreeDepth) return Loss("a wide layout is deeper than the traversal allows");
    const WideNode<W>& n = w.nodes[i];
    for (int s = 0; s < n.count && s < W; ++s) {
      uint32_t ref = n.child[s];
      if (IsWideLeaf(ref)) continue;
      if (ref >= w.nodes.size() || reached[ref]++) return Loss(absl::StrCat("a wide layout's node ", ref, " is out of range or reached twice"));
      stack.push_back({ref, level + 1});
    }
  }
  for (size_t i = 0; i < reached.size(); ++i)
    if (!reached[i]) return Loss(absl::StrCat("a wide layout's node ", i, " is not reachable"));
  return absl::OkStatus();
}

template <int W>
absl::StatusOr<WideBvh<W>> ReadWide(Cursor& c, const Bvh& source, const Scene& scene) {
  WideBvh<W> w;
  uint64_t nodes = 0, packs = 0;
  if (!c.Value(&w.depth) || !c.Value(&nodes) || !c.Value(&packs) || !c.Value(&w.leaves) || !c.Value(&w.triangles) ||
      !c.Value(&w.per_octant_nodes) || !c.Value(&w.hot_rays) || !c.Value(&w.hot_stopped) || !c.Take(w.hot_count, sizeof w.hot_count))
    return Loss("a wide layout's header is truncated");
  // Sizes checked against what is left before anything is allocated.
  const uint64_t hot_bytes = w.hot.size() * sizeof(OccluderLeaf);
  if (nodes == 0 || nodes > c.left() / sizeof(WideNode<W>) || packs > c.left() / 16 ||
      nodes * sizeof(WideNode<W>) + packs * 16 + hot_bytes != c.left())
    return Loss("a wide layout's sizes do not match its bytes");
  w.nodes.resize(nodes);
  c.Take(w.nodes.data(), nodes * sizeof(WideNode<W>));
  w.packs.resize(packs);
  for (TrianglePack& p : w.packs) {
    c.Take(p.id, sizeof p.id);
    if (!FillPack(scene, p)) return Loss("a wide layout's pack names a triangle the scene does not have (or not as it has it)");
  }
  c.Take(w.hot.data(), hot_bytes);
  for (int o = 0; o < 8; ++o) {
    if (w.hot_count[o] > kMaxHotLeaves) return Loss("a wide layout's test-first set is over its bound");
    for (int k = 0; k < w.hot_count[o]; ++k) {
      uint32_t ref = w.hot[kMaxHotLeaves * o + k].ref, first = LeafFirstPack(ref), n = LeafPackCount(ref);
      if (!IsWideLeaf(ref) || n == 0 || first + n > w.packs.size()) return Loss("a wide layout's test-first leaf is out of range");
    }
  }
  if (absl::Status s = ValidateWide(w, source, scene); !s.ok()) return Loss(absl::StrCat("wide layout: ", s.message()));
  if (absl::Status s = CheckWideReach(w); !s.ok()) return s;
  return w;
}

absl::StatusOr<WideTree> ReadWideTree(std::span<const uint8_t> part, const Bvh& source, const Scene& scene) {
  Cursor c(part);
  uint32_t width = 0;
  if (!c.Value(&width)) return Loss("a wide layout is empty");
  WideTree t;
  if (width == 8) {
    absl::StatusOr<Wide8Bvh> w = ReadWide<8>(c, source, scene);
    if (!w.ok()) return w.status();
    t.layout = Layout::kWide8;
    t.w8 = std::move(*w);
  } else if (width == 4) {
    absl::StatusOr<Wide4Bvh> w = ReadWide<4>(c, source, scene);
    if (!w.ok()) return w.status();
    t.layout = Layout::kWide4;
    t.w4 = std::move(*w);
  } else {
    return Loss(absl::StrCat("a wide layout of width ", width));
  }
  return t;
}

absl::Status ReadMeta(std::span<const uint8_t> part, const Scene& scene, DecodedBundle* out) {
  Cursor c(part);
  int32_t layout = 0;
  uint32_t kernel = 0, zero = 0, reason = 0;
  int32_t auto_tree = 0;
  uint64_t triangles = 0;
  char digest[kDigest];
  if (!c.Value(&out->version) || !c.Value(&auto_tree) || !c.Value(&layout) || !c.Value(&kernel) || !c.Value(&zero) ||
      !c.Value(&triangles) || !c.Take(digest, kDigest) || !c.Value(&reason) || !c.Value(&zero))
    return Loss("its META part is truncated");
  if (out->version == 0 || out->version == ~uint64_t{0}) return Loss(absl::StrCat("version ", out->version, " is not a tree's"));
  if (auto_tree < static_cast<int32_t>(TreeId::kSrdh) || auto_tree > static_cast<int32_t>(TreeId::kEmbree))
    return Loss(absl::StrCat("auto tree ", auto_tree, " is not a tree"));
  out->auto_tree = static_cast<TreeId>(auto_tree);
  if (layout < -1 || layout > static_cast<int32_t>(KindLayout::kEmbree)) return Loss(absl::StrCat("auto layout ", layout, " is not a layout"));
  if (kernel > static_cast<uint32_t>(Kernel::kBackToFront)) return Loss("the SAH tree's order is unknown");
  if (triangles != scene.TriangleCount() || std::string(digest, kDigest) != SceneDigest(scene))
    return absl::FailedPreconditionError(absl::StrCat("tree bundle: for another copy of the scene (", triangles, " triangles, digest ",
                                                      std::string(digest, 12), "...): the client's scene is not the server's, bit for bit"));
  if (reason > kMaxReason || reason != c.left()) return Loss("its auto reason's length does not match");
  out->auto_layout = layout < 0 ? std::nullopt : std::optional<KindLayout>(static_cast<KindLayout>(layout));
  out->sah_kernel = static_cast<Kernel>(kernel);
  out->auto_reason.assign(reinterpret_cast<const char*>(c.Span(reason).data()), reason);
  return absl::OkStatus();
}

/// The bundle's parts by tag, in the order format 1 fixes; its framing and checksum checked.
absl::StatusOr<std::vector<std::pair<uint32_t, std::span<const uint8_t>>>> Parts(std::span<const uint8_t> bytes) {
  if (bytes.size() < sizeof kMagic + 8 + kDigest) return Loss("truncated (no header)");
  if (std::memcmp(bytes.data(), kMagic, sizeof kMagic) != 0) return Loss("not an srdh tree bundle");
  Sha256 h;
  h.Update(bytes.data(), bytes.size() - kDigest);
  if (h.HexDigest() != std::string(reinterpret_cast<const char*>(bytes.data()) + bytes.size() - kDigest, kDigest))
    return Loss("checksum mismatch (truncated or damaged)");
  Cursor c(bytes.first(bytes.size() - kDigest));
  char magic[8];
  uint32_t format = 0, count = 0;
  c.Take(magic, 8);
  if (!c.Value(&format) || !c.Value(&count) || format != kFormat) return Loss(absl::StrCat("format ", format, " (this client reads ", kFormat, ")"));
  if (count != 3 && count != 5) return Loss(absl::StrCat(count, " parts (3 or 5 expected)"));
  const uint32_t order[] = {kMeta, kSahTree, kSahWide, kSrdhTree, kSrdhWide};
  std::vector<std::pair<uint32_t, std::span<const uint8_t>>> parts;
  for (uint32_t i = 0; i < count; ++i) {
    uint32_t tag = 0, zero = 0;
    uint64_t length = 0;
    if (!c.Value(&tag) || !c.Value(&zero) || !c.Value(&length) || length > c.left()) return Loss(absl::StrCat("part ", i, " is truncated"));
    if (tag != order[i]) return Loss(absl::StrCat("part ", i, " is not the one format 1 puts there"));
    parts.emplace_back(tag, c.Span(length));
  }
  if (c.left() != 0) return Loss("bytes after its last part");
  return parts;
}

}  // namespace

std::string SceneDigest(const Scene& s) {
  Sha256 h;
  auto add = [&](const void* p, size_t n) { h.Update(p, n); };
  const SceneFrame& f = s.frame;
  add(f.centre, sizeof f.centre);
  add(&f.exponent, sizeof f.exponent);
  uint64_t sizes[] = {s.positions.size(), s.indices.size(), s.alpha_slot.size(), s.alpha_triangles.size(), s.alpha_textures.size()};
  add(sizes, sizeof sizes);
  add(s.positions.data(), s.positions.size() * sizeof(Vec3));
  add(s.indices.data(), s.indices.size() * 4);
  add(s.alpha_slot.data(), s.alpha_slot.size() * 4);
  add(s.alpha_triangles.data(), s.alpha_triangles.size() * sizeof(AlphaTriangle));
  for (const AlphaTexture& t : s.alpha_textures) {
    int wh[] = {t.width, t.height};
    add(wh, sizeof wh);
    add(t.alpha.data(), t.alpha.size());
  }
  return h.HexDigest();
}

std::vector<uint8_t> EncodeTreeBundle(const SceneSnapshot& snap, const std::string& scene_id) {
  const bool srdh = snap.srdh && snap.srdh_wide;
  std::vector<uint8_t> out;
  Put(out, kMagic, sizeof kMagic);
  PutValue<uint32_t>(out, kFormat);
  PutValue<uint32_t>(out, srdh ? 5 : 3);
  PutPart(out, kMeta, MetaPart(snap));
  // As the store writes the SAH tree: its order field front-to-back whatever META says, so that
  // the same SAH tree has the same bytes (and checksum) in every version's bundle.
  PutPart(out, kSahTree, EncodeTreeFile(*snap.sah, 1, Kernel::kFrontToBack, scene_id));
  std::vector<uint8_t> part;
  PutWideTree(part, *snap.sah_wide);
  PutPart(out, kSahWide, part);
  if (srdh) {
    PutPart(out, kSrdhTree, EncodeTreeFile(*snap.srdh, snap.version, snap.sah_kernel, scene_id));
    part.clear();
    PutWideTree(part, *snap.srdh_wide);
    PutPart(out, kSrdhWide, part);
  }
  Sha256 h;
  h.Update(out.data(), out.size());
  std::string digest = h.HexDigest();
  Put(out, digest.data(), digest.size());
  return out;
}

absl::StatusOr<DecodedBundle> DecodeTreeBundle(std::span<const uint8_t> bytes, const Scene& scene, const std::string& scene_id) {
  auto parts = Parts(bytes);
  if (!parts.ok()) return parts.status();
  DecodedBundle b;
  if (absl::Status s = ReadMeta((*parts)[0].second, scene, &b); !s.ok()) return s;
  auto tree = [&](std::span<const uint8_t> part, uint64_t version, Kernel order, const char* what) -> absl::StatusOr<Bvh> {
    absl::StatusOr<StoredTree> t = DecodeTreeFile(part, scene, scene_id);
    if (!t.ok()) return Loss(absl::StrCat(what, ": ", t.status().message()));
    if (t->version != version || t->sah_kernel != order) return Loss(absl::StrCat(what, ": its version or SAH order is not the bundle's"));
    return std::move(t->bvh);
  };
  std::span<const uint8_t> sah_part = (*parts)[1].second;
  absl::StatusOr<Bvh> sah = tree(sah_part, 1, Kernel::kFrontToBack, "SAH tree");
  if (!sah.ok()) return sah.status();
  b.sah = std::move(*sah);
  b.sah_checksum.assign(reinterpret_cast<const char*>(sah_part.data()) + sah_part.size() - kDigest, kDigest);
  absl::StatusOr<WideTree> sah_wide = ReadWideTree((*parts)[2].second, b.sah, scene);
  if (!sah_wide.ok()) return sah_wide.status();
  b.sah_wide = std::move(*sah_wide);
  if (parts->size() == 5) {
    absl::StatusOr<Bvh> srdh = tree((*parts)[3].second, b.version, b.sah_kernel, "SRDH tree");
    if (!srdh.ok()) return srdh.status();
    b.srdh = std::move(*srdh);
    absl::StatusOr<WideTree> srdh_wide = ReadWideTree((*parts)[4].second, *b.srdh, scene);
    if (!srdh_wide.ok()) return srdh_wide.status();
    b.srdh_wide = std::move(*srdh_wide);
  } else if (b.auto_tree == TreeId::kSrdh) {
    return Loss("auto answers on an SRDH tree the bundle does not hold");
  }
  return b;
}

absl::StatusOr<std::shared_ptr<SceneSnapshot>> SnapshotFromBundle(DecodedBundle b, std::shared_ptr<const Scene> scene,
                                                                  const SceneSnapshot* previous, const std::string& previous_sah_checksum) {
  auto snap = std::make_shared<SceneSnapshot>();
  if (previous && previous->scene == scene && previous_sah_checksum == b.sah_checksum) {
    snap->sah = previous->sah;
    snap->embree = previous->embree;
  } else {
    snap->sah = std::make_shared<const Bvh>(std::move(b.sah));
    // As MakeFirstSnapshot builds the server's: robust, rays Embree is not given to the SAH tree.
    absl::StatusOr<std::unique_ptr<EmbreeScene>> embree =
        EmbreeScene::Create(*scene, {.robust = true, .context_filter = true, .precision = Precision::kRobust, .reference = snap->sah});
    if (!embree.ok()) return embree.status();
    snap->embree = std::shared_ptr<const EmbreeScene>(std::move(*embree));
  }
  snap->scene = std::move(scene);
  snap->sah_kernel = b.sah_kernel;
  snap->sah_wide = std::make_shared<const WideTree>(std::move(b.sah_wide));
  if (b.srdh) {
    snap->srdh = std::make_shared<const Bvh>(std::move(*b.srdh));
    snap->srdh_wide = std::make_shared<const WideTree>(std::move(*b.srdh_wide));
  }
  snap->auto_tree = b.auto_tree;
  snap->auto_layout = b.auto_layout;
  snap->auto_reason = std::move(b.auto_reason);
  SetVersion(*snap, b.version);
  return snap;
}

}  // namespace srdh::service
