// The replicas' rebuild claim (replica/rebuild_claim.h) in process, over one scene directory:
// one claimant at a time, a lease whose holder died is free again, and a claim that finds a
// tree stored since its request ends with it instead of building twice.
#include <gtest/gtest.h>

#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include "core/bvh/tree_file.h"
#include "engine/next_snapshot.h"
#include "replica/rebuild_claim.h"
#include "test_env.h"

namespace srdh::service {
namespace {
namespace fs = std::filesystem;

using srdh::testing::ReadText;
using srdh::testing::TempDir;

const std::string kId(64, 'd');

class RebuildClaimTest : public ::testing::Test {
 protected:
  void SetUp() override { fs::create_directories(scene_.dir()); }
  /// A snapshot whose SRDH tree (here its SAH tree: the claim stores whatever tree it is
  /// given) serves as `version`.
  static SceneSnapshot Built(uint64_t version) {
    auto scene = std::make_shared<Scene>();
    std::mt19937 rng(7);
    std::uniform_real_distribution<float> u(0, 1);
    for (uint32_t t = 0; t < 64; ++t) {
      for (uint32_t k = 0; k < 3; ++k) {
        scene->positions.push_back({u(rng), u(rng), u(rng)});
        scene->indices.push_back(3 * t + k);
      }
    }
    absl::StatusOr<std::shared_ptr<SceneSnapshot>> first = MakeFirstSnapshot(scene);
    EXPECT_TRUE(first.ok()) << first.status();
    SceneSnapshot snap = **first;
    snap.srdh = snap.sah;
    SetVersion(snap, version);
    return snap;
  }

  TempDir dir_;
  ScenePaths scene_{StoreLayout(dir_.path().string()).Scene(kId)};
};

TEST_F(RebuildClaimTest, OneClaimantAtATime) {
  absl::StatusOr<std::optional<RebuildClaim>> a = RebuildClaim::TryClaim(scene_, "a", "rb-1");
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(a->has_value());
  absl::StatusOr<std::optional<RebuildClaim>> b = RebuildClaim::TryClaim(scene_, "b", "rb-2");
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_FALSE(b->has_value()) << "the lease is held";
  EXPECT_EQ(RebuildClaim::Holder(scene_), "replica a job rb-1") << "who the other waits for";
  a->reset();  // a's job ends
  absl::StatusOr<std::optional<RebuildClaim>> again = RebuildClaim::TryClaim(scene_, "b", "rb-2");
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(again->has_value()) << "free once its holder lets go";
  EXPECT_EQ(RebuildClaim::Holder(scene_), "replica b job rb-2");
}

TEST_F(RebuildClaimTest, ARequestIsOrphanedOnlyWhileNoOneHoldsTheLease) {
  EXPECT_FALSE(RebuildClaim::Orphaned(scene_)) << "no request";
  ASSERT_TRUE(RebuildClaim::Request(scene_, "rb-1", "a").ok());
  EXPECT_EQ(ReadText(scene_.RebuildWanted()), "job rb-1 replica a\n");
  EXPECT_TRUE(RebuildClaim::Orphaned(scene_)) << "asked for, and no builder holds the lease";
  {
    absl::StatusOr<std::optional<RebuildClaim>> a = RebuildClaim::TryClaim(scene_, "a", "rb-1");
    ASSERT_TRUE(a.ok() && a->has_value());
    EXPECT_FALSE(RebuildClaim::Orphaned(scene_)) << "its builder is alive";
    EXPECT_FALSE((*a)->Answered());
    (*a)->Finish();
    EXPECT_TRUE((*a)->Answered());
  }
  EXPECT_FALSE(RebuildClaim::Orphaned(scene_)) << "answered";
  ASSERT_TRUE(RebuildClaim::Request(scene_, "rb-2", "a").ok());
  RebuildClaim::Drop(scene_);  // one that can never run
  EXPECT_FALSE(fs::exists(scene_.RebuildWanted()));
  EXPECT_FALSE(RebuildClaim::Orphaned(scene_));
}

TEST_F(RebuildClaimTest, ALeaseWhoseHolderDiedIsFreeAgain) {
  // Left behind with its holder's text but no lock (a holder long gone): free.
  std::ofstream(scene_.RebuildLease()) << "replica gone job rb-0\n";
  ASSERT_TRUE(RebuildClaim::Request(scene_, "rb-0", "gone").ok());
  EXPECT_TRUE(RebuildClaim::Orphaned(scene_));

  // A holder killed -9 while it holds the lease: the kernel lets go of it.
  int ready[2];
  ASSERT_EQ(::pipe(ready), 0);
  pid_t child = ::fork();
  ASSERT_GE(child, 0);
  if (child == 0) {
    absl::StatusOr<std::optional<RebuildClaim>> c = RebuildClaim::TryClaim(scene_, "doomed", "rb-9");
    char ok = c.ok() && c->has_value() ? 1 : 0;
    (void)!::write(ready[1], &ok, 1);
    for (;;) ::pause();
  }
  char ok = 0;
  ASSERT_EQ(::read(ready[0], &ok, 1), 1);
  ASSERT_EQ(ok, 1) << "the child claimed the scene";
  EXPECT_FALSE(RebuildClaim::Orphaned(scene_)) << "its holder is alive";
  absl::StatusOr<std::optional<RebuildClaim>> mine = RebuildClaim::TryClaim(scene_, "live", "rb-10");
  ASSERT_TRUE(mine.ok());
  EXPECT_FALSE(mine->has_value());
  EXPECT_EQ(RebuildClaim::Holder(scene_), "replica doomed job rb-9");
  ::kill(child, SIGKILL);
  int status = 0;
  ASSERT_EQ(::waitpid(child, &status, 0), child);
  ::close(ready[0]);
  ::close(ready[1]);
  EXPECT_TRUE(RebuildClaim::Orphaned(scene_)) << "its holder died with the request unanswered";
  absl::StatusOr<std::optional<RebuildClaim>> taken = RebuildClaim::TryClaim(scene_, "live", "rb-10");
  ASSERT_TRUE(taken.ok());
  EXPECT_TRUE(taken->has_value()) << "taken over";
  EXPECT_EQ(RebuildClaim::Holder(scene_), "replica live job rb-10");
}

TEST_F(RebuildClaimTest, ATreeStoredSinceTheRequestAnswersIt) {
  // a asks while the store holds no tree.
  ASSERT_TRUE(RebuildClaim::Request(scene_, "rb-a", "a").ok());
  const uint64_t at_request = RebuildClaim::StoredVersion(scene_);
  EXPECT_EQ(at_request, 0u);
  {
    // b claims first (it took a's request over), builds v5, stores it and answers the request.
    absl::StatusOr<std::optional<RebuildClaim>> b = RebuildClaim::TryClaim(scene_, "b", "rb-b");
    ASSERT_TRUE(b.ok() && b->has_value());
    EXPECT_FALSE((*b)->BuiltSince(at_request)) << "nothing stored yet";
    ASSERT_TRUE((*b)->RecordVersion(5).ok());
    ASSERT_TRUE((*b)->StoreTree(kId, Built(5)).ok());
    (*b)->Finish();
  }
  EXPECT_EQ(RebuildClaim::StoredVersion(scene_), 5u);
  absl::StatusOr<std::optional<RebuildClaim>> a = RebuildClaim::TryClaim(scene_, "a", "rb-a");
  ASSERT_TRUE(a.ok() && a->has_value());
  EXPECT_TRUE((*a)->Answered());
  EXPECT_TRUE((*a)->BuiltSince(at_request)) << "v5 was built after a's request: it answers, nothing is built twice";
  EXPECT_FALSE((*a)->BuiltSince(5)) << "a request made when v5 was stored wants a newer tree";

  // A request asked for again is outstanding: a tree stored before it does not answer it.
  ASSERT_TRUE(RebuildClaim::Request(scene_, "rb-a2", "a").ok());
  EXPECT_FALSE((*a)->Answered());
  EXPECT_FALSE((*a)->BuiltSince(at_request));
}

TEST_F(RebuildClaimTest, VersionsNeverGoBack) {
  absl::StatusOr<std::optional<RebuildClaim>> c = RebuildClaim::TryClaim(scene_, "a", "rb-1");
  ASSERT_TRUE(c.ok() && c->has_value());
  EXPECT_EQ((*c)->HighestVersion(), 0u);
  ASSERT_TRUE((*c)->RecordVersion(3).ok());
  ASSERT_TRUE((*c)->StoreTree(kId, Built(3)).ok());
  EXPECT_EQ((*c)->HighestVersion(), 3u);
  ASSERT_TRUE((*c)->RecordVersion(9).ok());  // recorded first; the tree of v9 never got written
  EXPECT_EQ((*c)->HighestVersion(), 9u) << "the record is above the stored tree";
  EXPECT_EQ(RebuildClaim::StoredVersion(scene_), 3u) << "the stored tree is still v3";
  // A damaged tree file: its version unreadable, the record still bounds the next one.
  std::ofstream(scene_.SrdhTree(), std::ios::trunc) << "not a tree";
  EXPECT_EQ(RebuildClaim::StoredVersion(scene_), 0u);
  EXPECT_FALSE((*c)->BuiltSince(0));
  EXPECT_GE((*c)->HighestVersion(), 9u);
}

TEST_F(RebuildClaimTest, ADeletedSceneCannotBeClaimed) {
  fs::remove_all(scene_.dir());
  absl::StatusOr<std::optional<RebuildClaim>> c = RebuildClaim::TryClaim(scene_, "a", "rb-1");
  EXPECT_FALSE(c.ok()) << "no lease file can be made in a directory that is gone";
  EXPECT_FALSE(fs::exists(scene_.dir())) << "claiming never brings the scene's directory back";
  EXPECT_FALSE(RebuildClaim::Orphaned(scene_));
}

}  // namespace
}  // namespace srdh::service
