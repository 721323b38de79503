// .rays/.occ files and ray validation.
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>

#include "core/rays/ray_check.h"
#include "core/rays/ray_io.h"
#include "test_env.h"

namespace srdh {
namespace {

using ::testing::HasSubstr;
constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

Ray Good() { return {{0, 0, 0}, 0, {0, 0, 1}, kInf}; }

TEST(RayIoTest, RoundTripKeepsEveryBit) {
  srdh::testing::TempDir dir;
  std::vector<Ray> rays = {Good(), {{1e7f, -1e-7f, 3}, 1e-4f, {-0.0f, 1e-30f, 2}, 5}};
  ASSERT_TRUE(WriteRaysFile(dir / "a.rays", rays).ok());
  absl::StatusOr<std::vector<Ray>> back = ReadRaysFile(dir / "a.rays");
  ASSERT_TRUE(back.ok()) << back.status();
  ASSERT_EQ(back->size(), 2u);
  EXPECT_EQ(std::memcmp(back->data(), rays.data(), 64), 0);
  EXPECT_EQ(std::filesystem::file_size(dir / "a.rays"), 64u);
  std::vector<uint8_t> occ = {1, 0, 1};
  ASSERT_TRUE(WriteOccFile(dir / "a.occ", occ).ok());
  EXPECT_EQ(*ReadOccFile(dir / "a.occ"), occ);
}

TEST(RayIoTest, EachBadRayIsNamedByIndexAndFault) {
  struct Case { Ray bad; const char* fault; };
  std::vector<Case> cases = {
      {{{kNaN, 0, 0}, 0, {0, 0, 1}, 1}, "origin is NaN or infinite"},
      {{{0, kInf, 0}, 0, {0, 0, 1}, 1}, "origin is NaN or infinite"},
      {{{0, 0, 0}, 0, {0, kNaN, 1}, 1}, "direction is NaN or infinite"},
      {{{0, 0, 0}, 0, {0, 0, 0}, 1}, "direction is zero"},
      {{{0, 0, 0}, 2, {0, 0, 1}, 1}, "tmin is greater than tmax"},
      {{{0, 0, 0}, -1, {0, 0, 1}, 1}, "tmin is negative"},
      {{{0, 0, 0}, 0, {0, 0, 1}, kNaN}, "NaN"},
      {{{0, 0, 0}, kNaN, {0, 0, 1}, 1}, "NaN"},
      {{{0, 0, 0}, kInf, {0, 0, 1}, kInf}, "tmin is infinite"},
      {{{0, 0, 2e18f}, 0, {0, 0, 1}, 1}, "origin has a component beyond"},
      {{{0, 0, 0}, 0, {-2e18f, 0, 1}, 1}, "direction has a component beyond"},
      {{{0, 0, 0}, 0, {0, -kInf, 1}, 1}, "direction is NaN or infinite"},
  };
  for (const Case& c : cases) {
    std::vector<Ray> rays = {Good(), Good(), c.bad, c.bad};
    absl::Status s = ValidateRays(rays);
    ASSERT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.fault;
    EXPECT_THAT(std::string(s.message()), HasSubstr("ray 2: "));
    EXPECT_THAT(std::string(s.message()), HasSubstr(c.fault));
  }
  // tmin == tmax, a tmin of -0, an infinite tmax, a denormal direction and the largest
  // components are allowed; one bad ray among many valid ones is still found.
  std::vector<Ray> ok = {Good(), {{0, 0, 0}, 0, {1, 0, 0}, 0}, {{0, 0, 0}, -0.0f, {0, 0, 1}, kInf},
                         {{0, 0, 0}, 0, {0, 1e-40f, 0}, 1}, {{1.8e18f, -1.8e18f, 0}, 0, {1.8e18f, 0, 0}, 1}};
  EXPECT_TRUE(ValidateRays(ok).ok());
  std::vector<Ray> many(10000, Good());
  many[7777].dir = {0, 0, 0};
  EXPECT_THAT(std::string(ValidateRays(many).message()), HasSubstr("ray 7777: direction is zero"));
  // Each case through the four-ray column check too (RaysPassChecks4 and RayPassesChecks agree
  // on every lane), and with the good ones.
  for (const Case& c : cases) {
    const Ray four[4] = {Good(), c.bad, ok[3], ok[4]};
    __m128 col[8];
    for (int k = 0; k < 8; ++k)
      col[k] = _mm_setr_ps(reinterpret_cast<const float*>(&four[0])[k], reinterpret_cast<const float*>(&four[1])[k],
                           reinterpret_cast<const float*>(&four[2])[k], reinterpret_cast<const float*>(&four[3])[k]);
    EXPECT_EQ(RaysPassChecks4(col[0], col[1], col[2], col[3], col[4], col[5], col[6], col[7]), 0b1101) << c.fault;
    EXPECT_FALSE(RayPassesChecks(c.bad)) << c.fault;
  }
  for (const Ray& r : ok) EXPECT_TRUE(RayPassesChecks(r));
}

TEST(RayIoTest, BytesThatAreNotAlignedAsRaysParseTheSame) {
  std::vector<Ray> many(3000, Good());
  many[2345].dir = {0, 0, 0};
  std::vector<uint8_t> bytes(1 + many.size() * sizeof(Ray));
  std::memcpy(bytes.data() + 1, many.data(), many.size() * sizeof(Ray));
  absl::StatusOr<std::vector<Ray>> parsed = ParseRays({bytes.data() + 1, many.size() * sizeof(Ray)}, "rays");
  EXPECT_THAT(std::string(parsed.status().message()), HasSubstr("rays: ray 2345: direction is zero"));
  many[2345] = Good();
  many[7].tmax = 3;
  std::memcpy(bytes.data() + 1, many.data(), many.size() * sizeof(Ray));
  parsed = ParseRays({bytes.data() + 1, many.size() * sizeof(Ray)}, "rays");
  ASSERT_TRUE(parsed.ok()) << parsed.status();
  EXPECT_EQ(std::memcmp(parsed->data(), many.data(), many.size() * sizeof(Ray)), 0);
}

TEST(RayIoTest, WrongSizesAndMissingFiles) {
  srdh::testing::TempDir dir;
  srdh::testing::WriteText(dir / "odd.rays", std::string(33, '\0'));
  absl::StatusOr<std::vector<Ray>> r = ReadRaysFile(dir / "odd.rays");
  ASSERT_FALSE(r.ok());
  EXPECT_THAT(std::string(r.status().message()), HasSubstr("33 bytes is not a whole number of 32-byte rays"));
  EXPECT_THAT(std::string(r.status().message()), HasSubstr("odd.rays"));
  EXPECT_EQ(ReadRaysFile(dir / "none.rays").status().code(), absl::StatusCode::kNotFound);
  srdh::testing::WriteText(dir / "bad.occ", std::string("\x01\x02", 2));
  EXPECT_THAT(std::string(ReadOccFile(dir / "bad.occ").status().message()), HasSubstr("byte 1 is 2"));
  // An empty file is an empty, valid batch.
  srdh::testing::WriteText(dir / "empty.rays", "");
  EXPECT_TRUE(ReadRaysFile(dir / "empty.rays").ok());
}

TEST(RayIoTest, FailedWriteLeavesTheOldFileWhole) {
  srdh::testing::TempDir dir;
  std::vector<Ray> rays = {Good()};
  ASSERT_TRUE(WriteRaysFile(dir / "keep.rays", rays).ok());
  EXPECT_FALSE(WriteRaysFile(dir / "no-such-dir/x.rays", rays).ok());
  EXPECT_EQ(ReadRaysFile(dir / "keep.rays")->size(), 1u);
  for (const auto& e : std::filesystem::directory_iterator(dir.path()))
    EXPECT_EQ(e.path().filename().string().find(".tmp."), std::string::npos) << "temporary file left behind";
}

}  // namespace
}  // namespace srdh
