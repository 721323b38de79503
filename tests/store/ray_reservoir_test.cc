// RayReservoir (store/ray_reservoir.h) in memory: what counts toward the next rebuild. Every
// submitted ray does; a sampled one only once it enters the set, so that a steady stream of
// traffic into a full set rebuilds ever more rarely rather than every quarter set.
#include <gtest/gtest.h>

#include <vector>

#include "store/layout.h"
#include "store/ray_reservoir.h"

namespace srdh::service {
namespace {

std::vector<Ray> SomeRays(size_t n) {
  std::vector<Ray> rays(n);
  for (size_t i = 0; i < n; ++i) rays[i] = Ray{{static_cast<float>(i), 0, 0}, 0, {0, 0, 1}, 1};
  return rays;
}

TEST(RayReservoirTest, TrafficCountsTowardARebuildAsItEntersTheSet) {
  constexpr uint64_t kCap = 1000;
  RayReservoir r(ScenePaths("/nonexistent"), "id", "replica", kCap, [] { return true; });
  ASSERT_TRUE(r.Add(SomeRays(600), kCap).ok());
  EXPECT_EQ(r.SinceBuild(), 600u) << "below the cap every ray enters";
  ASSERT_TRUE(r.Add(SomeRays(600), kCap).ok());
  EXPECT_EQ(r.LocalSize(), kCap);
  const uint64_t at_full = r.SinceBuild();
  EXPECT_GT(at_full, 1000u);
  EXPECT_LT(at_full, 1200u) << "of the 200 offered past the cap, about 1000/1100 of each enters";
  r.MarkBuilt();
  // 99,000 more rays offered to a full set of 1,000 after 1,200: about 1000 ln(100200/1200),
  // some 4,400, enter; every one offered would be 99,000.
  for (int i = 0; i < 99; ++i) ASSERT_TRUE(r.Add(SomeRays(1000), kCap).ok());
  EXPECT_GT(r.SinceBuild(), 3500u);
  EXPECT_LT(r.SinceBuild(), 5500u);
  EXPECT_EQ(r.LocalSize(), kCap);
}

}  // namespace
}  // namespace srdh::service
