// The tree file's checksums, its header version and the version record beside it.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cstring>
#include <limits>

#include "core/bvh/sah_builder.h"
#include "core/bvh/tree_file.h"
#include "core/scene/loaders.h"
#include "core/util/sha256.h"
#include "test_env.h"
#include "tree_file_bytes.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
using srdh::testing::ReadText;
using srdh::testing::TempDir;
using srdh::testing::WriteText;

using srdh::testing::AsFormat1;
constexpr size_t kVersionOffset = srdh::testing::kTreeVersionOffset, kFieldsSize = srdh::testing::kTreeFieldsSize,
                 kHeaderSize = srdh::testing::kTreeHeaderSize, kDigestSize = srdh::testing::kTreeDigestSize;
std::string Hex(const std::string& bytes) { return srdh::testing::Sha256Hex(bytes); }

void SetVersion(std::string& bytes, uint64_t v) { std::memcpy(&bytes[kVersionOffset], &v, 8); }

/// `bytes` with both checksums made right again: what a forger (not a disk) would write.
std::string Resealed(std::string bytes) {
  std::string header_digest = Hex(bytes.substr(0, kFieldsSize));
  bytes.replace(kFieldsSize, kDigestSize, header_digest);
  bytes.resize(bytes.size() - kDigestSize);
  return bytes + Hex(bytes);
}

absl::StatusCode Code(const absl::Status& s) { return s.code(); }

class TreeFileTest : public ::testing::Test {
 protected:
  void SetUp() override {
    absl::StatusOr<Scene> s = LoadScene(srdh::testing::BundledScenes() + "/room-tiny");
    ASSERT_TRUE(s.ok()) << s.status();
    scene = std::move(*s);
    absl::StatusOr<Bvh> b = BuildSahBvh(scene, {});
    ASSERT_TRUE(b.ok()) << b.status();
    bvh = std::move(*b);
    ASSERT_TRUE(WriteTreeFile(path, bvh, 5, Kernel::kBackToFront, id).ok());
    good = ReadText(path);
  }

  TempDir dir;
  std::string path = dir / "srdh.tree", id = std::string(64, 'a'), good;
  Scene scene;
  Bvh bvh;
};

TEST_F(TreeFileTest, ReadsBackWhatWasWritten) {
  EXPECT_EQ(good.substr(0, 8), "SRDHTRE2");
  absl::StatusOr<StoredTree> t = ReadTreeFile(path, scene, id);
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(t->version, 5u);
  EXPECT_EQ(t->sah_kernel, Kernel::kBackToFront);
  EXPECT_EQ(t->bvh.nodes.size(), bvh.nodes.size());
  EXPECT_EQ(*ReadTreeFileVersion(path), 5u);
  EXPECT_EQ(*RecoverTreeFileVersion(path), 5u);
  EXPECT_EQ(Code(ReadTreeFileVersion(dir / "none").status()), absl::StatusCode::kNotFound);
  EXPECT_EQ(HighestTreeVersion(dir / "none"), 0u);
}

TEST_F(TreeFileTest, TheHeaderVersionIsUnderTheChecksum) {
  std::string bytes = good;
  SetVersion(bytes, std::numeric_limits<uint64_t>::max());
  WriteText(path, bytes);
  auto v = ReadTreeFileVersion(path);
  EXPECT_EQ(Code(v.status()), absl::StatusCode::kDataLoss);
  EXPECT_THAT(std::string(v.status().message()), HasSubstr("header checksum mismatch"));
  EXPECT_EQ(Code(ReadTreeFile(path, scene, id).status()), absl::StatusCode::kDataLoss);
  EXPECT_EQ(Code(RecoverTreeFileVersion(path).status()), absl::StatusCode::kDataLoss);
  std::vector<std::string> notes;
  EXPECT_EQ(HighestTreeVersion(path, &notes), 0u) << "a damaged version is never believed";
  EXPECT_THAT(notes, ::testing::ElementsAre(HasSubstr("header checksum mismatch")));

  // Every header byte counts, the version's lowest included (v5 -> v4).
  for (size_t i : {size_t{0}, kVersionOffset, kFieldsSize - 1, kFieldsSize}) {
    SCOPED_TRACE(i);
    bytes = good;
    bytes[i] ^= i == kVersionOffset ? 0x01 : 0x20;
    WriteText(path, bytes);
    EXPECT_EQ(Code(ReadTreeFileVersion(path).status()), absl::StatusCode::kDataLoss);
    EXPECT_EQ(Code(ReadTreeFile(path, scene, id).status()), absl::StatusCode::kDataLoss);
  }
  // A damaged body leaves the header's version readable (the tree itself is refused).
  bytes = good;
  bytes[kHeaderSize + 3] ^= 0x5a;
  WriteText(path, bytes);
  EXPECT_EQ(*ReadTreeFileVersion(path), 5u);
  auto t = ReadTreeFile(path, scene, id);
  EXPECT_THAT(std::string(t.status().message()), HasSubstr("checksum mismatch"));
  // Truncated to part of its header.
  WriteText(path, good.substr(0, 100));
  EXPECT_EQ(Code(ReadTreeFileVersion(path).status()), absl::StatusCode::kDataLoss);
}

TEST_F(TreeFileTest, VersionsWithoutASuccessorAreNeverWrittenNorRead) {
  EXPECT_EQ(Code(WriteTreeFile(path, bvh, 0, Kernel::kFrontToBack, id)), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(Code(WriteTreeFile(path, bvh, std::numeric_limits<uint64_t>::max(), Kernel::kFrontToBack, id)),
            absl::StatusCode::kInvalidArgument);
  for (uint64_t v : {uint64_t{0}, std::numeric_limits<uint64_t>::max()}) {
    SCOPED_TRACE(v);
    std::string bytes = good;
    SetVersion(bytes, v);
    WriteText(path, Resealed(bytes));  // both checksums right: only the version is wrong
    auto r = ReadTreeFileVersion(path);
    EXPECT_EQ(Code(r.status()), absl::StatusCode::kDataLoss);
    EXPECT_THAT(std::string(r.status().message()), HasSubstr("is not a tree's"));
    EXPECT_EQ(Code(ReadTreeFile(path, scene, id).status()), absl::StatusCode::kDataLoss);
  }
  std::string bytes = good;
  SetVersion(bytes, 9);
  WriteText(path, Resealed(bytes));
  EXPECT_EQ(*ReadTreeFileVersion(path), 9u) << "the forger's helper itself is right";
}

TEST_F(TreeFileTest, Format1IsRefusedButItsVersionIsRecovered) {
  WriteText(path, AsFormat1(good));
  auto t = ReadTreeFile(path, scene, id);
  EXPECT_EQ(Code(t.status()), absl::StatusCode::kDataLoss);
  EXPECT_THAT(std::string(t.status().message()), HasSubstr("format 1"));
  EXPECT_THAT(std::string(ReadTreeFileVersion(path).status().message()), HasSubstr("format 1"));
  EXPECT_EQ(*RecoverTreeFileVersion(path), 5u) << "its whole-file checksum covers its header";
  EXPECT_EQ(HighestTreeVersion(path), 5u);
  // A format 1 file whose checksum fails gives no version.
  std::string bytes = AsFormat1(good);
  SetVersion(bytes, std::numeric_limits<uint64_t>::max());
  WriteText(path, bytes);
  EXPECT_EQ(Code(RecoverTreeFileVersion(path).status()), absl::StatusCode::kDataLoss);
  EXPECT_EQ(HighestTreeVersion(path), 0u);
}

TEST_F(TreeFileTest, TheVersionRecordKeepsTheHighestVersion) {
  EXPECT_EQ(Code(ReadTreeVersionRecord(path).status()), absl::StatusCode::kNotFound);
  ASSERT_TRUE(WriteTreeVersionRecord(path, 7).ok());
  EXPECT_EQ(*ReadTreeVersionRecord(path), 7u);
  EXPECT_EQ(HighestTreeVersion(path), 7u) << "the record's 7 over the file's 5";
  // The tree file lost or damaged: the record still says.
  WriteText(path, "");
  std::vector<std::string> notes;
  EXPECT_EQ(HighestTreeVersion(path, &notes), 7u);
  EXPECT_EQ(notes.size(), 1u);
  // A damaged record is refused, never read as another number.
  std::string rec = ReadText(TreeVersionRecordPath(path));
  EXPECT_THAT(rec, ::testing::StartsWith("srdh-tree-version 7 "));
  rec[18] = '9';
  WriteText(TreeVersionRecordPath(path), rec);
  EXPECT_EQ(Code(ReadTreeVersionRecord(path).status()), absl::StatusCode::kDataLoss);
  EXPECT_EQ(Code(WriteTreeVersionRecord(path, std::numeric_limits<uint64_t>::max())), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace srdh
