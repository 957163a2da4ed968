// The whole pi0 forward pass on the CUDA backend against the CPU reference: same synthetic weights
// (engine/loader/synthetic.h), same prompt, observation and noise; the action chunk of the CUDA F32
// backend within 1e-4 relative L2 of the CPU's, the CUDA BF16 backend's within 3e-2. For pi0-tiny
// and for the full pi0 widths (SigLIP So400m/14 at 224, Gemma-2B, Gemma-300M, 50 x 32; depth 2 per
// stack and a 1024-token vocabulary to keep the CPU side affordable), with 1, 2 and 3 cameras
// (the others absent) and each preset's options (baseline, pi0, blurr). The CPU runs the same
// options in fp32 with graphs off. BF16 runs on two backends: the default one and one with the
// other setting of each switch (the attention's cluster combine, BLURR_CUDA_ATTN_CLUSTER_COMBINE;
// the batch attention kernel, BLURR_CUDA_ATTN_BATCH, which serves several cameras and batches of
// robots; the decoder layer's K-split o and down, BLURR_CUDA_SPLIT_RESIDUAL), so whichever is the
// default, the whole Act is checked through both.
#include <cmath>
#include <cstdio>
#include <deque>
#include <map>
#include <memory>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "engine/backend/cpu/cpu_backend.h"
#include "engine/backend/cuda/cuda_backend.h"
#include "engine/core/status.h"
#include "engine/loader/synthetic.h"
#include "engine/model/inference_options.h"
#include "engine/model/pi0_config.h"
#include "engine/model/pi0_model.h"
#include "gpu_test_util.h"
#include "../engine/model/model_test_util.h"

namespace blurr {
namespace {

using gpu_test::RelL2;
using gpu_test::ScopedEnv;
using testing_util::RandomObservation;
using testing_util::RandomPrompt;

constexpr double kF32Tol = 1e-4;
constexpr double kBf16Tol = 3e-2;
constexpr uint64_t kWeightSeed = 20240611;

Pi0Config ConfigNamed(const std::string& name) {
  if (name == "pi0-tiny") return Pi0ConfigFromPreset("pi0-tiny").value();
  Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  c.name = "pi0-depth2";
  c.vision.depth = 2;
  c.llm.depth = 2;
  c.expert.depth = 2;
  c.vocab_size = 1024;
  return c;
}

// One model per backend over shared weights, built once per config for the whole suite.
struct Models {
  Pi0Config config;
  HostWeights weights;
  std::unique_ptr<Backend> cpu, cuda_f32, cuda_bf16;
  std::unique_ptr<Backend> cuda_bf16_alt;  // bf16, the other cluster-combine, batch, K-split settings
  std::unique_ptr<Pi0Model> cpu_model, f32_model, bf16_model, bf16_alt_model;
};

// An on/off switch of a CUDA backend (a CudaBackendInfo field); false for any other backend.
bool On(const Backend& backend, bool CudaBackendInfo::*field) {
  const auto info = GetCudaBackendInfo(backend);
  return info.ok() && *info.*field;
}

// The on/off switches the alt backend flips.
constexpr std::pair<const char*, bool CudaBackendInfo::*> kOnOffSwitches[] = {
    {"BLURR_CUDA_ATTN_CLUSTER_COMBINE", &CudaBackendInfo::attention_cluster_combine},
    {"BLURR_CUDA_ATTN_BATCH", &CudaBackendInfo::attention_batch},
};

// A K-split count of a CUDA backend (a CudaBackendInfo field), -1 for any other backend.
int Splits(const Backend& backend, int CudaBackendInfo::*field) {
  const auto info = GetCudaBackendInfo(backend);
  return info.ok() ? *info.*field : -1;
}

// The K-split switches the alt backend flips (to 0 where the default splits, else to 4); the
// q|k|v and GemmResidualNorm ones were removed in session 20.
constexpr std::pair<const char*, int CudaBackendInfo::*> kSplitSwitches[] = {
    {"BLURR_CUDA_SPLIT_RESIDUAL", &CudaBackendInfo::split_residual},
};

bool ClusterCombineOn(const Backend& backend) { return On(backend, &CudaBackendInfo::attention_cluster_combine); }

std::map<std::string, std::unique_ptr<Models>>& Cache() {
  static auto* cache = new std::map<std::string, std::unique_ptr<Models>>();
  return *cache;
}

Models* GetModels(const std::string& name) {
  auto& slot = Cache()[name];
  if (slot != nullptr) return slot.get();
  auto m = std::make_unique<Models>();
  m->config = ConfigNamed(name);
  auto weights = MakeSyntheticWeights(m->config, kWeightSeed);
  EXPECT_TRUE(weights.ok()) << weights.status();
  if (!weights.ok()) return nullptr;
  m->weights = *std::move(weights);
  m->cpu = CreateCpuBackend().value();
  auto f32 = CreateCudaBackend(0, DType::kF32);
  auto bf16 = CreateCudaBackend(0, DType::kBF16);
  EXPECT_TRUE(f32.ok()) << f32.status();
  EXPECT_TRUE(bf16.ok()) << bf16.status();
  if (!f32.ok() || !bf16.ok()) return nullptr;
  m->cuda_f32 = *std::move(f32);
  m->cuda_bf16 = *std::move(bf16);
  {
    std::deque<ScopedEnv> flipped;
    for (const auto& [variable, field] : kOnOffSwitches) {
      flipped.emplace_back(variable, On(*m->cuda_bf16, field) ? "0" : "1");
    }
    for (const auto& [variable, field] : kSplitSwitches) {
      flipped.emplace_back(variable, Splits(*m->cuda_bf16, field) > 0 ? "0" : "4");
    }
    auto alt = CreateCudaBackend(0, DType::kBF16);
    EXPECT_TRUE(alt.ok()) << alt.status();
    if (!alt.ok()) return nullptr;
    m->cuda_bf16_alt = *std::move(alt);
  }
  for (const auto& [variable, field] : kOnOffSwitches) {
    EXPECT_NE(On(*m->cuda_bf16, field), On(*m->cuda_bf16_alt, field)) << variable;
  }
  for (const auto& [variable, field] : kSplitSwitches) {
    EXPECT_NE(Splits(*m->cuda_bf16, field) > 0, Splits(*m->cuda_bf16_alt, field) > 0) << variable;
  }
  for (auto [backend, model] : {std::pair{m->cpu.get(), &m->cpu_model}, std::pair{m->cuda_f32.get(), &m->f32_model},
                                std::pair{m->cuda_bf16.get(), &m->bf16_model},
                                std::pair{m->cuda_bf16_alt.get(), &m->bf16_alt_model}}) {
    auto created = Pi0Model::Create(m->config, m->weights, backend);
    EXPECT_TRUE(created.ok()) << backend->Name() << ": " << created.status();
    if (!created.ok()) return nullptr;
    *model = *std::move(created);
  }
  slot = std::move(m);
  return slot.get();
}

absl::StatusOr<std::vector<float>> RunAct(Pi0Model& model, const std::vector<int32_t>& ids,
                                          const std::vector<uint8_t>& mask, const InferenceOptions& options,
                                          const testing_util::Observation& obs, int64_t* graph_kernels = nullptr) {
  BLURR_ASSIGN_OR_RETURN(Pi0Episode episode, model.PrepareEpisode(ids, mask, options));
  BLURR_ASSIGN_OR_RETURN(ActResult result, model.Act(episode, obs.Request()));
  if (graph_kernels != nullptr) *graph_kernels = result.graph_kernels;
  return result.actions;
}

using Param = std::tuple<std::string, std::string>;  // config, preset

class Pi0CudaActTest : public ::testing::TestWithParam<Param> {
 protected:
  void SetUp() override { BLURR_SKIP_WITHOUT_CUDA(); }
  static void TearDownTestSuite() { Cache().clear(); }  // release the GPUs before static teardown
};

TEST_P(Pi0CudaActTest, ChunkMatchesTheCpuReference) {
  const auto& [config_name, preset] = GetParam();
  Models* m = GetModels(config_name);
  ASSERT_NE(m, nullptr);
  const Pi0Config& c = m->config;
  const InferenceOptions options = InferenceOptionsFromPreset(preset).value();
  InferenceOptions cpu_options = options;
  cpu_options.precision = Precision::kFp32;
  cpu_options.graphs = CudaGraphs::kOff;
  InferenceOptions f32_options = options;
  f32_options.precision = Precision::kFp32;
  InferenceOptions bf16_options = options;
  bf16_options.precision = Precision::kBf16;

  std::vector<int32_t> ids;
  std::vector<uint8_t> mask;
  RandomPrompt(c, 9, 31, ids, mask);
  for (int cameras = 1; cameras <= c.max_cameras(); ++cameras) {
    SCOPED_TRACE(absl::StrCat(config_name, " preset ", preset, ", ", cameras, " camera(s)"));
    testing_util::Observation obs = RandomObservation(c, 100 + cameras);
    for (int i = cameras; i < c.max_cameras(); ++i) obs.cameras[i] = CameraInput{};  // absent
    const auto want = RunAct(*m->cpu_model, ids, mask, cpu_options, obs);
    ASSERT_TRUE(want.ok()) << want.status();
    ASSERT_EQ(want->size(), static_cast<size_t>(c.action_horizon) * c.action_dim);
    ASSERT_GT(RelL2(*want, obs.noise), 1e-3) << "the reference did not move the noise";

    const auto f32 = RunAct(*m->f32_model, ids, mask, f32_options, obs);
    ASSERT_TRUE(f32.ok()) << f32.status();
    EXPECT_EQ(gpu_test::CountNonFinite(*f32), 0u);
    const double f32_err = RelL2(*f32, *want);
    EXPECT_LE(f32_err, kF32Tol) << "CUDA f32";

    // bf16 on both paths: [0] the default backend, [1] the other cluster-combine and batch settings.
    double bf16_err[2] = {0.0, 0.0};
    bool combine[2] = {false, false};
    Pi0Model* bf16_models[2] = {m->bf16_model.get(), m->bf16_alt_model.get()};
    for (int path = 0; path < 2; ++path) {
      Backend& backend = *bf16_models[path]->backend();
      combine[path] = ClusterCombineOn(backend);
      SCOPED_TRACE(absl::StrCat("bf16, cluster combine ", combine[path] ? "on" : "off"));
      const auto bf16 = RunAct(*bf16_models[path], ids, mask, bf16_options, obs);
      ASSERT_TRUE(bf16.ok()) << bf16.status();
      EXPECT_EQ(gpu_test::CountNonFinite(*bf16), 0u);
      bf16_err[path] = RelL2(*bf16, *want);
      EXPECT_LE(bf16_err[path], kBf16Tol) << "CUDA bf16";
    }
    std::printf("[ %-10s %-8s %d cam ] rel L2 vs cpu: f32 %.3g, bf16 %.3g (cluster combine %s), bf16 %.3g "
                "(cluster combine %s)\n",
                config_name.c_str(), preset.c_str(), cameras, f32_err, bf16_err[0], combine[0] ? "on" : "off",
                bf16_err[1], combine[1] ? "on" : "off");
  }
}

// Repeated Acts reuse the model's buffers: the same inputs give the same chunk bit for bit, and
// with graphs on both report the same kernel count (recorded by the first, replayed by the second).
TEST_P(Pi0CudaActTest, RepeatedActsAreIdentical) {
  const auto& [config_name, preset] = GetParam();
  if (config_name != "pi0-tiny") GTEST_SKIP() << "covered by pi0-tiny";
  Models* m = GetModels(config_name);
  ASSERT_NE(m, nullptr);
  std::vector<int32_t> ids;
  std::vector<uint8_t> mask;
  RandomPrompt(m->config, 7, 3, ids, mask);
  const testing_util::Observation obs = RandomObservation(m->config, 9);
  const InferenceOptions options = InferenceOptionsFromPreset(preset).value();
  for (Pi0Model* model : {m->f32_model.get(), m->bf16_model.get()}) {
    int64_t kernels_a = 0, kernels_b = 0;
    const auto a = RunAct(*model, ids, mask, options, obs, &kernels_a);
    const auto b = RunAct(*model, ids, mask, options, obs, &kernels_b);
    ASSERT_TRUE(a.ok()) << model->backend()->Name() << ": " << a.status();
    ASSERT_TRUE(b.ok()) << model->backend()->Name() << ": " << b.status();
    EXPECT_EQ(*a, *b) << model->backend()->Name();
    if (options.graphs == CudaGraphs::kOn) {
      EXPECT_GT(kernels_a, 0) << model->backend()->Name();
      EXPECT_EQ(kernels_b, kernels_a) << model->backend()->Name();
      std::printf("[ %-10s %-8s ] %s: %lld kernels per Act in graphs\n", config_name.c_str(), preset.c_str(),
                  model->backend()->Name().c_str(), static_cast<long long>(kernels_a));
    } else {
      EXPECT_EQ(kernels_a, -1) << model->backend()->Name();
    }
  }
}

// A batch of robots (different instructions and camera sets) in one ActBatch gives each robot the
// chunk of its own Act: within the F32 tolerance of the CPU reference on CUDA F32, and within the
// BF16 tolerance on BF16 (the stacked GEMMs may take other cuBLASLt algorithms than one robot's).
// The batch runs three times: eager, then recorded into graphs (a batch key's second use), then
// replayed; all three give the same chunks bit for bit.
TEST_P(Pi0CudaActTest, BatchedActsMatchSingleActs) {
  const auto& [config_name, preset] = GetParam();
  Models* m = GetModels(config_name);
  ASSERT_NE(m, nullptr);
  const Pi0Config& c = m->config;
  constexpr int kRobots = 3;
  std::vector<std::vector<int32_t>> ids(kRobots);
  std::vector<std::vector<uint8_t>> masks(kRobots);
  std::vector<testing_util::Observation> obs;
  for (int r = 0; r < kRobots; ++r) {
    RandomPrompt(c, 4 + 3 * r, 60 + r, ids[r], masks[r]);
    obs.push_back(RandomObservation(c, 300 + r));
    if (r == 1) obs[r].cameras[c.max_cameras() - 1] = CameraInput{};  // one camera absent
  }
  const InferenceOptions options = InferenceOptionsFromPreset(preset).value();
  InferenceOptions cpu_options = options;
  cpu_options.precision = Precision::kFp32;
  cpu_options.graphs = CudaGraphs::kOff;
  std::vector<std::vector<float>> want;
  for (int r = 0; r < kRobots; ++r) {
    const auto a = RunAct(*m->cpu_model, ids[r], masks[r], cpu_options, obs[r]);
    ASSERT_TRUE(a.ok()) << a.status();
    want.push_back(*a);
  }
  // bf16 on both settings of the switches (the batch attention kernel on one, per-robot calls on the other).
  for (auto [model, precision, tol] : {std::tuple{m->f32_model.get(), Precision::kFp32, kF32Tol},
                                       std::tuple{m->bf16_model.get(), Precision::kBf16, kBf16Tol},
                                       std::tuple{m->bf16_alt_model.get(), Precision::kBf16, kBf16Tol}}) {
    SCOPED_TRACE(absl::StrCat(config_name, " ", preset, " on ", model->backend()->Name()));
    ASSERT_TRUE(model->ReserveBatch(kRobots).ok());
    InferenceOptions o = options;
    o.precision = precision;
    std::vector<Pi0Episode> episodes;
    for (int r = 0; r < kRobots; ++r) episodes.push_back(model->PrepareEpisode(ids[r], masks[r], o).value());
    const std::vector<const Pi0Episode*> eps = {&episodes[0], &episodes[1], &episodes[2]};
    std::vector<ActRequest> requests;
    for (int r = 0; r < kRobots; ++r) requests.push_back(obs[r].Request());
    std::vector<std::vector<float>> first;
    for (int run = 0; run < 3; ++run) {
      auto results = model->ActBatch(eps, requests);
      ASSERT_TRUE(results.ok()) << "run " << run << ": " << results.status();
      for (int r = 0; r < kRobots; ++r) {
        const std::vector<float>& got = (*results)[r].actions;
        EXPECT_EQ(gpu_test::CountNonFinite(got), 0u);
        if (run == 0) {
          const double err = RelL2(got, want[r]);
          EXPECT_LE(err, tol) << "robot " << r;
          std::printf("[ %-10s %-8s batch of %d ] %s robot %d: rel L2 vs cpu %.3g\n", config_name.c_str(),
                      preset.c_str(), kRobots, model->backend()->Name().c_str(), r, err);
          first.push_back(got);
        } else {
          EXPECT_EQ(got, first[r]) << "run " << run << ", robot " << r;
        }
      }
      if (o.graphs == CudaGraphs::kOn && o.prefix_reuse == PrefixReuse::kPerAct && run == 2) {
        EXPECT_GT((*results)[0].graph_kernels, 0) << "the third run replays the batch's graphs";
        EXPECT_EQ((*results)[0].graph_use, GraphUse::kReplayed) << GraphUseName((*results)[0].graph_use);
      }
    }
  }
}

std::string ParamName(const ::testing::TestParamInfo<Param>& info) {
  std::string name = absl::StrCat(std::get<0>(info.param), "_", std::get<1>(info.param));
  for (char& ch : name) {
    if (ch == '-') ch = '_';
  }
  return name;
}

INSTANTIATE_TEST_SUITE_P(Presets, Pi0CudaActTest,
                         ::testing::Combine(::testing::Values("pi0-tiny", "pi0-depth2"),
                                            ::testing::Values("baseline", "pi0", "blurr")),
                         ParamName);

}  // namespace
}  // namespace blurr
