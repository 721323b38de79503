// The tree bundle (engine/tree_bundle.h) that WatchTree sends attached clients, on the
// bundled room: a snapshot round-trips to one that answers the same, bit for bit, on every
// tree; and every damaged or forged bundle (truncated, a flipped byte, a child box outside its
// parent, indices out of range, another scene or copy of it) is refused naming the fault, as
// is a version that goes back at the attached tracer's swap.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cstddef>
#include <cstring>
#include <string>
#include <tuple>
#include <vector>

#include "client/local_tracer.h"
#include "core/bvh/sah_builder.h"
#include "core/bvh/wide.h"
#include "core/scene/loaders.h"
#include "core/util/sha256.h"
#include "core/workload/shadow_rays.h"
#include "core/workload/view.h"
#include "engine/next_snapshot.h"
#include "engine/query_engine.h"
#include "engine/tree_bundle.h"
#include "test_env.h"

namespace srdh::service {
namespace {

using ::testing::HasSubstr;

constexpr char kId[] = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";

struct Fixture {
  std::shared_ptr<const Scene> scene;
  std::vector<Ray> rays;
  std::shared_ptr<const SceneSnapshot> first, learned;  ///< version 1; version 2 with an SRDH tree
};

const Fixture& TheFixture() {
  static const Fixture f = [] {
    Fixture x;
    const std::string dir = srdh::testing::BundledScenes() + "/room";
    Scene s = *LoadScene(dir);
    EXPECT_TRUE(PrepareLocalScene(s).ok());
    x.scene = std::make_shared<const Scene>(std::move(s));
    Bvh sah = *BuildSahBvh(*x.scene);
    x.rays = GenerateShadowRays(*x.scene, sah, *LoadView(dir + "/view.json"), {.resolution = 24})->rays;
    x.first = *MakeFirstSnapshot(x.scene);
    auto next = BuildNextSnapshot(*x.first, x.rays, {.threads = 2}, nullptr);
    EXPECT_TRUE(next.ok()) << next.status();
    SetVersion(**next, 2);
    x.learned = *next;
    return x;
  }();
  return f;
}

std::vector<uint8_t> Answers(const SceneSnapshot& snap, std::span<const Ray> rays, TreeId tree, std::optional<KindLayout> layout) {
  QueryOptions o;
  o.tree = tree;
  o.layout = layout;
  o.threads = 1;
  absl::StatusOr<QueryResult> r = AnswerOccluded(snap, rays, o, std::chrono::steady_clock::now());
  EXPECT_TRUE(r.ok()) << r.status();
  return r.ok() ? r->occluded : std::vector<uint8_t>{};
}

std::shared_ptr<const SceneSnapshot> RoundTrip(const SceneSnapshot& snap, const SceneSnapshot* previous = nullptr, const std::string& sah = "") {
  std::vector<uint8_t> bytes = EncodeTreeBundle(snap, kId);
  absl::StatusOr<DecodedBundle> d = DecodeTreeBundle(bytes, *snap.scene, kId);
  EXPECT_TRUE(d.ok()) << d.status();
  if (!d.ok()) return nullptr;
  auto out = SnapshotFromBundle(std::move(*d), snap.scene, previous, sah);
  EXPECT_TRUE(out.ok()) << out.status();
  return out.ok() ? *out : nullptr;
}

TEST(TreeBundleTest, ASnapshotRoundTripsToTheSameTreesAndAnswers) {
  const Fixture& f = TheFixture();
  for (const auto& snap : {f.first, f.learned}) {
    std::shared_ptr<const SceneSnapshot> back = RoundTrip(*snap);
    ASSERT_TRUE(back);
    EXPECT_EQ(back->version, snap->version);
    EXPECT_EQ(back->auto_tree, snap->auto_tree);
    EXPECT_EQ(back->auto_layout, snap->auto_layout);
    EXPECT_EQ(back->auto_reason, snap->auto_reason);
    EXPECT_EQ(back->sah_kernel, snap->sah_kernel);
    ASSERT_EQ(back->sah->nodes.size(), snap->sah->nodes.size());
    EXPECT_EQ(std::memcmp(back->sah->nodes.data(), snap->sah->nodes.data(), snap->sah->nodes.size() * sizeof(Node)), 0);
    EXPECT_EQ(back->sah_wide->MemoryBytes(), snap->sah_wide->MemoryBytes());
    EXPECT_EQ(static_cast<bool>(back->srdh), static_cast<bool>(snap->srdh));
    for (auto [tree, layout] : std::vector<std::pair<TreeId, std::optional<KindLayout>>>{
             {TreeId::kAuto, std::nullopt}, {TreeId::kSah, KindLayout::kWide}, {TreeId::kSah, KindLayout::kStream},
             {TreeId::kSah, KindLayout::kBinary}, {TreeId::kEmbree, std::nullopt}}) {
      EXPECT_EQ(Answers(*back, f.rays, tree, layout), Answers(*snap, f.rays, tree, layout)) << TreeIdName(tree);
    }
    if (snap->srdh) {
      for (KindLayout l : {KindLayout::kWide, KindLayout::kStream, KindLayout::kBinary})
        EXPECT_EQ(Answers(*back, f.rays, TreeId::kSrdh, l), Answers(*snap, f.rays, TreeId::kSrdh, l)) << "srdh layout " << int(l);
    }
  }
}

TEST(TreeBundleTest, TheSameSahTreeKeepsItsEmbreeScene) {
  const Fixture& f = TheFixture();
  std::vector<uint8_t> bytes = EncodeTreeBundle(*f.first, kId);
  DecodedBundle d1 = *DecodeTreeBundle(bytes, *f.scene, kId);
  std::string checksum = d1.sah_checksum;
  std::shared_ptr<const SceneSnapshot> one = *SnapshotFromBundle(std::move(d1), f.scene, nullptr, "");
  std::vector<uint8_t> bytes2 = EncodeTreeBundle(*f.learned, kId);
  std::shared_ptr<const SceneSnapshot> two = *SnapshotFromBundle(*DecodeTreeBundle(bytes2, *f.scene, kId), f.scene, one.get(), checksum);
  EXPECT_EQ(two->embree, one->embree) << "the SAH tree did not change: Embree's scene is not built again";
  EXPECT_EQ(two->sah, one->sah);
  EXPECT_EQ(two->version, 2u);
}

/// The bundle's parts: [tag, offset of its bytes, length].
struct Part {
  uint32_t tag;
  size_t at, length;
};
std::vector<Part> PartsOf(const std::vector<uint8_t>& b) {
  uint32_t count;
  std::memcpy(&count, b.data() + 12, 4);
  std::vector<Part> parts;
  size_t at = 16;
  for (uint32_t i = 0; i < count; ++i) {
    Part p;
    uint64_t length;
    std::memcpy(&p.tag, b.data() + at, 4);
    std::memcpy(&length, b.data() + at + 8, 8);
    p.at = at + 16;
    p.length = length;
    parts.push_back(p);
    at = p.at + p.length;
  }
  return parts;
}

std::string Hex(const uint8_t* data, size_t n) {
  Sha256 h;
  h.Update(data, n);
  return h.HexDigest();
}

/// The bundle's checksum, and the tree file's in `part` (when it is one), made to fit the bytes
/// again: a forgery that only the structural checks can catch.
void Resign(std::vector<uint8_t>& b, const Part* tree_file = nullptr) {
  if (tree_file) {
    std::string d = Hex(b.data() + tree_file->at, tree_file->length - 64);
    std::memcpy(b.data() + tree_file->at + tree_file->length - 64, d.data(), 64);
  }
  std::string d = Hex(b.data(), b.size() - 64);
  std::memcpy(b.data() + b.size() - 64, d.data(), 64);
}

absl::Status Decode(const std::vector<uint8_t>& b) { return DecodeTreeBundle(b, *TheFixture().scene, kId).status(); }

constexpr size_t kTreeHeader = 176;  // a tree file's header (core/bvh/tree_file.h)

TEST(TreeBundleTest, DamagedBundlesAreRefusedNamingTheFault) {
  const Fixture& f = TheFixture();
  const std::vector<uint8_t> good = EncodeTreeBundle(*f.learned, kId);
  ASSERT_TRUE(Decode(good).ok());
  const std::vector<Part> parts = PartsOf(good);
  ASSERT_EQ(parts.size(), 5u);
  const Part &sah_tree = parts[1], &srdh_tree = parts[3], &srdh_wide = parts[4];

  for (size_t keep : {size_t{0}, size_t{10}, good.size() / 2, good.size() - 1}) {
    std::vector<uint8_t> b(good.begin(), good.begin() + keep);
    absl::Status s = Decode(b);
    EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss) << keep;
    EXPECT_THAT(std::string(s.message()), ::testing::AnyOf(HasSubstr("truncated"), HasSubstr("checksum"))) << keep;
  }
  {
    std::vector<uint8_t> b = good;
    b[srdh_tree.at + kTreeHeader + 5] ^= 0x40;
    EXPECT_THAT(std::string(Decode(b).message()), HasSubstr("checksum mismatch"));
  }
  {  // the SRDH tree's first child box grown beyond its root's, both checksums made to fit
    std::vector<uint8_t> b = good;
    float min_x;
    std::memcpy(&min_x, b.data() + srdh_tree.at + kTreeHeader, 4);
    float out = min_x - 1000;
    std::memcpy(b.data() + srdh_tree.at + kTreeHeader + sizeof(Node), &out, 4);
    Resign(b, &srdh_tree);
    absl::Status s = Decode(b);
    EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss);
    EXPECT_THAT(std::string(s.message()), HasSubstr("not inside its parent")) << s;
  }
  {  // a leaf triangle id past the scene's
    std::vector<uint8_t> b = good;
    uint64_t nodes;
    std::memcpy(&nodes, b.data() + sah_tree.at + 24, 8);
    uint32_t bad = static_cast<uint32_t>(f.scene->TriangleCount() + 5);
    std::memcpy(b.data() + sah_tree.at + kTreeHeader + nodes * sizeof(Node), &bad, 4);
    Resign(b, &sah_tree);
    EXPECT_THAT(std::string(Decode(b).message()), HasSubstr("names triangle"));
  }
  {  // the root's split axis past z, and its stored order past the four orders (found by
     // fuzz_tree_bundle: the kernels index the ray's direction signs by the axis)
    for (auto [at, value, words] : {std::tuple{offsetof(Node, axis), uint8_t{176}, "split axis 176"},
                                    std::tuple{offsetof(Node, order), uint8_t{9}, "order"}}) {
      std::vector<uint8_t> b = good;
      b[srdh_tree.at + kTreeHeader + at] = value;
      Resign(b, &srdh_tree);
      absl::Status s = Decode(b);
      EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss);
      EXPECT_THAT(std::string(s.message()), HasSubstr(words)) << s;
    }
  }
  {  // the root's right child out of range
    std::vector<uint8_t> b = good;
    uint32_t bad = 1u << 30;
    std::memcpy(b.data() + srdh_tree.at + kTreeHeader + 24, &bad, 4);
    Resign(b, &srdh_tree);
    EXPECT_THAT(std::string(Decode(b).message()), HasSubstr("right child"));
  }
  {  // a wide node's child out of range (the wide part has no checksum of its own)
    std::vector<uint8_t> b = good;
    uint32_t width;
    std::memcpy(&width, b.data() + srdh_wide.at, 4);
    const size_t nodes_at = srdh_wide.at + 4 + 4 + 7 * 8 + 8;
    const size_t child_at = nodes_at + 6 * width * 4;
    uint32_t bad = 0x7ffffff0u;
    std::memcpy(b.data() + child_at, &bad, 4);
    Resign(b);
    absl::Status s = Decode(b);
    EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss);
    EXPECT_THAT(std::string(s.message()), HasSubstr("wide")) << s;
  }
  {  // a wide node's child box outside its parent's
    std::vector<uint8_t> b = good;
    uint32_t width;
    std::memcpy(&width, b.data() + srdh_wide.at, 4);
    const size_t node1 = srdh_wide.at + 4 + 4 + 7 * 8 + 8 + (width == 8 ? 256 : 128);
    float huge = -1e30f;
    std::memcpy(b.data() + node1, &huge, 4);  // node 1, slot 0: min x
    Resign(b);
    EXPECT_THAT(std::string(Decode(b).message()), HasSubstr("outside its parent"));
  }
  {  // a child node claiming more children than the width (found by fuzz_tree_bundle: its
     // boxes were read past their arrays while its parent was checked)
    std::vector<uint8_t> b = good;
    uint32_t width;
    std::memcpy(&width, b.data() + srdh_wide.at, 4);
    const size_t node1 = srdh_wide.at + 4 + 4 + 7 * 8 + 8 + (width == 8 ? 256 : 128);
    const size_t count_at = node1 + (width == 8 ? offsetof(WideNode<8>, count) : offsetof(WideNode<4>, count));
    b[count_at] = static_cast<uint8_t>(width + 1);
    Resign(b);
    absl::Status s = Decode(b);
    EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss);
    EXPECT_THAT(std::string(s.message()), HasSubstr("children")) << s;
  }
}

TEST(TreeBundleTest, AnotherSceneOrAnotherCopyOfItIsRefused) {
  const Fixture& f = TheFixture();
  const std::vector<uint8_t> good = EncodeTreeBundle(*f.first, kId);
  absl::Status other_id = DecodeTreeBundle(good, *f.scene, std::string(64, 'f')).status();
  EXPECT_EQ(other_id.code(), absl::StatusCode::kDataLoss);
  EXPECT_THAT(std::string(other_id.message()), HasSubstr("for another scene"));
  Scene moved = *f.scene;
  moved.positions[0].x = std::nextafter(moved.positions[0].x, 1e9f);
  absl::Status copy = DecodeTreeBundle(good, moved, kId).status();
  EXPECT_EQ(copy.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_THAT(std::string(copy.message()), HasSubstr("not the server's"));
}

TEST(TreeBundleTest, AnAttachedTracerNeverGoesBackAVersion) {
  const Fixture& f = TheFixture();
  std::vector<Ray> sunk;
  auto t = LocalTracer::CreateOver(RoundTrip(*f.learned), {}, [&](std::span<const Ray> r) { sunk.insert(sunk.end(), r.begin(), r.end()); });
  ASSERT_TRUE(t.ok()) << t.status();
  absl::Status back = (*t)->Swap(RoundTrip(*f.first, (*t)->Snapshot().get()));
  EXPECT_EQ(back.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_THAT(std::string(back.message()), HasSubstr("goes back"));
  EXPECT_EQ((*t)->Snapshot()->version, 2u) << "the last good version answers";
  EXPECT_EQ((*t)->Rebuild().code(), absl::StatusCode::kFailedPrecondition) << "attached: the server rebuilds";
  ASSERT_TRUE((*t)->SubmitRays(std::span<const Ray>(f.rays).first(100)).ok());
  EXPECT_EQ(sunk.size(), 100u) << "SubmitRays' rays go to the sink, not a reservoir";
  EXPECT_EQ((*t)->Stats().reservoir_rays, 0u);
}

}  // namespace
}  // namespace srdh::service
