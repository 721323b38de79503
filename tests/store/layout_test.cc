// StoreLayout (store/layout.h): every path of the data directory as docs/design.md lists it,
// and no name from outside (a client's scene id, a replica name, an upload's file path)
// turning into a path outside the data directory or onto another scene's files.
#include <gtest/gtest.h>

#include <filesystem>
#include <string>
#include <vector>

#include "store/layout.h"

namespace srdh::service {
namespace {
namespace fs = std::filesystem;

const std::string kRoot = "/srv/srdh";
const std::string kId = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";

/// Whether `path`, taken as the file system would (lexically), lies strictly inside `dir`.
bool Inside(const std::string& dir, const std::string& path) {
  fs::path rel = fs::path(path).lexically_normal().lexically_relative(fs::path(dir).lexically_normal());
  return !rel.empty() && *rel.begin() != ".." && rel != ".";
}

TEST(StoreLayoutTest, EveryPathIsWhereTheDesignSaysItIs) {
  StoreLayout layout(kRoot);
  const std::string scene = kRoot + "/scenes/" + kId;
  ScenePaths s = layout.Scene(kId);
  EXPECT_EQ(layout.Scenes(), kRoot + "/scenes");
  EXPECT_EQ(s.dir(), scene);
  EXPECT_EQ(s.Files(), scene + "/files");
  EXPECT_EQ(s.File("tex/wood.png"), scene + "/files/tex/wood.png");
  EXPECT_EQ(s.Manifest(), scene + "/manifest.json");
  EXPECT_EQ(s.SahTree(), scene + "/sah.tree");
  EXPECT_EQ(s.SrdhTree(), scene + "/srdh.tree");
  EXPECT_EQ(s.RayParts(), scene + "/rays");
  EXPECT_EQ(s.Part("r1"), scene + "/rays/r1.rays");
  EXPECT_EQ(s.PartSeen("r1"), scene + "/rays/r1.seen");
  EXPECT_EQ(s.RebuildWanted(), scene + "/rebuild.wanted");
  EXPECT_EQ(s.RebuildLease(), scene + "/rebuild.lease");
  EXPECT_EQ(layout.Staging(), kRoot + "/staging");
  EXPECT_EQ(layout.StagingOf("r1"), kRoot + "/staging/r1");
  EXPECT_EQ(layout.Upload("r1", 3).dir(), kRoot + "/staging/r1/upload-3");
  EXPECT_EQ(layout.Upload("r1", 3).Manifest(), kRoot + "/staging/r1/upload-3/manifest.json");
  EXPECT_EQ(layout.Trash("r1", kId, 4), kRoot + "/staging/r1/deleted-" + kId + "-4");
  EXPECT_EQ(layout.Replicas(), kRoot + "/replicas");
  EXPECT_EQ(layout.ReplicaLock("r1"), kRoot + "/replicas/r1.lock");
  EXPECT_EQ(layout.Tombstones(), kRoot + "/tombstones");
  EXPECT_EQ(layout.Tombstone(kId), kRoot + "/tombstones/" + kId);
  // A trailing separator on --data-dir changes nothing.
  EXPECT_EQ(StoreLayout(kRoot + "/").Scene(kId).Manifest(), s.Manifest());
}

TEST(StoreLayoutTest, NamesFromOutsideStayInsideTheDataDirectory) {
  StoreLayout layout(kRoot);
  const std::vector<std::string> hostile = {
      "", ".", "..", "../..", "../../etc", "/etc/passwd", "a/b", "a/../..", std::string(64, '.'),
      "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcde/",  // 64 characters, one a '/'
      "0123456789ABCDEF0123456789ABCDEF0123456789ABCDEF0123456789ABCDEF",  // upper case: not an id
      kId + "/../..", std::string("ab\0cd", 5), "~root", "..\\..\\x", std::string(300, 'a')};
  for (const std::string& name : hostile) {
    SCOPED_TRACE("name '" + name + "'");
    ScenePaths s = layout.Scene(name);
    std::vector<std::string> paths = {s.dir(), s.Files(), s.File("a.obj"), s.Manifest(), s.SahTree(), s.SrdhTree(), s.RayParts(),
                                      s.RebuildWanted(), s.RebuildLease(), s.Part(name), s.PartSeen(name),
                                      layout.StagingOf(name), layout.Upload(name, 1).dir(), layout.Trash(name, name, 2),
                                      layout.ReplicaLock(name), layout.Tombstone(name), layout.Scene(kId).Part(name),
                                      layout.Scene(kId).File(name)};
    for (const std::string& p : paths) {
      EXPECT_TRUE(Inside(kRoot, p)) << p;
      EXPECT_EQ(p.find('\0'), std::string::npos) << p;
    }
    // Not a scene's directory, nor inside one: an invalid id finds no stored scene.
    EXPECT_FALSE(Inside(layout.Scene(kId).dir(), s.dir()));
    EXPECT_NE(s.dir(), layout.Scene(kId).dir());
    EXPECT_EQ(fs::path(s.dir()).parent_path(), fs::path(layout.Scenes())) << "an id is one path component below scenes/";
    EXPECT_FALSE(IsSceneIdName(fs::path(s.dir()).filename().string()));
    // An upload's file path that leaves files/ is found nowhere in the scene's other files.
    std::string f = layout.Scene(kId).File(name);
    EXPECT_TRUE(Inside(layout.Scene(kId).Files(), f)) << f;
  }
  // Another replica's name stays one file of rays/, however it is spelt.
  for (const std::string r : {"../../x", "a/b", ".hidden", ""}) {
    std::string p = layout.Scene(kId).Part(r);
    EXPECT_EQ(fs::path(p).parent_path(), fs::path(layout.Scene(kId).RayParts())) << p;
    EXPECT_NE(p, layout.Scene(kId).Part("local"));
  }
}

TEST(StoreLayoutTest, WhatANameMayBe) {
  EXPECT_TRUE(IsSceneIdName(kId));
  EXPECT_FALSE(IsSceneIdName(kId.substr(1)));
  EXPECT_FALSE(IsSceneIdName(kId + "0"));
  EXPECT_FALSE(IsSceneIdName(std::string(63, 'a') + "g"));
  EXPECT_FALSE(IsSceneIdName(std::string(63, 'a') + "A"));
  EXPECT_TRUE(ValidReplicaName("srdh-0"));
  EXPECT_TRUE(ValidReplicaName("a.b_c-D9"));
  EXPECT_TRUE(ValidReplicaName(std::string(64, 'r')));
  EXPECT_FALSE(ValidReplicaName(std::string(65, 'r')));
  EXPECT_FALSE(ValidReplicaName(""));
  EXPECT_FALSE(ValidReplicaName(".r"));
  EXPECT_FALSE(ValidReplicaName("a/b"));
  EXPECT_FALSE(ValidReplicaName("a b"));
  EXPECT_TRUE(SafeRelativePath("a/b/c.bin"));
  EXPECT_TRUE(SafeRelativePath("..a/b.."));
  EXPECT_TRUE(SafeRelativePath(std::string(512, 'x')));
  EXPECT_FALSE(SafeRelativePath(std::string(513, 'x')));
  for (const std::string& p : std::vector<std::string>{"", "/a", "../a", "a/../b", "a/./b", ".", "a/", "a\\b", std::string("a\0b", 3)})
    EXPECT_FALSE(SafeRelativePath(p)) << p;
}

}  // namespace
}  // namespace srdh::service
