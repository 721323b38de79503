// Builder invariants of the SAH tree.
#include <gtest/gtest.h>

#include "core/bvh/sah_builder.h"
#include "core/bvh/traverse.h"
#include "core/scene/loaders.h"
#include "test_env.h"

namespace srdh {
namespace {

TEST(NodeTest, LayoutIs32Bytes) {
  EXPECT_EQ(sizeof(Node), 32u);
  EXPECT_EQ(alignof(Node), 32u);
  EXPECT_EQ(sizeof(LeafTriangle), 40u);
}

void ExpectInvariants(const std::string& path, bool spatial_splits) {
  absl::StatusOr<Scene> scene = LoadScene(path);
  ASSERT_TRUE(scene.ok()) << scene.status();
  SahBuildOptions o;
  o.spatial_splits = spatial_splits;
  double ms = 0;
  absl::StatusOr<Bvh> bvh = BuildSahBvh(*scene, o, &ms);
  ASSERT_TRUE(bvh.ok()) << bvh.status();
  EXPECT_GT(ms, 0);
  absl::Status valid = ValidateBvh(*bvh, *scene, spatial_splits);
  EXPECT_TRUE(valid.ok()) << path << ": " << valid;
  EXPECT_LE(bvh->depth, kMaxTreeDepth);
  EXPECT_EQ(bvh->nodes.size(), 2 * bvh->LeafCount() - 1);
  if (!spatial_splits) {
    EXPECT_EQ(bvh->triangles.size(), scene->TriangleCount());
  }
  // Left child has the smaller centre on the node's axis (front-to-back relies on it).
  for (size_t i = 0; i < bvh->nodes.size(); ++i) {
    const Node& n = bvh->nodes[i];
    if (n.IsLeaf()) continue;
    ASSERT_LE(bvh->nodes[i + 1].Box().Center()[n.axis], bvh->nodes[n.offset].Box().Center()[n.axis]) << i;
  }
}

TEST(SahBuilderTest, InvariantsOnBundledScenes) {
  for (const std::string& name : srdh::testing::BundledSceneNames())
    ExpectInvariants(srdh::testing::BundledScenes() + "/" + name, false);
}

TEST(SahBuilderTest, InvariantsOnSharedScenes) {
  SRDH_NEED_SHARED_SCENES();
  for (const std::string& name : srdh::testing::SharedSceneNames())
    ExpectInvariants(srdh::testing::SharedScenes() + "/" + name, false);
}

TEST(SahBuilderTest, SpatialSplitsKeepEveryTriangleInSomeLeaf) {
  SRDH_NEED_SHARED_SCENES();
  ExpectInvariants(srdh::testing::BundledScenes() + "/foliage", true);
  ExpectInvariants(srdh::testing::SharedScenes() + "/sponza-dabrovic", true);
}

TEST(SahBuilderTest, ValidatorCatchesBrokenTrees) {
  Scene scene = *LoadScene(srdh::testing::BundledScenes() + "/room");
  Bvh bvh = *BuildSahBvh(scene);
  ASSERT_TRUE(ValidateBvh(bvh, scene).ok());
  Bvh dup = bvh;
  dup.triangles[1] = dup.triangles[0];  // one triangle twice, another lost
  EXPECT_FALSE(ValidateBvh(dup, scene).ok());
  Bvh grown = bvh;
  grown.nodes[1].bounds[3] += 100;  // a child sticking out of its parent
  EXPECT_FALSE(ValidateBvh(grown, scene).ok());
}

TEST(SahBuilderTest, SingleTriangleSceneIsOneLeaf) {
  Scene s;
  s.source = "one";
  s.positions = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}};
  s.indices = {0, 1, 2};
  absl::StatusOr<Bvh> bvh = BuildSahBvh(s);
  ASSERT_TRUE(bvh.ok()) << bvh.status();
  EXPECT_EQ(bvh->nodes.size(), 1u);
  EXPECT_TRUE(bvh->nodes[0].IsLeaf());
  EXPECT_TRUE(ValidateBvh(*bvh, s).ok());
}

}  // namespace
}  // namespace srdh
