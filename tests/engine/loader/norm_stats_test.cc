#include "engine/loader/norm_stats.h"

#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "tests/engine/loader/test_util.h"

namespace blurr {
namespace {

using ::testing::ElementsAre;
using ::testing::FloatNear;
using ::testing::HasSubstr;

constexpr char kStatsJson[] = R"({
  "norm_stats": {
    "state": {"mean": [1.0, -2.0, 0.5], "std": [2.0, 0.5, 1.0], "q01": [-3, -3, -3], "q99": [3, 3, 3]},
    "actions": {"mean": [0.25, -1.0], "std": [4.0, 0.1]},
    "extra_key": {"mean": [1]}
  }
})";

TEST(NormStatsTest, ParsesOpenpiFormat) {
  auto stats = ParseNormStatsJson(kStatsJson);
  ASSERT_TRUE(stats.ok()) << stats.status();
  EXPECT_THAT(stats->state.mean, ElementsAre(1.0f, -2.0f, 0.5f));
  EXPECT_THAT(stats->state.std, ElementsAre(2.0f, 0.5f, 1.0f));
  EXPECT_THAT(stats->state.q01, ElementsAre(-3.0f, -3.0f, -3.0f));
  EXPECT_THAT(stats->state.q99, ElementsAre(3.0f, 3.0f, 3.0f));
  EXPECT_THAT(stats->actions.mean, ElementsAre(0.25f, -1.0f));
  EXPECT_THAT(stats->actions.std, ElementsAre(4.0f, 0.1f));
  EXPECT_TRUE(stats->actions.q01.empty());
  EXPECT_EQ(stats->state.dim(), 3);
  EXPECT_EQ(stats->actions.dim(), 2);
}

TEST(NormStatsTest, RejectsBadStats) {
  auto error = [](const std::string& text) { return std::string(ParseNormStatsJson(text).status().message()); };
  EXPECT_THAT(error("{"), HasSubstr("not valid JSON"));
  EXPECT_THAT(error(R"({"stats": {}})"), HasSubstr("no \"norm_stats\" object"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [1], "std": [1]}}})"), HasSubstr("no \"actions\" entry"));
  const std::string actions = R"("actions": {"mean": [0], "std": [1]})";
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [1, 2], "std": [1]}, )" + actions + "}}"),
              HasSubstr("'state': mean has 2 values but std has 1"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [1], "std": [-1]}, )" + actions + "}}"),
              HasSubstr("'state': std[0] = -1 is negative"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [1], "std": ["x"]}, )" + actions + "}}"),
              HasSubstr("expected a number"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [1e39], "std": [1]}, )" + actions + "}}"),
              HasSubstr("not a finite float"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [], "std": []}, )" + actions + "}}"), HasSubstr("mean is empty"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"mean": [1], "std": [1], "q01": [1, 2]}, )" + actions + "}}"),
              HasSubstr("q01 has 2"));
  EXPECT_THAT(error(R"({"norm_stats": {"state": {"std": [1]}, )" + actions + "}}"), HasSubstr("missing \"mean\""));
}

TEST(NormStatsTest, ValidateCatchesNonFiniteValues) {
  NormStats stats = MakeSyntheticNormStats(1, 3, 2);
  EXPECT_TRUE(ValidateNormStats(stats).ok());
  stats.actions.mean[1] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_THAT(ValidateNormStats(stats).message(), HasSubstr("'actions': mean[1] is not finite"));
}

TEST(NormStatsTest, JsonRoundTripIsExact) {
  const NormStats stats = MakeSyntheticNormStats(42, 8, 7);
  auto back = ParseNormStatsJson(NormStatsToJson(stats));
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->state.mean, stats.state.mean);
  EXPECT_EQ(back->state.std, stats.state.std);
  EXPECT_EQ(back->state.q01, stats.state.q01);
  EXPECT_EQ(back->state.q99, stats.state.q99);
  EXPECT_EQ(back->actions.mean, stats.actions.mean);
  EXPECT_EQ(back->actions.std, stats.actions.std);
}

TEST(NormStatsTest, SyntheticStatsAreDeterministicAndInRange) {
  const NormStats a = MakeSyntheticNormStats(5, 8, 7);
  const NormStats b = MakeSyntheticNormStats(5, 8, 7);
  const NormStats c = MakeSyntheticNormStats(6, 8, 7);
  EXPECT_EQ(a.state.mean, b.state.mean);
  EXPECT_EQ(a.actions.std, b.actions.std);
  EXPECT_NE(a.state.mean, c.state.mean);
  EXPECT_EQ(a.state.dim(), 8);
  EXPECT_EQ(a.actions.dim(), 7);
  for (float s : a.state.std) {
    EXPECT_GE(s, 0.5f);
    EXPECT_LE(s, 1.5f);
  }
  EXPECT_NE(a.state.mean, a.actions.mean);  // independent streams
}

TEST(NormalizeStateTest, ZScoreThenZeroPad) {
  const NormStats stats = *ParseNormStatsJson(kStatsJson);
  // (3 - 1) / (2 + 1e-6), (-1 + 2) / (0.5 + 1e-6), (0.5 - 0.5) / (1 + 1e-6), then zeros to 5.
  auto out = NormalizeState(stats, std::vector<float>{3.0f, -1.0f, 0.5f}, 5);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_THAT(*out, ElementsAre(FloatNear(0.9999995f, 1e-7f), FloatNear(1.999996f, 1e-6f), 0.0f, 0.0f, 0.0f));
  // A state shorter than the stats uses their first dims.
  auto short_state = NormalizeState(stats, std::vector<float>{-3.0f}, 2);
  ASSERT_TRUE(short_state.ok());
  EXPECT_THAT(*short_state, ElementsAre(FloatNear(-1.999999f, 1e-6f), 0.0f));
}

TEST(NormalizeStateTest, WithoutStatsOnlyPads) {
  auto out = NormalizeState(std::nullopt, std::vector<float>{3.0f, -1.0f}, 4);
  ASSERT_TRUE(out.ok());
  EXPECT_THAT(*out, ElementsAre(3.0f, -1.0f, 0.0f, 0.0f));
}

TEST(NormalizeStateTest, Errors) {
  const NormStats stats = *ParseNormStatsJson(kStatsJson);
  EXPECT_THAT(NormalizeState(stats, std::vector<float>(6, 1.0f), 5).status().message(),
              HasSubstr("state has 6 values, more than the model's action dim 5"));
  EXPECT_THAT(NormalizeState(stats, std::vector<float>(4, 1.0f), 5).status().message(),
              HasSubstr("state has 4 values but the norm stats cover only 3"));
  EXPECT_THAT(NormalizeState(stats, std::vector<float>{1.0f, INFINITY}, 5).status().message(),
              HasSubstr("state[1] = inf is not finite"));
  EXPECT_THAT(NormalizeState(std::nullopt, std::vector<float>{NAN}, 5).status().message(), HasSubstr("not finite"));
}

TEST(UnnormalizeActionsTest, InverseZScoreWithPaddingAndTruncation) {
  const NormStats stats = *ParseNormStatsJson(kStatsJson);  // actions: mean [0.25, -1], std [4, 0.1]
  // H = 2, action dim 4, robot dim 3: dim 2 is beyond the stats (mean 0, std 1), dim 3 is dropped.
  const std::vector<float> normalized = {1.0f, 2.0f, 3.0f, 99.0f,   //
                                         -0.5f, 0.0f, -2.0f, 99.0f};
  auto out = UnnormalizeActions(stats, normalized, 4, 3);
  ASSERT_TRUE(out.ok()) << out.status();
  // 1*(4+1e-6)+0.25, 2*(0.1+1e-6)-1, 3*(1+1e-6); -0.5*(4+1e-6)+0.25, 0*..-1, -2*(1+1e-6).
  EXPECT_THAT(*out, ElementsAre(FloatNear(4.250001f, 1e-6f), FloatNear(-0.799998f, 1e-6f), FloatNear(3.000003f, 1e-6f),
                                FloatNear(-1.7500005f, 1e-6f), -1.0f, FloatNear(-2.000002f, 1e-6f)));
  // Round trip with NormalizeState on the stats' dims.
  NormStats same = stats;
  same.state = stats.actions;
  auto there = NormalizeState(same, std::vector<float>{0.7f, -1.3f}, 4);
  auto back = UnnormalizeActions(same, *there, 4, 2);
  EXPECT_THAT(*back, ElementsAre(FloatNear(0.7f, 1e-6f), FloatNear(-1.3f, 1e-6f)));
}

TEST(UnnormalizeActionsTest, WithoutStatsOnlyTruncates) {
  auto out = UnnormalizeActions(std::nullopt, std::vector<float>{1, 2, 3, 4, 5, 6}, 3, 2);
  ASSERT_TRUE(out.ok());
  EXPECT_THAT(*out, ElementsAre(1.0f, 2.0f, 4.0f, 5.0f));
}

TEST(UnnormalizeActionsTest, Errors) {
  EXPECT_THAT(UnnormalizeActions(std::nullopt, std::vector<float>(6), 3, 4).status().message(),
              HasSubstr("robot action dim 4 must be in [1, 3]"));
  EXPECT_THAT(UnnormalizeActions(std::nullopt, std::vector<float>(7), 3, 2).status().message(),
              HasSubstr("not a multiple of the action dim 3"));
  EXPECT_THAT(UnnormalizeActions(std::nullopt, std::vector<float>{0, NAN, 0}, 3, 2).status().message(),
              HasSubstr("actions[1] = nan is not finite"));
}

TEST(NormStatsTest, ReadFileErrorsNameTheFile) {
  const std::string dir = loader_test::MakeTempDir();
  EXPECT_TRUE(absl::IsNotFound(ReadNormStatsFile(dir + "/none.json").status()));
  loader_test::WriteFile(dir + "/bad.json", R"({"norm_stats": 3})");
  EXPECT_THAT(ReadNormStatsFile(dir + "/bad.json").status().message(), HasSubstr(dir + "/bad.json: "));
}

}  // namespace
}  // namespace blurr
