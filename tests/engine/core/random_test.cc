// Tests of engine/core/random: the generator is xoshiro256** seeded through SplitMix64, so its
// output is pinned to values computed independently from the published algorithm.
#include "engine/core/random.h"

#include <cmath>
#include <cstdint>
#include <cstring>
#include <set>
#include <vector>

#include "gtest/gtest.h"

namespace blurr {
namespace {

TEST(RngTest, MatchesPublishedXoshiro256StarStar) {
  // Reference values from an independent implementation of SplitMix64 + xoshiro256**.
  Rng zero(0);
  EXPECT_EQ(zero.NextU64(), 0x99ec5f36cb75f2b4ull);
  EXPECT_EQ(zero.NextU64(), 0xbf6e1f784956452aull);
  EXPECT_EQ(zero.NextU64(), 0x1a5f849d4933e6e0ull);
  EXPECT_EQ(zero.NextU64(), 0x6aa594f1262d2d2cull);
  Rng answer(42);
  EXPECT_EQ(answer.NextU64(), 0x15780b2e0c2ec716ull);
  EXPECT_EQ(answer.NextU64(), 0x6104d9866d113a7eull);
  EXPECT_EQ(answer.NextU64(), 0xae17533239e499a1ull);
  EXPECT_EQ(answer.NextU64(), 0xecb8ad4703b360a1ull);
  // Uniform keeps the top 24 bits.
  Rng seven(7);
  EXPECT_EQ(seven.Uniform(), 0.7005764245986938f);
  EXPECT_EQ(seven.Uniform(), 0.2787511944770813f);
  EXPECT_EQ(seven.Uniform(), 0.8396274447441101f);
}

TEST(RngTest, SameSeedSameStream) {
  Rng a(123), b(123), c(124);
  std::vector<float> na(1001), nb(1001), nc(1001);  // odd count exercises the Box-Muller spare
  a.FillNormal(na.data(), na.size(), 0.5f);
  b.FillNormal(nb.data(), nb.size(), 0.5f);
  c.FillNormal(nc.data(), nc.size(), 0.5f);
  EXPECT_EQ(std::memcmp(na.data(), nb.data(), na.size() * sizeof(float)), 0);
  EXPECT_NE(std::memcmp(na.data(), nc.data(), na.size() * sizeof(float)), 0);
  EXPECT_EQ(a.NextU64(), b.NextU64());
  // Interleaving calls of different kinds is deterministic too.
  Rng d(9), e(9);
  for (int i = 0; i < 100; ++i) {
    ASSERT_EQ(d.Uniform(), e.Uniform());
    ASSERT_EQ(d.Normal(), e.Normal());
    ASSERT_EQ(d.NextU64(), e.NextU64());
  }
}

TEST(RngTest, UniformRangeAndMoments) {
  Rng rng(5);
  double sum = 0;
  constexpr int kN = 200000;
  for (int i = 0; i < kN; ++i) {
    const float u = rng.Uniform();
    ASSERT_GE(u, 0.0f);
    ASSERT_LT(u, 1.0f);
    sum += u;
  }
  EXPECT_NEAR(sum / kN, 0.5, 0.005);
}

TEST(RngTest, NormalMoments) {
  Rng rng(11);
  constexpr int kN = 200000;
  std::vector<float> x(kN);
  rng.FillNormal(x.data(), x.size(), 2.0f);
  double sum = 0, sum_sq = 0;
  for (float v : x) {
    ASSERT_TRUE(std::isfinite(v));
    sum += v;
    sum_sq += static_cast<double>(v) * v;
  }
  const double mean = sum / kN;
  const double var = sum_sq / kN - mean * mean;
  EXPECT_NEAR(mean, 0.0, 0.02);
  EXPECT_NEAR(var, 4.0, 0.06);
}

TEST(RngTest, DeriveSeedSeparatesStreams) {
  const char a[] = "layer0.q";
  const char b[] = "layer0.k";
  EXPECT_EQ(DeriveSeed(1, a, sizeof(a) - 1), DeriveSeed(1, a, sizeof(a) - 1));
  EXPECT_NE(DeriveSeed(1, a, sizeof(a) - 1), DeriveSeed(1, b, sizeof(b) - 1));
  EXPECT_NE(DeriveSeed(1, a, sizeof(a) - 1), DeriveSeed(2, a, sizeof(a) - 1));
  EXPECT_NE(DeriveSeed(1, a, sizeof(a) - 1), DeriveSeed(1, a, sizeof(a) - 2));  // prefix differs
  std::set<uint64_t> seeds;
  for (uint64_t s = 0; s < 1000; ++s) seeds.insert(DeriveSeed(s, a, sizeof(a) - 1));
  EXPECT_EQ(seeds.size(), 1000u);
}

}  // namespace
}  // namespace blurr
