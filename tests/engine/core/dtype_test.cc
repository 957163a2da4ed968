// Tests of engine/core/dtype: names, sizes, and the float <-> bf16 / f16 conversions, checked
// against independent references (exact rational arithmetic in double) and exhaustively over all
// 65536 half bit patterns.
#include "engine/core/dtype.h"

#include <bit>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "engine/core/random.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

float FromBits(uint32_t bits) { return std::bit_cast<float>(bits); }
uint32_t ToBits(float value) { return std::bit_cast<uint32_t>(value); }

bool IsBf16Nan(uint16_t bits) { return (bits & 0x7f80u) == 0x7f80u && (bits & 0x007fu) != 0; }
bool IsF16Nan(uint16_t bits) { return (bits & 0x7c00u) == 0x7c00u && (bits & 0x03ffu) != 0; }

// Reference round-to-nearest-even into a format whose values are given by `decode`: among the
// two candidates bracketing `value` (found by monotone bit-pattern search), take the nearer, ties to
// the even bit pattern. Works for finite non-NaN values of either sign; magnitudes past the largest
// finite value follow IEEE: round to infinity when |value| >= max + half an ulp of max.
template <typename Decode>
uint16_t ReferenceRound(float value, Decode decode, uint16_t max_finite_bits, uint16_t inf_bits) {
  const uint16_t sign = std::signbit(value) ? 0x8000u : 0u;
  const double magnitude = std::fabs(static_cast<double>(value));
  const double max_finite = decode(max_finite_bits);
  const double below_max = decode(static_cast<uint16_t>(max_finite_bits - 1));
  const double overflow_threshold = max_finite + (max_finite - below_max) / 2.0;
  if (magnitude >= overflow_threshold) return static_cast<uint16_t>(sign | inf_bits);
  // Largest non-negative pattern whose value <= magnitude.
  uint16_t lo = 0;
  uint16_t hi = max_finite_bits;
  while (lo < hi) {
    const uint16_t mid = static_cast<uint16_t>((lo + hi + 1) / 2);
    if (decode(mid) <= magnitude) {
      lo = mid;
    } else {
      hi = static_cast<uint16_t>(mid - 1);
    }
  }
  uint16_t result = lo;
  if (decode(lo) != magnitude) {
    const uint16_t up = static_cast<uint16_t>(lo + 1);
    const double down_gap = magnitude - decode(lo);
    const double up_gap = decode(up) - magnitude;  // up <= max_finite here or a tie below overflow
    if (up_gap < down_gap || (up_gap == down_gap && (up & 1u) == 0)) result = up;
  }
  return static_cast<uint16_t>(sign | result);
}

uint16_t ReferenceBf16(float value) {
  return ReferenceRound(
      value, [](uint16_t b) { return static_cast<double>(Bf16ToFloat(b)); }, 0x7f7f, 0x7f80);
}
uint16_t ReferenceF16(float value) {
  return ReferenceRound(
      value, [](uint16_t b) { return static_cast<double>(F16ToFloat(b)); }, 0x7bff, 0x7c00);
}

TEST(DTypeTest, SizesAndNames) {
  EXPECT_EQ(DTypeSize(DType::kF32), 4u);
  EXPECT_EQ(DTypeSize(DType::kBF16), 2u);
  EXPECT_EQ(DTypeSize(DType::kF16), 2u);
  EXPECT_EQ(DTypeSize(DType::kI32), 4u);
  EXPECT_EQ(DTypeSize(DType::kU8), 1u);
  for (DType dtype : {DType::kF32, DType::kBF16, DType::kF16, DType::kI32, DType::kU8}) {
    auto parsed = ParseDType(DTypeName(dtype));
    ASSERT_TRUE(parsed.ok()) << parsed.status();
    EXPECT_EQ(*parsed, dtype);
  }
  EXPECT_EQ(*ParseDType("BF16"), DType::kBF16);
  EXPECT_EQ(*ParseDType("F32"), DType::kF32);
  EXPECT_EQ(*ParseDType("U8"), DType::kU8);
  EXPECT_EQ(*ParseDType("I32"), DType::kI32);
  EXPECT_EQ(*ParseDType("F16"), DType::kF16);
  auto bad = ParseDType("f64");
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("f64"), absl::string_view::npos);
}

TEST(DTypeTest, Bf16RoundsToNearestEvenIncludingTies) {
  // 1.0 = 0x3f800000. Halfway to the next bf16 (0x3f81) is 0x3f808000: a tie, even is 0x3f80.
  EXPECT_EQ(FloatToBf16(FromBits(0x3f808000u)), 0x3f80u);
  EXPECT_EQ(FloatToBf16(FromBits(0x3f808001u)), 0x3f81u);  // just above the tie
  EXPECT_EQ(FloatToBf16(FromBits(0x3f807fffu)), 0x3f80u);  // just below
  // Tie between 0x3f81 (odd) and 0x3f82 (even): rounds up to even.
  EXPECT_EQ(FloatToBf16(FromBits(0x3f818000u)), 0x3f82u);
  // Negative ties behave symmetrically.
  EXPECT_EQ(FloatToBf16(FromBits(0xbf808000u)), 0xbf80u);
  EXPECT_EQ(FloatToBf16(FromBits(0xbf818000u)), 0xbf82u);
  // A tie whose rounding carries into the exponent: 0x3fff8000 -> 0x4000 (2.0).
  EXPECT_EQ(FloatToBf16(FromBits(0x3fff8000u)), 0x4000u);
  EXPECT_EQ(FloatToBf16(0.0f), 0x0000u);
  EXPECT_EQ(FloatToBf16(-0.0f), 0x8000u);
}

TEST(DTypeTest, Bf16NanStaysNanAndOverflowGoesToInfinity) {
  const float inf = std::numeric_limits<float>::infinity();
  EXPECT_EQ(FloatToBf16(inf), 0x7f80u);
  EXPECT_EQ(FloatToBf16(-inf), 0xff80u);
  // NaNs whose payload sits only in the low 16 bits would truncate to infinity.
  for (uint32_t bits : {0x7f800001u, 0x7fc00000u, 0x7fffffffu, 0xff800001u, 0x7f80ffffu, 0xffc00000u}) {
    const uint16_t half = FloatToBf16(FromBits(bits));
    EXPECT_TRUE(IsBf16Nan(half)) << std::hex << bits << " -> " << half;
    EXPECT_EQ(half & 0x8000u, (bits >> 16) & 0x8000u) << "sign kept for " << std::hex << bits;
    EXPECT_TRUE(std::isnan(Bf16ToFloat(half)));
  }
  // FLT_MAX is past the largest bf16 plus half an ulp: infinity. The largest bf16 itself stays.
  EXPECT_EQ(FloatToBf16(std::numeric_limits<float>::max()), 0x7f80u);
  EXPECT_EQ(FloatToBf16(-std::numeric_limits<float>::max()), 0xff80u);
  EXPECT_EQ(FloatToBf16(Bf16ToFloat(0x7f7fu)), 0x7f7fu);
  EXPECT_EQ(FloatToBf16(FromBits(0x7f7f7fffu)), 0x7f7fu);  // just below the overflow tie
  EXPECT_EQ(FloatToBf16(FromBits(0x7f7f8000u)), 0x7f80u);  // the tie: odd 0x7f7f -> even 0x7f80 (inf)
}

TEST(DTypeTest, F16RoundsToNearestEvenIncludingTies) {
  // 1.0 = 0x3c00; one f16 ulp at 1 is 2^-10. 1 + 2^-11 is a tie -> 1.0 (even).
  EXPECT_EQ(FloatToF16(1.0f), 0x3c00u);
  EXPECT_EQ(FloatToF16(1.0f + 0x1p-11f), 0x3c00u);
  EXPECT_EQ(FloatToF16(1.0f + 0x1p-11f + 0x1p-20f), 0x3c01u);
  EXPECT_EQ(FloatToF16(1.0f + 3 * 0x1p-11f), 0x3c02u);  // tie between 0x3c01 and 0x3c02 -> even
  EXPECT_EQ(FloatToF16(-1.0f - 3 * 0x1p-11f), 0xbc02u);
  EXPECT_EQ(FloatToF16(2.0f - 0x1p-12f), 0x4000u);  // tie at the top of [1, 2): carries into the exponent
  EXPECT_EQ(FloatToF16(0.0f), 0x0000u);
  EXPECT_EQ(FloatToF16(-0.0f), 0x8000u);
}

TEST(DTypeTest, F16OverflowAndNan) {
  EXPECT_EQ(FloatToF16(65504.0f), 0x7bffu);  // largest finite
  EXPECT_EQ(FloatToF16(65519.996f), 0x7bffu);
  EXPECT_EQ(FloatToF16(65520.0f), 0x7c00u);  // the tie above the largest finite: to infinity
  EXPECT_EQ(FloatToF16(-65520.0f), 0xfc00u);
  EXPECT_EQ(FloatToF16(1e10f), 0x7c00u);
  EXPECT_EQ(FloatToF16(std::numeric_limits<float>::infinity()), 0x7c00u);
  EXPECT_EQ(FloatToF16(-std::numeric_limits<float>::infinity()), 0xfc00u);
  for (uint32_t bits : {0x7f800001u, 0x7fc00000u, 0xffc00000u, 0x7f802000u}) {
    const uint16_t half = FloatToF16(FromBits(bits));
    EXPECT_TRUE(IsF16Nan(half)) << std::hex << bits << " -> " << half;
    EXPECT_EQ(half & 0x8000u, (bits >> 16) & 0x8000u);
  }
}

TEST(DTypeTest, F16Subnormals) {
  EXPECT_EQ(FloatToF16(0x1p-24f), 0x0001u);            // smallest subnormal
  EXPECT_EQ(FloatToF16(0x1p-25f), 0x0000u);            // tie between 0 and 1: even (0)
  EXPECT_EQ(FloatToF16(0x1p-25f * 1.0001f), 0x0001u);  // just above the tie
  EXPECT_EQ(FloatToF16(3 * 0x1p-25f), 0x0002u);        // 1.5 ulp: tie between 1 and 2 -> 2
  EXPECT_EQ(FloatToF16(5 * 0x1p-25f), 0x0002u);        // 2.5 ulp: tie between 2 and 3 -> 2
  EXPECT_EQ(FloatToF16(-0x1p-24f), 0x8001u);
  EXPECT_EQ(FloatToF16(1023 * 0x1p-24f), 0x03ffu);     // largest subnormal
  EXPECT_EQ(FloatToF16(1023.5f * 0x1p-24f), 0x0400u);  // tie: rounds up into the smallest normal
  EXPECT_EQ(FloatToF16(0x1p-14f), 0x0400u);            // smallest normal
  EXPECT_EQ(FloatToF16(1e-30f), 0x0000u);
  EXPECT_EQ(FloatToF16(-1e-30f), 0x8000u);
  EXPECT_EQ(F16ToFloat(0x0001u), 0x1p-24f);
  EXPECT_EQ(F16ToFloat(0x03ffu), 1023 * 0x1p-24f);
  EXPECT_EQ(F16ToFloat(0x8001u), -0x1p-24f);
}

TEST(DTypeTest, Bf16ExhaustiveRoundTrip) {
  for (uint32_t b = 0; b <= 0xffffu; ++b) {
    const uint16_t bits = static_cast<uint16_t>(b);
    const float f = Bf16ToFloat(bits);
    EXPECT_EQ(ToBits(f), b << 16) << std::hex << b;  // widening is exact
    const uint16_t back = FloatToBf16(f);
    if (IsBf16Nan(bits)) {
      ASSERT_TRUE(std::isnan(f)) << std::hex << b;
      ASSERT_TRUE(IsBf16Nan(back)) << std::hex << b;
      ASSERT_EQ(back & 0x8000u, bits & 0x8000u) << std::hex << b;
    } else {
      ASSERT_EQ(back, bits) << std::hex << b;
    }
  }
}

TEST(DTypeTest, F16ExhaustiveRoundTrip) {
  for (uint32_t b = 0; b <= 0xffffu; ++b) {
    const uint16_t bits = static_cast<uint16_t>(b);
    const float f = F16ToFloat(bits);
    const uint16_t back = FloatToF16(f);
    if (IsF16Nan(bits)) {
      ASSERT_TRUE(std::isnan(f)) << std::hex << b;
      ASSERT_TRUE(IsF16Nan(back)) << std::hex << b;
      ASSERT_EQ(back & 0x8000u, bits & 0x8000u) << std::hex << b;
    } else {
      ASSERT_EQ(back, bits) << std::hex << b;
    }
  }
  // Decoding checked against the formula for every finite pattern.
  for (uint32_t b = 0; b <= 0xffffu; ++b) {
    const uint32_t exponent = (b >> 10) & 0x1fu;
    if (exponent == 31) continue;
    const double mantissa = static_cast<double>(b & 0x3ffu);
    const double magnitude = exponent == 0
                                 ? mantissa * std::ldexp(1.0, -24)
                                 : (1.0 + mantissa / 1024.0) * std::ldexp(1.0, static_cast<int>(exponent) - 15);
    const double expected = (b & 0x8000u) ? -magnitude : magnitude;
    ASSERT_EQ(static_cast<double>(F16ToFloat(static_cast<uint16_t>(b))), expected) << std::hex << b;
  }
}

// Every conversion of random float bit patterns (all exponents, including subnormal floats and the
// half-way points between consecutive halfs) against the reference rounding.
TEST(DTypeTest, RandomFloatsMatchReferenceRounding) {
  Rng rng(20240611);
  std::vector<float> values;
  for (int i = 0; i < 200000; ++i) {
    const uint32_t bits = static_cast<uint32_t>(rng.NextU64());
    const float f = FromBits(bits);
    if (!std::isnan(f)) values.push_back(f);
  }
  // Exact half-way points and their neighbours, for both formats.
  for (int i = 0; i < 20000; ++i) {
    const uint16_t h = static_cast<uint16_t>(rng.NextU64());
    if (!IsBf16Nan(h) && (h & 0x7fffu) < 0x7f7fu) {
      const float mid = static_cast<float>(
          (static_cast<double>(Bf16ToFloat(h)) + static_cast<double>(Bf16ToFloat(static_cast<uint16_t>(h + 1)))) / 2);
      values.push_back(mid);
      values.push_back(std::nextafter(mid, 0.0f));
      values.push_back(std::nextafter(mid, std::numeric_limits<float>::infinity()));
    }
    if (!IsF16Nan(h) && (h & 0x7fffu) < 0x7bffu) {
      const double lo = F16ToFloat(h), hi = F16ToFloat(static_cast<uint16_t>(h + 1));
      const float mid = static_cast<float>((lo + hi) / 2);  // exact: halfs are far coarser than floats
      values.push_back(mid);
      values.push_back(std::nextafter(mid, 0.0f));
      values.push_back(std::nextafter(mid, std::numeric_limits<float>::infinity()));
    }
  }
  for (float f : values) {
    ASSERT_EQ(FloatToBf16(f), ReferenceBf16(f)) << std::hex << ToBits(f);
    ASSERT_EQ(FloatToF16(f), ReferenceF16(f)) << std::hex << ToBits(f);
  }
}

TEST(DTypeTest, ArrayConversions) {
  const std::vector<float> src = {1.0f, -2.5f, 3.14159f, 1e-8f, 70000.0f, -0.0f};
  std::vector<uint16_t> bf16(src.size()), f16(src.size());
  ConvertFromFloat(src.data(), DType::kBF16, bf16.data(), src.size());
  ConvertFromFloat(src.data(), DType::kF16, f16.data(), src.size());
  std::vector<float> from_bf16(src.size()), from_f16(src.size()), from_f32(src.size());
  ConvertToFloat(DType::kBF16, bf16.data(), from_bf16.data(), src.size());
  ConvertToFloat(DType::kF16, f16.data(), from_f16.data(), src.size());
  ConvertToFloat(DType::kF32, src.data(), from_f32.data(), src.size());
  for (size_t i = 0; i < src.size(); ++i) {
    EXPECT_EQ(bf16[i], FloatToBf16(src[i]));
    EXPECT_EQ(f16[i], FloatToF16(src[i]));
    EXPECT_EQ(ToBits(from_bf16[i]), ToBits(Bf16ToFloat(bf16[i])));
    EXPECT_EQ(ToBits(from_f16[i]), ToBits(F16ToFloat(f16[i])));
    EXPECT_EQ(ToBits(from_f32[i]), ToBits(src[i]));
  }
  EXPECT_TRUE(std::isinf(from_f16[4]));  // 70000 overflows f16
  std::vector<float> copy(src.size());
  ConvertFromFloat(src.data(), DType::kF32, copy.data(), src.size());
  EXPECT_EQ(copy, src);
}

}  // namespace
}  // namespace blurr
