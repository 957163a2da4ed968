#include "engine/loader/synthetic.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "absl/strings/match.h"
#include "engine/model/pi0_config.h"
#include "engine/model/weight_table.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

Pi0Config Tiny() { return *Pi0ConfigFromPreset("pi0-tiny"); }

bool SameBytes(const Tensor& a, const Tensor& b) {
  return a.dtype() == b.dtype() && a.shape() == b.shape() && std::memcmp(a.raw(), b.raw(), a.nbytes()) == 0;
}

void MeanStd(const Tensor& t, double& mean, double& std) {
  const float* p = t.data<float>();
  double sum = 0, sq = 0;
  for (int64_t i = 0; i < t.numel(); ++i) sum += p[i];
  mean = sum / t.numel();
  for (int64_t i = 0; i < t.numel(); ++i) sq += (p[i] - mean) * (p[i] - mean);
  std = std::sqrt(sq / t.numel());
}

TEST(SyntheticTest, EveryTableTensorWithItsShapeAllFinite) {
  const Pi0Config config = Tiny();
  auto weights = MakeSyntheticWeights(config, 1);
  ASSERT_TRUE(weights.ok()) << weights.status();
  const std::vector<WeightSpec> table = Pi0WeightTable(config);
  ASSERT_EQ(weights->size(), table.size());
  for (const WeightSpec& spec : table) {
    const Tensor& t = weights->at(spec.name);
    EXPECT_EQ(t.dtype(), DType::kF32);
    EXPECT_EQ(t.shape(), spec.shape) << spec.name;
    bool all_zero = true;
    for (int64_t i = 0; i < t.numel(); ++i) {
      ASSERT_TRUE(std::isfinite(t.data<float>()[i])) << spec.name << "[" << i << "]";
      all_zero = all_zero && t.data<float>()[i] == 0.0f;
    }
    EXPECT_FALSE(all_zero) << spec.name;
  }
}

TEST(SyntheticTest, DeterministicPerSeedAndDifferentAcrossSeeds) {
  const Pi0Config config = Tiny();
  const HostWeights a = *MakeSyntheticWeights(config, 7);
  const HostWeights b = *MakeSyntheticWeights(config, 7);
  const HostWeights c = *MakeSyntheticWeights(config, 8);
  for (const auto& [name, t] : a) {
    EXPECT_TRUE(SameBytes(t, b.at(name))) << name;
    EXPECT_FALSE(SameBytes(t, c.at(name))) << name;
  }
  // Different tensors of one shape are different streams.
  EXPECT_FALSE(SameBytes(a.at("action_in_proj.weight"), a.at("state_proj.weight")));
}

TEST(SyntheticTest, OneTensorAloneEqualsTheWholeSet) {
  const Pi0Config config = Tiny();
  const HostWeights all = *MakeSyntheticWeights(config, 3);
  for (const char* name : {"state_proj.weight", kEmbeddingName,
                           "paligemma_with_expert.gemma_expert.model.layers.1.mlp.down_proj.weight"}) {
    auto one = MakeSyntheticTensor(config, 3, name);
    ASSERT_TRUE(one.ok()) << one.status();
    EXPECT_TRUE(SameBytes(*one, all.at(name))) << name;
  }
  EXPECT_TRUE(absl::IsNotFound(MakeSyntheticTensor(config, 3, "no.such.tensor").status()));
}

TEST(SyntheticTest, RangesMatchTheWholeTensorAndParallelSplitsAgree) {
  const SyntheticInit init{0.5f, 2.0f};
  const int64_t n = 20 * kSyntheticChunkElems + 123;  // large enough to be split over threads
  std::vector<float> whole(n), pieces(n);
  FillSyntheticValues(11, "t", init, 0, n, whole.data());
  // Unaligned ranges of every size, generated one by one.
  for (int64_t begin = 0, step = 1; begin < n; begin += step, step = step * 3 + 7) {
    const int64_t count = std::min(step, n - begin);
    FillSyntheticValues(11, "t", init, begin, count, pieces.data() + begin);
  }
  EXPECT_EQ(std::memcmp(whole.data(), pieces.data(), n * sizeof(float)), 0);
  std::vector<float> other(16);
  FillSyntheticValues(11, "u", init, 0, 16, other.data());
  EXPECT_NE(std::memcmp(whole.data(), other.data(), 16 * sizeof(float)), 0);
}

TEST(SyntheticTest, ScalesFollowTheDocumentedRoles) {
  const Pi0Config config = Tiny();
  const HostWeights w = *MakeSyntheticWeights(config, 5);
  struct Expect {
    std::string name;
    double mean, std;
  };
  const std::string l = kLlmPrefix, e = kExpertPrefix, v = kVisionPrefix;
  const std::vector<Expect> expects = {
      {kEmbeddingName, 0.0, 1.0 / std::sqrt(64.0)},
      {l + "layers.0.self_attn.q_proj.weight", 0.0, 1.0 / std::sqrt(64.0)},
      {l + "layers.0.mlp.down_proj.weight", 0.0, 0.5 / std::sqrt(128.0 * 2)},
      {e + "layers.1.self_attn.o_proj.weight", 0.0, 0.5 / std::sqrt(64.0 * 2)},
      {l + "layers.0.input_layernorm.weight", 0.0, 0.1},
      {v + "encoder.layers.0.layer_norm1.weight", 1.0, 0.05},
      {v + "encoder.layers.0.mlp.fc1.weight", 0.0, 1.0 / std::sqrt(64.0)},
      {v + "encoder.layers.0.mlp.fc2.weight", 0.0, 0.5 / std::sqrt(128.0 * 2)},
      {v + "embeddings.patch_embedding.weight", 0.0, 1.0 / std::sqrt(3.0 * 8 * 8)},
      {"action_time_mlp_in.weight", 0.0, 1.0 / std::sqrt(64.0)},
  };
  for (const Expect& x : expects) {
    double mean = 0, std = 0;
    MeanStd(w.at(x.name), mean, std);
    const double n = static_cast<double>(w.at(x.name).numel());
    EXPECT_NEAR(mean, x.mean, 5 * x.std / std::sqrt(n)) << x.name;
    EXPECT_NEAR(std, x.std, std::max(0.1, 4.0 / std::sqrt(2.0 * n)) * x.std) << x.name;
  }
}

TEST(SyntheticTest, FullPi0WidthsWithOneLayer) {
  Pi0Config config = *Pi0ConfigFromPreset("pi0");
  config.vocab_size = 1024;
  config.llm.depth = config.expert.depth = config.vision.depth = 1;
  auto weights = MakeSyntheticWeights(config, 1);
  ASSERT_TRUE(weights.ok()) << weights.status();
  int64_t params = 0;
  for (const auto& [name, t] : *weights) params += t.numel();
  EXPECT_GT(params, 100'000'000);
  // Spot-check a big tensor against an independently generated range.
  const Tensor& down = weights->at(std::string(kLlmPrefix) + "layers.0.mlp.down_proj.weight");
  const WeightSpec spec{std::string(kLlmPrefix) + "layers.0.mlp.down_proj.weight", down.shape()};
  const SyntheticInit init = *SyntheticInitFor(config, spec);
  EXPECT_FLOAT_EQ(init.stddev, static_cast<float>(0.5 / std::sqrt(16384.0)));
  std::vector<float> tail(1000);
  FillSyntheticValues(1, spec.name, init, down.numel() - 1000, 1000, tail.data());
  EXPECT_EQ(std::memcmp(tail.data(), down.data<float>() + down.numel() - 1000, 1000 * sizeof(float)), 0);
}

}  // namespace
}  // namespace blurr
