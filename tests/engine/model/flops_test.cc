// FLOP counts against the totals of pi0-spec.md section 6.2 (shortcuts off = the spec's formulas).
#include "engine/model/flops.h"

#include <gtest/gtest.h>

#include "engine/model/pi0_config.h"

namespace blurr {
namespace {

ActWork SpecWork(int cameras) {
  ActWork w;
  w.num_images = cameras;
  w.prefix_tokens = 256 * cameras + 48;
  w.prefix_query_tokens = w.prefix_tokens;
  w.num_steps = 10;
  w.prefix_reuse = PrefixReuse::kPerAct;
  w.shortcuts = ExactShortcuts{false, false, false, false};
  return w;
}

void ExpectNear(double actual, double expected_gflop) {
  EXPECT_NEAR(actual / 1e9, expected_gflop, expected_gflop * 1e-3) << "within 0.1% of the spec";
}

TEST(FlopsTest, MatchesSpecTotalsForOneTwoAndThreeCameras) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  const double totals[] = {1786, 3073, 4379};
  const double prefix[] = {1218.6, 2265.9, 3332.5};
  const double steps[] = {347.6, 366.8, 386.1};  // 10 expert steps including the heads
  for (int cams = 1; cams <= 3; ++cams) {
    SCOPED_TRACE(cams);
    const FlopCount f = CountActFlops(c, SpecWork(cams));
    ExpectNear(f.total(), totals[cams - 1]);
    ExpectNear(f.vision, 220.18 * cams);
    ExpectNear(f.prefix, prefix[cams - 1]);
    ExpectNear(f.expert + f.heads, steps[cams - 1]);
  }
}

TEST(FlopsTest, HeadsMatchSpecPerStep) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  ActWork w = SpecWork(1);
  w.num_steps = 1;
  // 160.6 M multiply-adds per step (spec 6.1).
  EXPECT_NEAR(CountActFlops(c, w).heads, 2.0 * 160'595'968, 1.0);
}

TEST(FlopsTest, ShortcutsReduceWorkByTheSpecAmounts) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  ActWork w = SpecWork(3);
  w.shortcuts.kv_only_last_prefix_layer = true;
  ExpectNear(CountActFlops(c, w).prefix, 3149.1);  // spec 6.2 notes
  ActWork base = SpecWork(3);
  base.shortcuts.cache_state_kv = true;
  // The state token in the first step only: expert 38.29 → 37.53 GF for each later step (spec 6.2
  // notes), the first step unchanged.
  const FlopCount f = CountActFlops(c, base);
  ExpectNear(f.expert, 38.29 + 9 * 37.53);
  EXPECT_LT(f.expert, CountActFlops(c, SpecWork(3)).expert);
}

TEST(FlopsTest, NoPrefixReuseRecomputesThePrefixEveryStep) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  ActWork w = SpecWork(1);
  const double once = CountActFlops(c, w).prefix;
  w.prefix_reuse = PrefixReuse::kNone;
  EXPECT_NEAR(CountActFlops(c, w).prefix, 10 * once, once * 1e-9);
}

TEST(FlopsTest, PrecomputedTimeProjectionRemovesTheTimeHalf) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  ActWork w = SpecWork(1);
  const double plain = CountActFlops(c, w).heads;
  w.shortcuts.precompute_time_proj = true;
  EXPECT_NEAR(plain - CountActFlops(c, w).heads, 10 * 2.0 * 50 * 1024 * 1024, 1.0);
}

// Weight bytes against the parameter counts of pi0-spec.md section 6.3 (bf16: 2 bytes each).
TEST(WeightBytesTest, MatchSpecParameterCounts) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  const WeightBytes b = CountActWeightBytes(c, SpecWork(1), 2.0);
  EXPECT_DOUBLE_EQ(b.vision, 2.0 * 414'803'696);  // SigLIP + projector
  EXPECT_DOUBLE_EQ(b.prefix, 2.0 * 18 * 110'104'576.0);  // 18 Gemma-2B layers (final norm unused)
  EXPECT_DOUBLE_EQ(b.expert, 2.0 * 10 * (18 * 17'303'552.0 + 1024));  // the expert once per step
  // state_proj, action_in, action_time_mlp_in, _out, action_out once per step.
  EXPECT_DOUBLE_EQ(b.heads, 2.0 * 10 * (33'792 + 33'792 + 2'098'176 + 1'049'600 + 32'800));
  // The shortcuts read less: the K/V-only last prefix layer, the time half of action_time_mlp_in
  // not at all (the cached state token costs no extra pass: it rides in the first step).
  ActWork w = SpecWork(1);
  w.shortcuts = ExactShortcuts{};
  const WeightBytes s = CountActWeightBytes(c, w, 2.0);
  EXPECT_DOUBLE_EQ(s.prefix, 2.0 * (17 * 110'104'576.0 + 2048.0 * 512 + 2048));
  EXPECT_DOUBLE_EQ(s.expert, b.expert);
  EXPECT_DOUBLE_EQ(s.heads, 2.0 * (10 * (33'792 + 1'049'600 + 1'049'600 + 32'800) + 33'792));
  // Recomputing the prefix at every step reads its layers every step; f32 doubles every byte.
  w.prefix_reuse = PrefixReuse::kNone;
  EXPECT_DOUBLE_EQ(CountActWeightBytes(c, w, 2.0).prefix, 10 * s.prefix);
  EXPECT_DOUBLE_EQ(CountActWeightBytes(c, SpecWork(1), 4.0).total(), 2.0 * b.total());
}

// The roofline floor of the exact pi0 Act at one camera, from the spec's FLOPs and bytes: about
// 3.9 ms on the H100's ceilings (design.md section 10 quotes 3.86 ms), the denoise loop
// memory-bound, the prefix compute-bound.
TEST(WeightBytesTest, RooflineFloorOfThePi0Act) {
  const Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  ActWork w = SpecWork(1);
  w.shortcuts = ExactShortcuts{};
  const FlopCount f = CountActFlops(c, w);
  const WeightBytes b = CountActWeightBytes(c, w, 2.0);
  const Roofline roof;
  const double denoise = roof.Floor(f.expert + f.heads, b.expert + b.heads);
  EXPECT_DOUBLE_EQ(denoise, (b.expert + b.heads) / 3.0e12);  // memory-bound
  EXPECT_DOUBLE_EQ(roof.Floor(f.prefix, b.prefix), f.prefix / 790e12);  // compute-bound
  const double total = roof.Floor(f.vision, b.vision) + roof.Floor(f.prefix, b.prefix) + denoise;
  EXPECT_GT(total, 3.8e-3);
  EXPECT_LT(total, 4.0e-3);
}

}  // namespace
}  // namespace blurr
