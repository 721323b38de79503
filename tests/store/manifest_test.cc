// The manifest parser (store/manifest.h) on what a data directory may hold: manifests that
// other replicas, older servers or a damaged disk wrote. Each case is one the parser must
// take or refuse; a refusal is DATA_LOSS, never an exception.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <string>

#include "store/manifest.h"
#include "test_env.h"

namespace srdh::service {
namespace {

using ::testing::HasSubstr;

const std::string kId(64, 'a');

/// A manifest as the store writes it, with `extra` spliced in before the closing brace.
std::string Good(const std::string& extra = "") {
  return R"({"id":")" + kId + R"(","name":"room","main_file":"room.gltf","precision":"robust","generation":"00ff00ff00ff00ff",
             "first_version":7,"files":[{"path":"room.gltf","size":120},{"path":"tex/a b.png","size":0}])" + extra + "}";
}

absl::Status Parse(const std::string& text) { return ParseManifest(text, kId).status(); }

TEST(ManifestTest, AGoodManifestGivesEveryField) {
  absl::StatusOr<Manifest> m = ParseManifest(Good(), kId);
  ASSERT_TRUE(m.ok()) << m.status();
  EXPECT_EQ(m->name, "room");
  EXPECT_EQ(m->main_file, "room.gltf");
  ASSERT_TRUE(m->precision.has_value());
  EXPECT_EQ(*m->precision, Precision::kRobust);
  EXPECT_EQ(m->generation, "00ff00ff00ff00ff");
  EXPECT_EQ(m->first_version, 7u);
  ASSERT_EQ(m->files.size(), 2u);
  EXPECT_EQ(m->files[0].path, "room.gltf");
  EXPECT_EQ(m->files[0].size, 120u);
  EXPECT_EQ(m->files[1].path, "tex/a b.png");
  EXPECT_EQ(m->files[1].size, 0u);
}

TEST(ManifestTest, AManifestFromBeforeGenerationsTakesTheDefaults) {
  absl::StatusOr<Manifest> m = ParseManifest(R"({"id":")" + kId + R"(","files":[]})", kId);
  ASSERT_TRUE(m.ok()) << m.status();
  EXPECT_EQ(m->name, "");
  EXPECT_EQ(m->main_file, "");  // a raw upload
  EXPECT_FALSE(m->precision.has_value());
  EXPECT_EQ(m->generation, "");
  EXPECT_EQ(m->first_version, 1u);
  EXPECT_TRUE(m->files.empty());
}

TEST(ManifestTest, WhatTheStoreWritesReadsBackTheSame) {
  std::vector<StoredFile> files = {{"a.obj", 10}, {"b/c.mtl", 3}};
  std::string text = ManifestText(kId, {"cube", "a.obj", &files, Precision::kFast, "0123456789abcdef", 42});
  absl::StatusOr<Manifest> m = ParseManifest(text, kId);
  ASSERT_TRUE(m.ok()) << m.status() << "\n" << text;
  EXPECT_EQ(m->name, "cube");
  EXPECT_EQ(m->main_file, "a.obj");
  EXPECT_EQ(m->precision, Precision::kFast);
  EXPECT_EQ(m->generation, "0123456789abcdef");
  EXPECT_EQ(m->first_version, 42u);
  ASSERT_EQ(m->files.size(), 2u);
  EXPECT_EQ(m->files[1].path, "b/c.mtl");
  EXPECT_EQ(m->files[1].size, 3u);
}

TEST(ManifestTest, MalformedManifestsAreDataLoss) {
  const std::string id = R"("id":")" + kId + R"(")";
  for (const std::string& text : {
           std::string(""), std::string("not json"), std::string("[]"), std::string("5"), std::string("{"),
           std::string(R"({"files":[]})"),                          // no id
           std::string(R"({"id":5,"files":[]})"),                   // id not a string
           "{" + id + "}",                                          // no files
           "{" + id + R"(,"files":{}})",                            // files not an array
           "{" + id + R"(,"files":[],"name":3})",                   // name not a string
           "{" + id + R"(,"files":[],"main_file":["a"]})",          // main_file not a string
           "{" + id + R"(,"files":[],"precision":"medium"})",       // no such precision
           "{" + id + R"(,"files":[],"generation":7})",             // generation not a string
           "{" + id + R"(,"files":[],"first_version":0})",          // versions start at 1
           "{" + id + R"(,"files":[],"first_version":-3})",
           "{" + id + R"(,"files":[],"first_version":2.5})",
           "{" + id + R"(,"files":[],"first_version":"7"})",
           "{" + id + R"(,"files":[5]})",                           // a file entry not an object
           "{" + id + R"(,"files":[{"path":"a.obj"}]})",            // no size
           "{" + id + R"(,"files":[{"size":3}]})",                  // no path
           "{" + id + R"(,"files":[{"path":"a.obj","size":-1}]})",  // a negative size
           "{" + id + R"(,"files":[{"path":"a.obj","size":"3"}]})",
           "{" + id + R"(,"files":[{"path":7,"size":3}]})",
       }) {
    absl::Status s = Parse(text);
    EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss) << text << ": " << s;
  }
}

TEST(ManifestTest, AManifestOfAnotherSceneIsRefused) {
  absl::StatusOr<Manifest> m = ParseManifest(Good(), std::string(64, 'b'));
  EXPECT_EQ(m.status().code(), absl::StatusCode::kDataLoss);
  EXPECT_THAT(m.status().message(), HasSubstr("another scene id"));
}

TEST(ManifestTest, OversizedFieldsAreRefusedAtTheirLimit) {
  const std::string head = R"({"id":")" + kId + R"(","files":[)";
  auto with_path = [&](const std::string& p) { return head + R"({"path":")" + p + R"(","size":1}]})"; };
  EXPECT_TRUE(Parse(with_path(std::string(512, 'p'))).ok());  // a path of 512 bytes is the longest
  EXPECT_EQ(Parse(with_path(std::string(513, 'p'))).code(), absl::StatusCode::kDataLoss);
  auto with_generation = [&](size_t n) { return head + R"(],"generation":")" + std::string(n, 'f') + R"("})"; };
  EXPECT_TRUE(Parse(with_generation(64)).ok());
  EXPECT_EQ(Parse(with_generation(65)).code(), absl::StatusCode::kDataLoss);
  auto with_version = [&](uint64_t v) { return head + R"(],"first_version":)" + std::to_string(v) + "}"; };
  EXPECT_TRUE(Parse(with_version(uint64_t{1} << 62)).ok());
  EXPECT_EQ(Parse(with_version((uint64_t{1} << 62) + 1)).code(), absl::StatusCode::kDataLoss);
  EXPECT_EQ(Parse(with_version(UINT64_MAX)).code(), absl::StatusCode::kDataLoss);
  // A size is the file's own: any uint64 is read as it is (the hash check catches a lie).
  absl::StatusOr<Manifest> big = ParseManifest(head + R"({"path":"a.obj","size":18446744073709551615}]})", kId);
  ASSERT_TRUE(big.ok()) << big.status();
  EXPECT_EQ(big->files[0].size, UINT64_MAX);
}

TEST(ManifestTest, AReferenceOutsideTheUploadIsRefused) {
  const std::string head = R"({"id":")" + kId + R"(","files":[)";
  for (const std::string p : {"../secret", "/etc/passwd", "a/../../b", "a/..", "./a.obj", "a/./b", "a\\\\b", "", "a/"}) {
    std::string as_file = head + R"({"path":")" + p + R"(","size":1}]})";
    EXPECT_EQ(Parse(as_file).code(), absl::StatusCode::kDataLoss) << "file path '" << p << "'";
    std::string as_main = head + R"(],"main_file":")" + p + R"("})";
    if (!p.empty()) {
      EXPECT_EQ(Parse(as_main).code(), absl::StatusCode::kDataLoss) << "main_file '" << p << "'";
    }
  }
  // A NUL inside a path (JSON can carry one) would cut it short at the file system.
  EXPECT_EQ(Parse(head + R"({"path":"a.obj\u0000/../../x","size":1}]})").code(), absl::StatusCode::kDataLoss);
  // Inside the upload: a plain nested path is fine, and so is a name that merely contains dots.
  EXPECT_TRUE(Parse(head + R"({"path":"a/b/c..d.bin","size":1}]})").ok());
}

TEST(ManifestTest, UnknownFieldsAreIgnored) {
  // A newer server's manifest (or a hand-edited one) with fields this one does not know still
  // loads, with the fields it knows as written.
  absl::StatusOr<Manifest> m = ParseManifest(Good(R"(,"future":{"x":[1,2]},"files_v9":7)"), kId);
  ASSERT_TRUE(m.ok()) << m.status();
  EXPECT_EQ(m->name, "room");
  EXPECT_EQ(m->files.size(), 2u);
  absl::StatusOr<Manifest> f =
      ParseManifest(R"({"id":")" + kId + R"(","files":[{"path":"a.obj","size":2,"sha256":"ab","mtime":5}]})", kId);
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ(f->files[0].size, 2u);
}

TEST(ManifestTest, ChangingThePrecisionKeepsEveryOtherField) {
  absl::StatusOr<std::string> fast = WithPrecision(Good(R"(,"future":1)"), Precision::kFast);
  ASSERT_TRUE(fast.ok());
  absl::StatusOr<Manifest> m = ParseManifest(*fast, kId);
  ASSERT_TRUE(m.ok()) << m.status();
  EXPECT_EQ(m->precision, Precision::kFast);
  EXPECT_EQ(m->generation, "00ff00ff00ff00ff");
  EXPECT_EQ(m->first_version, 7u);
  EXPECT_THAT(*fast, HasSubstr("future"));
  absl::StatusOr<std::string> none = WithPrecision(*fast, std::nullopt);
  ASSERT_TRUE(none.ok());
  EXPECT_FALSE(ParseManifest(*none, kId)->precision.has_value());
  EXPECT_EQ(WithPrecision("[1]", Precision::kFast).status().code(), absl::StatusCode::kDataLoss);
}

TEST(ManifestTest, ADamagedManifestStillGivesItsIdentity) {
  // Truncated mid-file: not a manifest any more, but its first fields say which upload it was.
  srdh::testing::TempDir dir;
  ScenePaths scene(dir.path().string());
  std::string text = ManifestText(kId, {"room", "room.gltf", nullptr, std::nullopt, "0123456789abcdef", 9});
  size_t cut = text.find("\"name\"");  // the fields are written sorted: name is the last
  ASSERT_NE(cut, std::string::npos);
  ASSERT_LT(text.find("\"generation\""), cut);
  ASSERT_LT(text.find("\"first_version\""), cut);
  std::ofstream(scene.Manifest()) << text.substr(0, cut);
  EXPECT_FALSE(ReadManifest(scene, kId).ok());
  StoredIdentity who{"x", std::nullopt, "", 1};
  RecoverIdentity(scene, &who);
  EXPECT_EQ(who.generation, "0123456789abcdef");
  EXPECT_EQ(who.first_version, 9u);
}

TEST(ManifestTest, TombstonesKeepTheHighestVersion) {
  srdh::testing::TempDir dir;
  StoreLayout layout(dir.path().string());
  EXPECT_EQ(TombstoneVersion(layout, kId), 0u);
  ASSERT_TRUE(WriteTombstone(layout, kId, 12).ok());
  EXPECT_EQ(TombstoneVersion(layout, kId), 12u);
  EXPECT_EQ(TombstoneVersion(layout, std::string(64, 'c')), 0u);
  RemoveTombstone(layout, kId);
  EXPECT_EQ(TombstoneVersion(layout, kId), 0u);
}

}  // namespace
}  // namespace srdh::service
