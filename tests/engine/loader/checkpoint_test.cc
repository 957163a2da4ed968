#include "engine/loader/checkpoint.h"

#include <cmath>
#include <cstring>
#include <filesystem>
#include <functional>
#include <string>
#include <tuple>
#include <vector>

#include "absl/strings/str_cat.h"
#include "engine/core/dtype.h"
#include "engine/loader/checkpoint_writer.h"
#include "engine/loader/json_util.h"
#include "engine/loader/pi0_config_json.h"
#include "engine/loader/safetensors.h"
#include "engine/loader/synthetic.h"
#include "engine/model/weight_table.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "tests/engine/loader/test_util.h"

namespace blurr {
namespace {

namespace fs = std::filesystem;
using loader_test::MakeTempDir;
using loader_test::WriteFile;
using ::testing::ElementsAre;
using ::testing::HasSubstr;
using ::testing::StartsWith;

Pi0Config Tiny() { return *Pi0ConfigFromPreset("pi0-tiny"); }

const std::string kTokenizerBytes = std::string("\x0a\x05piece\x00\xff fake spm model", 24);

CheckpointWriteOptions Options(CheckpointLayout layout, DType dtype) {
  CheckpointWriteOptions o;
  o.layout = layout;
  o.dtype = dtype;
  o.tokenizer_model = kTokenizerBytes;
  return o;
}

std::string ConfigJson(const Pi0Config& c) { return Pi0ConfigToJson(c, c.name).dump(); }

// Expects every table tensor of `ckpt` to be the synthetic weight of `seed` stored as `dtype`.
void ExpectSyntheticWeights(const Checkpoint& ckpt, const Pi0Config& config, uint64_t seed, DType dtype) {
  const HostWeights source = *MakeSyntheticWeights(config, seed);
  const std::vector<WeightSpec> table = Pi0WeightTable(config);
  ASSERT_EQ(ckpt.weights.size(), table.size());
  for (const WeightSpec& spec : table) {
    auto it = ckpt.weights.find(spec.name);
    ASSERT_NE(it, ckpt.weights.end()) << spec.name;
    const Tensor& got = it->second;
    const Tensor& want = source.at(spec.name);
    ASSERT_EQ(got.dtype(), dtype) << spec.name;
    ASSERT_EQ(got.shape(), spec.shape) << spec.name;
    if (dtype == DType::kF32) {
      ASSERT_EQ(std::memcmp(got.raw(), want.raw(), want.nbytes()), 0) << spec.name;
    } else {
      std::vector<uint16_t> rounded(want.numel());
      ConvertFromFloat(want.data<float>(), dtype, rounded.data(), rounded.size());
      ASSERT_EQ(std::memcmp(got.raw(), rounded.data(), rounded.size() * 2), 0) << spec.name;
    }
  }
}

// --- Round trips ----------------------------------------------------------------------------

class RoundTripTest : public ::testing::TestWithParam<std::tuple<CheckpointLayout, DType>> {};

TEST_P(RoundTripTest, WriteThenLoadGivesTheSyntheticWeights) {
  const auto [layout, dtype] = GetParam();
  const Pi0Config config = Tiny();
  const std::string dir = MakeTempDir();
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, config, 42, Options(layout, dtype)).ok());
  EXPECT_TRUE(fs::exists(dir + "/model.safetensors"));
  EXPECT_FALSE(fs::exists(dir + "/model.safetensors.index.json"));

  auto ckpt = LoadCheckpoint(dir, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_EQ(ckpt->layout, layout);
  EXPECT_EQ(ckpt->dtype, DTypeName(dtype));
  EXPECT_EQ(ConfigJson(ckpt->config), ConfigJson(config));
  ExpectSyntheticWeights(*ckpt, config, 42, dtype);

  // Zero copy: the weights view one mapping of the file.
  EXPECT_EQ(ckpt->weights.at(kEmbeddingName).storage(), ckpt->weights.at("state_proj.weight").storage());

  if (layout == CheckpointLayout::kLerobot) {
    EXPECT_THAT(ckpt->ignored_tensors, ElementsAre("model.paligemma_with_expert.gemma_expert.lm_head.weight"));
  } else {
    EXPECT_TRUE(ckpt->ignored_tensors.empty());
  }
  ASSERT_TRUE(ckpt->tokenizer_model_path.has_value());
  EXPECT_EQ(*loader_internal::ReadFileToString(*ckpt->tokenizer_model_path), kTokenizerBytes);

  ASSERT_TRUE(ckpt->norm_stats.has_value());
  EXPECT_EQ(ckpt->norm_stats_path, dir + "/assets/synthetic/norm_stats.json");
  const NormStats expected = MakeSyntheticNormStats(42, 8, 7);
  EXPECT_EQ(ckpt->norm_stats->state.mean, expected.state.mean);
  EXPECT_EQ(ckpt->norm_stats->actions.std, expected.actions.std);

  EXPECT_THAT(ckpt->identity, StartsWith(absl::StrCat("pi0-tiny (", CheckpointLayoutName(layout), " layout, ",
                                                      DTypeName(dtype), ", ")));
  EXPECT_THAT(ckpt->identity, HasSubstr(ckpt->fingerprint));
  EXPECT_EQ(ckpt->fingerprint.size(), 16u);
}

INSTANTIATE_TEST_SUITE_P(LayoutsAndDtypes, RoundTripTest,
                         ::testing::Combine(::testing::Values(CheckpointLayout::kOpenpi, CheckpointLayout::kLerobot),
                                            ::testing::Values(DType::kF32, DType::kBF16)),
                         [](const auto& param_info) {
                           return absl::StrCat(CheckpointLayoutName(std::get<0>(param_info.param)), "_",
                                               DTypeName(std::get<1>(param_info.param)));
                         });

TEST(CheckpointTest, ShardedRoundTripMatchesTheSingleFile) {
  const Pi0Config config = Tiny();
  const std::string single = MakeTempDir(), sharded = MakeTempDir();
  ASSERT_TRUE(WriteSyntheticCheckpoint(single, config, 5, Options(CheckpointLayout::kLerobot, DType::kBF16)).ok());
  CheckpointWriteOptions options = Options(CheckpointLayout::kLerobot, DType::kBF16);
  options.shard_bytes = 64 << 10;
  ASSERT_TRUE(WriteSyntheticCheckpoint(sharded, config, 5, options).ok());
  EXPECT_FALSE(fs::exists(sharded + "/model.safetensors"));
  ASSERT_TRUE(fs::exists(sharded + "/model.safetensors.index.json"));
  int shards = 0;
  for (const auto& e : fs::directory_iterator(sharded)) shards += e.path().extension() == ".safetensors";
  EXPECT_GE(shards, 3);
  EXPECT_TRUE(fs::exists(absl::StrCat(sharded, "/model-00001-of-0000", shards, ".safetensors")));

  auto a = LoadCheckpoint(single, {});
  auto b = LoadCheckpoint(sharded, {});
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(b.ok()) << b.status();
  ExpectSyntheticWeights(*b, config, 5, DType::kBF16);
  EXPECT_EQ(a->fingerprint, b->fingerprint);
  EXPECT_EQ(a->ignored_tensors, b->ignored_tensors);
}

TEST(CheckpointTest, FingerprintIdentifiesWeightsNotLayout) {
  const Pi0Config config = Tiny();
  auto fingerprint = [&](uint64_t seed, CheckpointLayout layout, DType dtype) {
    const std::string dir = MakeTempDir();
    EXPECT_TRUE(WriteSyntheticCheckpoint(dir, config, seed, Options(layout, dtype)).ok());
    auto ckpt = LoadCheckpoint(dir, {});
    EXPECT_TRUE(ckpt.ok()) << ckpt.status();
    return ckpt.ok() ? ckpt->fingerprint : std::string();
  };
  const std::string base = fingerprint(1, CheckpointLayout::kOpenpi, DType::kF32);
  EXPECT_EQ(base, fingerprint(1, CheckpointLayout::kOpenpi, DType::kF32));
  EXPECT_EQ(base, fingerprint(1, CheckpointLayout::kLerobot, DType::kF32));
  EXPECT_NE(base, fingerprint(2, CheckpointLayout::kOpenpi, DType::kF32));
  EXPECT_NE(base, fingerprint(1, CheckpointLayout::kOpenpi, DType::kBF16));
}

TEST(CheckpointTest, RewritingADirectoryRemovesStaleModelFiles) {
  const Pi0Config config = Tiny();
  const std::string dir = MakeTempDir();
  CheckpointWriteOptions sharded = Options(CheckpointLayout::kOpenpi, DType::kF32);
  sharded.shard_bytes = 100 << 10;
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, config, 1, sharded).ok());
  ASSERT_TRUE(fs::exists(dir + "/model.safetensors.index.json"));
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, config, 2, Options(CheckpointLayout::kOpenpi, DType::kF32)).ok());
  for (const auto& e : fs::directory_iterator(dir)) {
    EXPECT_THAT(e.path().filename().string(), ::testing::Not(StartsWith("model-")));
  }
  EXPECT_FALSE(fs::exists(dir + "/model.safetensors.index.json"));
  // And back: the single file must go, or it would shadow the index.
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, config, 3, sharded).ok());
  EXPECT_FALSE(fs::exists(dir + "/model.safetensors"));
  auto ckpt = LoadCheckpoint(dir, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  ExpectSyntheticWeights(*ckpt, config, 3, DType::kF32);
}

TEST(CheckpointTest, WriteCheckpointFromGivenWeightsConvertsDtype) {
  const Pi0Config config = Tiny();
  // Source weights in bf16, written as f32: every value must come back exactly.
  const HostWeights f32 = *MakeSyntheticWeights(config, 9);
  HostWeights bf16;
  for (const auto& [name, t] : f32) {
    Tensor b = *Tensor::Host(DType::kBF16, t.shape());
    ConvertFromFloat(t.data<float>(), DType::kBF16, b.raw(), t.numel());
    bf16.emplace(name, b);
  }
  const std::string dir = MakeTempDir();
  CheckpointWriteOptions options = Options(CheckpointLayout::kLerobot, DType::kF32);
  const absl::Status written = WriteCheckpoint(dir, config, bf16, options);
  ASSERT_TRUE(written.ok()) << written;
  auto ckpt = LoadCheckpoint(dir, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_FALSE(ckpt->norm_stats.has_value());  // none given, none synthesized for given weights
  for (const auto& [name, b] : bf16) {
    const Tensor& f = ckpt->weights.at(name);
    ASSERT_EQ(f.dtype(), DType::kF32);
    std::vector<float> expected(b.numel());
    ConvertToFloat(DType::kBF16, b.raw(), expected.data(), expected.size());
    ASSERT_EQ(std::memcmp(f.raw(), expected.data(), f.nbytes()), 0) << name;
  }

  HostWeights missing = bf16;
  missing.erase("state_proj.bias");
  EXPECT_THAT(WriteCheckpoint(MakeTempDir(), config, missing, options).message(), HasSubstr("lack tensor 'state_proj.bias'"));
  HostWeights extra = bf16;
  extra.emplace("extra.weight", bf16.at("state_proj.bias"));
  EXPECT_THAT(WriteCheckpoint(MakeTempDir(), config, extra, options).message(), HasSubstr("outside the pi0 weight table: extra.weight"));
  HostWeights wrong = bf16;
  wrong["state_proj.bias"] = *Tensor::Host(DType::kF32, {3});
  EXPECT_THAT(WriteCheckpoint(MakeTempDir(), config, wrong, options).message(),
              HasSubstr("state_proj.bias: expected [32], got [3]"));
}

TEST(CheckpointTest, FullPi0WidthsWithOneLayerBf16) {
  Pi0Config config = *Pi0ConfigFromPreset("pi0");
  config.vocab_size = 1024;
  config.llm.depth = config.expert.depth = config.vision.depth = 1;
  const std::string dir = MakeTempDir();
  CheckpointWriteOptions options = Options(CheckpointLayout::kLerobot, DType::kBF16);
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, config, 77, options).ok());
  auto ckpt = LoadCheckpoint(dir, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_EQ(ConfigJson(ckpt->config), ConfigJson(config));
  EXPECT_THAT(ckpt->identity, StartsWith("pi0 (lerobot layout, bf16, "));
  // Spot checks of the two ends of every tensor against independently generated values.
  for (const WeightSpec& spec : Pi0WeightTable(config)) {
    const Tensor& t = ckpt->weights.at(spec.name);
    ASSERT_EQ(t.shape(), spec.shape);
    const SyntheticInit init = *SyntheticInitFor(config, spec);
    const int64_t n = std::min<int64_t>(t.numel(), 256);
    for (int64_t begin : {int64_t{0}, t.numel() - n}) {
      std::vector<float> values(n);
      std::vector<uint16_t> bits(n);
      FillSyntheticValues(77, spec.name, init, begin, n, values.data());
      ConvertFromFloat(values.data(), DType::kBF16, bits.data(), n);
      ASSERT_EQ(std::memcmp(bits.data(), t.data<uint16_t>() + begin, n * 2), 0) << spec.name;
    }
  }
}

// --- Layout names ---------------------------------------------------------------------------

TEST(CheckpointNamesTest, LerobotNamesFollowTheOldLayout) {
  const std::string v = kVisionPrefix;
  EXPECT_EQ(CheckpointTensorName(v + "embeddings.patch_embedding.weight", CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.paligemma.vision_tower.vision_model.embeddings.patch_embedding.weight");
  EXPECT_EQ(CheckpointTensorName(std::string(kProjectorPrefix) + "bias", CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.paligemma.multi_modal_projector.linear.bias");
  EXPECT_EQ(CheckpointTensorName(std::string(kLlmPrefix) + "layers.3.mlp.up_proj.weight", CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.paligemma.language_model.model.layers.3.mlp.up_proj.weight");
  EXPECT_EQ(CheckpointTensorName(std::string(kLlmPrefix) + "norm.weight", CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.paligemma.language_model.model.norm.weight");
  EXPECT_EQ(CheckpointTensorName(kEmbeddingName, CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.paligemma.language_model.lm_head.weight");
  EXPECT_EQ(CheckpointTensorName(kEmbedTokensName, CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.paligemma.language_model.model.embed_tokens.weight");
  EXPECT_EQ(CheckpointTensorName(std::string(kExpertPrefix) + "layers.0.self_attn.o_proj.weight", CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.gemma_expert.model.layers.0.self_attn.o_proj.weight");
  EXPECT_EQ(CheckpointTensorName(kExpertLmHeadName, CheckpointLayout::kLerobot),
            "model.paligemma_with_expert.gemma_expert.lm_head.weight");
  EXPECT_EQ(CheckpointTensorName("action_time_mlp_out.bias", CheckpointLayout::kLerobot), "model.action_time_mlp_out.bias");
  EXPECT_EQ(CheckpointTensorName("state_proj.weight", CheckpointLayout::kOpenpi), "state_proj.weight");
}

TEST(CheckpointNamesTest, EveryTableNameRoundTripsInBothLayouts) {
  for (const WeightSpec& spec : Pi0WeightTable(*Pi0ConfigFromPreset("pi0"))) {
    for (CheckpointLayout layout : {CheckpointLayout::kOpenpi, CheckpointLayout::kLerobot}) {
      EXPECT_EQ(CanonicalTensorName(CheckpointTensorName(spec.name, layout), layout), spec.name);
    }
  }
  EXPECT_EQ(ParseCheckpointLayout("lerobot").value(), CheckpointLayout::kLerobot);
  EXPECT_EQ(ParseCheckpointLayout("openpi").value(), CheckpointLayout::kOpenpi);
  EXPECT_FALSE(ParseCheckpointLayout("jax").ok());
}

// --- Hand-made checkpoint directories --------------------------------------------------------

// Writes `tensors` (already named for the disk) as model.safetensors plus a blurr config.json.
void WriteRawCheckpoint(const std::string& dir, const std::vector<std::pair<std::string, Tensor>>& tensors,
                        const Pi0Config& config) {
  ASSERT_TRUE(WriteSafetensors(dir + "/model.safetensors", tensors, {}).ok());
  WriteFile(dir + "/config.json", absl::StrCat(R"({"blurr": )", ConfigJson(config), "}"));
}

class RawCheckpointTest : public ::testing::Test {
 protected:
  void SetUp() override {
    config_ = Tiny();
    weights_ = *MakeSyntheticWeights(config_, 3);
    dir_ = MakeTempDir();
  }
  // The synthetic weights named for `layout`, in table order, with `rename` applied to the
  // canonical names first (an empty result drops the tensor).
  std::vector<std::pair<std::string, Tensor>> Named(CheckpointLayout layout,
                                                    std::function<std::string(const std::string&)> rename = nullptr) {
    std::vector<std::pair<std::string, Tensor>> out;
    for (const WeightSpec& spec : Pi0WeightTable(config_)) {
      const std::string canonical = rename ? rename(spec.name) : spec.name;
      if (canonical.empty()) continue;
      out.emplace_back(CheckpointTensorName(canonical, layout), weights_.at(spec.name));
    }
    return out;
  }
  absl::StatusOr<Checkpoint> Write(const std::vector<std::pair<std::string, Tensor>>& tensors,
                                   const CheckpointLoadOptions& options = {}) {
    WriteRawCheckpoint(dir_, tensors, config_);
    return LoadCheckpoint(dir_, options);
  }
  std::string Error(const std::vector<std::pair<std::string, Tensor>>& tensors) {
    auto ckpt = Write(tensors);
    EXPECT_FALSE(ckpt.ok());
    return std::string(ckpt.status().message());
  }
  Pi0Config config_;
  HostWeights weights_;
  std::string dir_;
};

std::string EmbedTokensInsteadOfLmHead(const std::string& name) {
  return name == kEmbeddingName ? std::string(kEmbedTokensName) : name;
}

TEST_F(RawCheckpointTest, TiedEmbeddingAsEmbedTokensInEitherLayout) {
  for (CheckpointLayout layout : {CheckpointLayout::kOpenpi, CheckpointLayout::kLerobot}) {
    auto ckpt = Write(Named(layout, EmbedTokensInsteadOfLmHead));
    ASSERT_TRUE(ckpt.ok()) << ckpt.status();
    EXPECT_EQ(ckpt->layout, layout);
    const Tensor& e = ckpt->weights.at(kEmbeddingName);
    EXPECT_EQ(std::memcmp(e.raw(), weights_.at(kEmbeddingName).raw(), e.nbytes()), 0);
    EXPECT_TRUE(ckpt->ignored_tensors.empty());
  }
}

TEST_F(RawCheckpointTest, TiedEmbeddingStoredTwiceUsesTheLmHead) {
  for (CheckpointLayout layout : {CheckpointLayout::kOpenpi, CheckpointLayout::kLerobot}) {
    auto tensors = Named(layout);
    // A different embed_tokens of the same shape: the lm_head must win.
    tensors.emplace_back(CheckpointTensorName(kEmbedTokensName, layout), *MakeSyntheticTensor(config_, 99, kEmbeddingName));
    auto ckpt = Write(tensors);
    ASSERT_TRUE(ckpt.ok()) << ckpt.status();
    const Tensor& e = ckpt->weights.at(kEmbeddingName);
    EXPECT_EQ(std::memcmp(e.raw(), weights_.at(kEmbeddingName).raw(), e.nbytes()), 0);
    EXPECT_THAT(ckpt->ignored_tensors, ElementsAre(CheckpointTensorName(kEmbedTokensName, layout)));
  }
}

TEST_F(RawCheckpointTest, TiedEmbeddingTwiceWithDifferentShapes) {
  auto tensors = Named(CheckpointLayout::kOpenpi);
  tensors.emplace_back(kEmbedTokensName, *Tensor::Host(DType::kF32, {1000, 64}));
  EXPECT_THAT(Error(tensors), HasSubstr("the tied embedding is stored twice with different shapes"));
}

TEST_F(RawCheckpointTest, NoEmbeddingAtAll) {
  auto ckpt = Write(Named(CheckpointLayout::kLerobot, [](const std::string& n) {
    return n == kEmbeddingName ? std::string() : n;
  }));
  EXPECT_TRUE(absl::IsNotFound(ckpt.status())) << ckpt.status();
  EXPECT_THAT(ckpt.status().message(),
              HasSubstr("no token embedding: expected 'model.paligemma_with_expert.paligemma.language_model.lm_head.weight'"));
}

TEST_F(RawCheckpointTest, OpenpiLayoutWithLerobotModelPrefix) {
  std::vector<std::pair<std::string, Tensor>> tensors;
  for (auto& [name, t] : Named(CheckpointLayout::kOpenpi)) tensors.emplace_back("model." + name, t);
  tensors.emplace_back("model." + std::string(kExpertLmHeadName), *Tensor::Host(DType::kF32, {1024, 32}));
  auto ckpt = Write(tensors);
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_EQ(ckpt->layout, CheckpointLayout::kOpenpi);
  EXPECT_THAT(ckpt->ignored_tensors, ElementsAre("model." + std::string(kExpertLmHeadName)));
  EXPECT_EQ(ckpt->weights.size(), Pi0WeightTable(config_).size());
}

TEST_F(RawCheckpointTest, OpenpiExpertLmHeadIsIgnored) {
  auto tensors = Named(CheckpointLayout::kOpenpi);
  tensors.emplace_back(kExpertLmHeadName, *Tensor::Host(DType::kF32, {1024, 32}));
  auto ckpt = Write(tensors);
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_THAT(ckpt->ignored_tensors, ElementsAre(kExpertLmHeadName));
}

TEST_F(RawCheckpointTest, LerobotNormalizationBuffersAreIgnored) {
  auto tensors = Named(CheckpointLayout::kLerobot);
  Tensor inf = *Tensor::Host(DType::kF32, {8});
  for (int i = 0; i < 8; ++i) inf.data<float>()[i] = INFINITY;
  tensors.emplace_back("normalize_inputs.buffer_observation_state.mean", inf);
  tensors.emplace_back("unnormalize_outputs.buffer_action.std", inf);
  tensors.emplace_back(CheckpointTensorName(kExpertLmHeadName, CheckpointLayout::kLerobot),
                       *Tensor::Host(DType::kF32, {1024, 32}));
  auto ckpt = Write(tensors);
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_THAT(ckpt->ignored_tensors,
              ElementsAre("model.paligemma_with_expert.gemma_expert.lm_head.weight",
                          "normalize_inputs.buffer_observation_state.mean", "unnormalize_outputs.buffer_action.std"));
}

TEST_F(RawCheckpointTest, MixedDtypesAreAccepted) {
  auto tensors = Named(CheckpointLayout::kOpenpi);
  Tensor& norm = tensors[10].second;
  Tensor b = *Tensor::Host(DType::kBF16, norm.shape());
  ConvertFromFloat(norm.data<float>(), DType::kBF16, b.raw(), norm.numel());
  norm = b;
  auto ckpt = Write(tensors);
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_EQ(ckpt->dtype, "mixed bf16+f32");
}

TEST_F(RawCheckpointTest, WrongShape) {
  const std::string q = std::string(kLlmPrefix) + "layers.0.self_attn.q_proj.weight";
  for (CheckpointLayout layout : {CheckpointLayout::kOpenpi, CheckpointLayout::kLerobot}) {
    auto tensors = Named(layout);
    for (auto& [name, t] : tensors) {
      if (name == CheckpointTensorName(q, layout)) t = *Tensor::Host(DType::kF32, {64, 32});
    }
    EXPECT_THAT(Error(tensors), HasSubstr(absl::StrCat(CheckpointTensorName(q, layout), ": expected [64, 64], got [64, 32]")));
  }
}

TEST_F(RawCheckpointTest, UnsupportedDtype) {
  auto tensors = Named(CheckpointLayout::kOpenpi);
  tensors[5].second = *Tensor::Host(DType::kI32, tensors[5].second.shape());
  const std::string name = tensors[5].first;
  EXPECT_THAT(Error(tensors), HasSubstr(name + ": dtype I32 is not supported (expected F32, BF16 or F16)"));
}

TEST_F(RawCheckpointTest, MissingTensors) {
  const std::string a = std::string(kExpertPrefix) + "layers.1.mlp.gate_proj.weight";
  const std::string b = "action_out_proj.bias";
  auto ckpt = Write(Named(CheckpointLayout::kLerobot, [&](const std::string& n) {
    return n == a || n == b ? std::string() : n;
  }));
  EXPECT_TRUE(absl::IsNotFound(ckpt.status())) << ckpt.status();
  EXPECT_THAT(ckpt.status().message(), HasSubstr("(lerobot layout) is missing 2 of"));
  EXPECT_THAT(ckpt.status().message(),
              HasSubstr("model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.gate_proj.weight, model.action_out_proj.bias"));
}

TEST_F(RawCheckpointTest, UnexpectedExtraTensors) {
  auto tensors = Named(CheckpointLayout::kOpenpi);
  tensors.emplace_back("extra.weight", weights_.at("state_proj.bias"));
  tensors.emplace_back(std::string(kLlmPrefix) + "layers.2.input_layernorm.weight", weights_.at("state_proj.bias"));
  const std::string error = Error(tensors);
  EXPECT_THAT(error, HasSubstr("unused tensors (nothing in the model reads them, 2 in all): "));
  EXPECT_THAT(error, HasSubstr("extra.weight"));
  EXPECT_THAT(error, HasSubstr("language_model.layers.2.input_layernorm.weight"));
}

TEST_F(RawCheckpointTest, UnknownLayout) {
  std::vector<std::pair<std::string, Tensor>> tensors = {{"encoder.weight", weights_.at("state_proj.bias")},
                                                         {"decoder.weight", weights_.at("state_proj.bias")}};
  const std::string error = Error(tensors);
  EXPECT_THAT(error, HasSubstr("unknown tensor layout"));
  EXPECT_THAT(error, HasSubstr("'paligemma_with_expert.paligemma.model.language_model.layers.'"));
  EXPECT_THAT(error, HasSubstr("'model.paligemma_with_expert.paligemma.language_model.model.layers.'"));
  EXPECT_THAT(error, HasSubstr("decoder.weight"));
}

TEST_F(RawCheckpointTest, MixedLayouts) {
  auto tensors = Named(CheckpointLayout::kOpenpi);
  for (auto& [name, t] : Named(CheckpointLayout::kLerobot)) tensors.emplace_back(name, t);
  EXPECT_THAT(Error(tensors), HasSubstr("mixed tensor layouts"));
}

TEST_F(RawCheckpointTest, VocabComesFromTheEmbeddingAndMustMatchABlurrConfig) {
  config_.vocab_size = 999;  // config.json now disagrees with the 1024-row embedding
  EXPECT_THAT(Error(Named(CheckpointLayout::kOpenpi)),
              HasSubstr("config.json says vocab_size 999 but paligemma_with_expert.paligemma.lm_head.weight has 1024 rows"));
}

TEST_F(RawCheckpointTest, ForeignConfigMeansThePi0Preset) {
  ASSERT_TRUE(WriteSafetensors(dir_ + "/model.safetensors", Named(CheckpointLayout::kOpenpi), {}).ok());
  WriteFile(dir_ + "/config.json", R"({"type": "pi0", "chunk_size": 50, "n_action_steps": 50})");
  auto ckpt = LoadCheckpoint(dir_, {});
  EXPECT_THAT(ckpt.status().message(),
              HasSubstr("paligemma_with_expert.paligemma.lm_head.weight: expected [<vocab>, 2048], got [1024, 64]"));
  fs::remove(dir_ + "/config.json");  // no config.json: the same
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr("expected [<vocab>, 2048]"));
  // The preset option overrides config.json, even one that does not parse.
  WriteFile(dir_ + "/config.json", "{garbage");
  CheckpointLoadOptions options;
  options.preset = "pi0-tiny";
  auto tiny = LoadCheckpoint(dir_, options);
  ASSERT_TRUE(tiny.ok()) << tiny.status();
  EXPECT_EQ(ConfigJson(tiny->config), ConfigJson(config_));
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr("config.json: not a JSON object"));
  options.preset = "pi9";
  EXPECT_TRUE(absl::IsNotFound(LoadCheckpoint(dir_, options).status()));
  WriteFile(dir_ + "/config.json", R"({"chunk_size": "fifty"})");
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr("chunk_size: expected an integer"));
}

TEST_F(RawCheckpointTest, BadBlurrConfigBlock) {
  ASSERT_TRUE(WriteSafetensors(dir_ + "/model.safetensors", Named(CheckpointLayout::kOpenpi), {}).ok());
  WriteFile(dir_ + "/config.json", R"({"blurr": {"preset": "pi0-tiny", "llm": {"widht": 64}}})");
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr("blurr.llm.widht: unknown key"));
  WriteFile(dir_ + "/config.json", R"({"blurr": {"preset": "pi0-tiny", "action_dim": 8.5}})");
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr("blurr.action_dim: expected an integer"));
  WriteFile(dir_ + "/config.json", R"({"blurr": {"preset": "pi0-tiny", "expert": {"depth": 3}}})");
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr("bad model config"));
}

TEST(CheckpointErrorsTest, IndexPointingToAMissingShard) {
  const std::string dir = MakeTempDir();
  CheckpointWriteOptions options = Options(CheckpointLayout::kOpenpi, DType::kBF16);
  options.shard_bytes = 64 << 10;
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, Tiny(), 1, options).ok());
  const nlohmann::json index =
      nlohmann::json::parse(*loader_internal::ReadFileToString(dir + "/model.safetensors.index.json"));
  const std::string shard = index["weight_map"]["action_out_proj.weight"].get<std::string>();
  ASSERT_TRUE(fs::remove(dir + "/" + shard));
  auto ckpt = LoadCheckpoint(dir, {});
  EXPECT_TRUE(absl::IsNotFound(ckpt.status())) << ckpt.status();
  EXPECT_THAT(ckpt.status().message(), HasSubstr(absl::StrCat("shard '", shard, "' (holding ")));
  EXPECT_THAT(ckpt.status().message(), HasSubstr("does not exist"));
}

TEST(CheckpointErrorsTest, TruncatedModelFile) {
  const std::string dir = MakeTempDir();
  ASSERT_TRUE(WriteSyntheticCheckpoint(dir, Tiny(), 1, Options(CheckpointLayout::kOpenpi, DType::kF32)).ok());
  fs::resize_file(dir + "/model.safetensors", fs::file_size(dir + "/model.safetensors") - 100);
  auto ckpt = LoadCheckpoint(dir, {});
  EXPECT_TRUE(absl::IsDataLoss(ckpt.status())) << ckpt.status();
  EXPECT_THAT(ckpt.status().message(), HasSubstr("lies beyond the"));
}

TEST(CheckpointErrorsTest, NoDirectoryOrNoModelFile) {
  EXPECT_TRUE(absl::IsNotFound(LoadCheckpoint(MakeTempDir() + "/absent", {}).status()));
  const std::string empty = MakeTempDir();
  EXPECT_THAT(LoadCheckpoint(empty, {}).status().message(), HasSubstr("no model.safetensors"));
}

// --- Norm stats discovery --------------------------------------------------------------------

class NormStatsDiscoveryTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir();
    CheckpointWriteOptions options = Options(CheckpointLayout::kOpenpi, DType::kF32);
    options.synthetic_norm_stats = SyntheticNormStats::kNone;
    ASSERT_TRUE(WriteSyntheticCheckpoint(dir_, Tiny(), 1, options).ok());
  }
  void AddAsset(const std::string& id, uint64_t seed) {
    fs::create_directories(dir_ + "/assets/" + id);
    WriteFile(dir_ + "/assets/" + id + "/norm_stats.json", NormStatsToJson(MakeSyntheticNormStats(seed, 3, 2)));
  }
  std::string dir_;
};

TEST_F(NormStatsDiscoveryTest, NoneIsFine) {
  auto ckpt = LoadCheckpoint(dir_, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_FALSE(ckpt->norm_stats.has_value());
  EXPECT_EQ(ckpt->norm_stats_path, "");
}

TEST_F(NormStatsDiscoveryTest, OneAssetIdIsUsed) {
  AddAsset("franka", 4);
  auto ckpt = LoadCheckpoint(dir_, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  ASSERT_TRUE(ckpt->norm_stats.has_value());
  EXPECT_EQ(ckpt->norm_stats->state.mean, MakeSyntheticNormStats(4, 3, 2).state.mean);
  EXPECT_EQ(ckpt->norm_stats_path, dir_ + "/assets/franka/norm_stats.json");
}

TEST_F(NormStatsDiscoveryTest, SeveralAssetIdsNeedAChoice) {
  AddAsset("franka", 4);
  AddAsset("droid", 5);
  fs::create_directories(dir_ + "/assets/empty");  // no norm_stats.json: not an asset with stats
  auto ckpt = LoadCheckpoint(dir_, {});
  EXPECT_THAT(ckpt.status().message(), HasSubstr("several asset ids have norm stats (droid, franka)"));
  CheckpointLoadOptions options;
  options.norm_stats_asset_id = "droid";
  ckpt = LoadCheckpoint(dir_, options);
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_EQ(ckpt->norm_stats->actions.std, MakeSyntheticNormStats(5, 3, 2).actions.std);
  options.norm_stats_asset_id = "ur5e";
  ckpt = LoadCheckpoint(dir_, options);
  EXPECT_TRUE(absl::IsNotFound(ckpt.status()));
  EXPECT_THAT(ckpt.status().message(), HasSubstr("no assets/ur5e/norm_stats.json (asset ids with norm stats: droid, franka)"));
  options.norm_stats_asset_id = "../x";
  EXPECT_FALSE(LoadCheckpoint(dir_, options).ok());
}

TEST_F(NormStatsDiscoveryTest, TopLevelFileWinsAndBadFilesAreErrors) {
  AddAsset("franka", 4);
  AddAsset("droid", 5);
  WriteFile(dir_ + "/norm_stats.json", NormStatsToJson(MakeSyntheticNormStats(6, 3, 2)));
  auto ckpt = LoadCheckpoint(dir_, {});
  ASSERT_TRUE(ckpt.ok()) << ckpt.status();
  EXPECT_EQ(ckpt->norm_stats->state.mean, MakeSyntheticNormStats(6, 3, 2).state.mean);
  WriteFile(dir_ + "/norm_stats.json", R"({"norm_stats": {"state": {"mean": [1], "std": [-1]}}})");
  EXPECT_THAT(LoadCheckpoint(dir_, {}).status().message(), HasSubstr(dir_ + "/norm_stats.json: "));
}

// --- Config JSON ---------------------------------------------------------------------------

TEST(Pi0ConfigJsonTest, RoundTripIsExact) {
  Pi0Config c = *Pi0ConfigFromPreset("pi0");
  c.name = "custom";
  c.vision.layer_norm_eps = 1.2345678e-7f;
  c.llm.rms_norm_eps = 0.1f;
  c.expert.depth = 3;
  c.llm.depth = 3;
  c.vocab_size = 12345678901;
  c.camera_names = {"a", "b"};
  c.time_min_period = 3.0e-3f;
  c.rope_max_wavelength = 12345.678f;
  const nlohmann::json j = Pi0ConfigToJson(c, "pi0");
  auto back = Pi0ConfigFromJson(nlohmann::json::parse(j.dump()));
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->name, "custom");
  EXPECT_EQ(back->vision.layer_norm_eps, c.vision.layer_norm_eps);
  EXPECT_EQ(back->llm.rms_norm_eps, c.llm.rms_norm_eps);
  EXPECT_EQ(back->expert.depth, 3);
  EXPECT_EQ(back->vocab_size, 12345678901);
  EXPECT_EQ(back->camera_names, c.camera_names);
  EXPECT_EQ(back->time_min_period, c.time_min_period);
  EXPECT_EQ(back->rope_max_wavelength, c.rope_max_wavelength);
  EXPECT_EQ(Pi0ConfigToJson(*back, "pi0").dump(), j.dump());
  EXPECT_THAT(j.dump(), HasSubstr("\"rms_norm_eps\":0.1"));  // short, not 0.10000000149011612
}

}  // namespace
}  // namespace blurr
