// Properties of the pi0 forward pass on the CPU reference backend: every exact shortcut equals the
// plain computation, masking equals absence, the prefix never sees the suffix, and the options
// change what they should.
#include "engine/model/pi0_model.h"

#include <gtest/gtest.h>

#include "model_test_util.h"

namespace blurr {
namespace {

using testing_util::CpuOptions;
using testing_util::kNoShortcuts;
using testing_util::MakeTestModel;
using testing_util::RandomObservation;
using testing_util::RandomPrompt;
using testing_util::RelL2;
using testing_util::TensorValues;

constexpr double kTol = 2e-5;  // fp32, different summation orders


class Pi0ModelTest : public ::testing::Test {
 protected:
  void SetUp() override {
    m_ = MakeTestModel(Pi0ConfigFromPreset("pi0-tiny").value(), 11);
    ASSERT_NE(m_, nullptr);
    RandomPrompt(m_->config, 9, 5, ids_, mask_);
  }

  std::vector<float> Run(const testing_util::Observation& obs, const InferenceOptions& options,
                         const ExactShortcuts& shortcuts = {}) {
    auto ep = m_->model->PrepareEpisode(ids_, mask_, options, shortcuts);
    EXPECT_TRUE(ep.ok()) << ep.status();
    if (!ep.ok()) return {};
    auto r = m_->model->Act(*ep, obs.Request());
    EXPECT_TRUE(r.ok()) << r.status();
    if (!r.ok()) return {};
    EXPECT_EQ(r->graph_kernels, -1) << "the CPU backend runs no graphs";
    return r->actions;
  }

  std::unique_ptr<testing_util::TestModel> m_;
  std::vector<int32_t> ids_;
  std::vector<uint8_t> mask_;
};

TEST_F(Pi0ModelTest, ActProducesAFiniteChunkThatDependsOnTheInputs) {
  const auto obs = RandomObservation(m_->config, 1);
  const std::vector<float> a = Run(obs, CpuOptions());
  ASSERT_EQ(a.size(), static_cast<size_t>(m_->config.action_horizon * m_->config.action_dim));
  for (float v : a) ASSERT_TRUE(std::isfinite(v));
  // The chunk is not the noise (the model moved it) and changes with image, state and noise.
  EXPECT_GT(RelL2(a, obs.noise), 1e-3);
  for (int what = 0; what < 3; ++what) {
    auto other = obs;
    if (what == 0) other.images[0][5] ^= 0x55;
    if (what == 1) other.state[0] += 0.5f;
    if (what == 2) other.noise[3] += 0.5f;
    EXPECT_GT(RelL2(Run(other, CpuOptions()), a), 1e-7) << "input " << what;
  }
}

TEST_F(Pi0ModelTest, StageTimesAreMeasuredAndFitInTheTotal) {
  const auto obs = RandomObservation(m_->config, 1);
  for (PrefixReuse reuse : {PrefixReuse::kPerAct, PrefixReuse::kNone}) {
    auto ep = m_->model->PrepareEpisode(ids_, mask_, CpuOptions(2, reuse), {});
    ASSERT_TRUE(ep.ok()) << ep.status();
    auto r = m_->model->Act(*ep, obs.Request());
    ASSERT_TRUE(r.ok()) << r.status();
    const ActTimings& t = r->timings;
    for (double stage : {t.preprocess, t.vision, t.prefix, t.denoise, t.postprocess}) EXPECT_GE(stage, 0.0);
    EXPECT_GT(t.vision, 0.0);
    EXPECT_GT(t.denoise, 0.0);
    if (reuse == PrefixReuse::kPerAct) {
      EXPECT_GT(t.prefix, 0.0);
    } else {
      EXPECT_EQ(t.prefix, 0.0);  // the joint pass is counted as denoising
    }
    EXPECT_LE(t.preprocess + t.vision + t.prefix + t.denoise + t.postprocess, t.total);
  }
}

TEST_F(Pi0ModelTest, ActsAllocateNothingAndLargeImagesKeepTheirOwnBuffer) {
  const auto small = RandomObservation(m_->config, 3);
  const std::vector<float> first = Run(small, CpuOptions());
  const size_t steady = m_->backend->MemoryStats().current_bytes;
  EXPECT_EQ(Run(small, CpuOptions()), first);
  EXPECT_EQ(m_->backend->MemoryStats().current_bytes, steady);  // nothing allocated by an Act

  // A camera image beyond the arena's upload buffer (1280x1024 RGB): one buffer for that slot,
  // allocated once and reused; the chunk is the same on every Act and the small image's chunk
  // is unchanged after it.
  auto large = small;
  const int w = 1500, h = 1100;
  large.images[0].resize(static_cast<size_t>(w) * h * 3);
  for (size_t i = 0; i < large.images[0].size(); ++i) large.images[0][i] = static_cast<uint8_t>((i * 7) % 251);
  large.cameras[0].width = w;
  large.cameras[0].height = h;
  const std::vector<float> big = Run(large, CpuOptions());
  ASSERT_FALSE(big.empty());
  const size_t with_large = m_->backend->MemoryStats().current_bytes;
  EXPECT_GE(with_large, steady + static_cast<size_t>(w) * h * 3);
  EXPECT_EQ(Run(large, CpuOptions()), big);
  EXPECT_EQ(m_->backend->MemoryStats().current_bytes, with_large);
  EXPECT_NE(big, first);
  EXPECT_EQ(Run(small, CpuOptions()), first);
}

TEST_F(Pi0ModelTest, FixedNoiseGivesTheIdenticalChunk) {
  const auto obs = RandomObservation(m_->config, 2);
  const std::vector<float> a = Run(obs, CpuOptions());
  const std::vector<float> b = Run(obs, CpuOptions());
  EXPECT_EQ(a, b);
}

TEST_F(Pi0ModelTest, NumStepsChangesTheResult) {
  const auto obs = RandomObservation(m_->config, 3);
  EXPECT_GT(RelL2(Run(obs, CpuOptions(1)), Run(obs, CpuOptions(10))), 1e-4);
}

TEST_F(Pi0ModelTest, PrefixReuseNoneEqualsPerAct) {
  const auto obs = RandomObservation(m_->config, 4);
  for (const ExactShortcuts& sc : {ExactShortcuts{}, kNoShortcuts}) {
    const auto per_act = Run(obs, CpuOptions(3, PrefixReuse::kPerAct), sc);
    const auto none = Run(obs, CpuOptions(3, PrefixReuse::kNone), sc);
    EXPECT_LT(RelL2(none, per_act), kTol);
  }
}

TEST_F(Pi0ModelTest, EachExactShortcutEqualsThePlainComputation) {
  auto obs = RandomObservation(m_->config, 5);
  obs.cameras[1] = CameraInput{};  // an absent camera, so compaction has something to drop
  const auto plain = Run(obs, CpuOptions(), kNoShortcuts);
  const auto all = Run(obs, CpuOptions());
  EXPECT_LT(RelL2(all, plain), kTol);
  for (int which = 0; which < 4; ++which) {
    ExactShortcuts one = kNoShortcuts;
    if (which == 0) one.compact_prefix = true;
    if (which == 1) one.kv_only_last_prefix_layer = true;
    if (which == 2) one.cache_state_kv = true;
    if (which == 3) one.precompute_time_proj = true;
    EXPECT_LT(RelL2(Run(obs, CpuOptions(), one), plain), kTol) << "shortcut " << which;
  }
}

TEST_F(Pi0ModelTest, ShortcutsExecuteFewerFlops) {
  const auto obs = RandomObservation(m_->config, 6);
  auto plain_ep = m_->model->PrepareEpisode(ids_, mask_, CpuOptions(), kNoShortcuts).value();
  auto fast_ep = m_->model->PrepareEpisode(ids_, mask_, CpuOptions()).value();
  const double plain = m_->model->Act(plain_ep, obs.Request())->flops.total();
  const double fast = m_->model->Act(fast_ep, obs.Request())->flops.total();
  EXPECT_LT(fast, plain);
}

TEST_F(Pi0ModelTest, MaskedCameraEqualsAbsentCamera) {
  auto masked = RandomObservation(m_->config, 7);
  masked.cameras[1].valid = false;
  auto absent = masked;
  absent.cameras[1] = CameraInput{};
  for (const ExactShortcuts& sc : {ExactShortcuts{}, kNoShortcuts}) {
    EXPECT_LT(RelL2(Run(masked, CpuOptions(), sc), Run(absent, CpuOptions(), sc)), kTol);
  }
}

TEST_F(Pi0ModelTest, CompactionEqualsMaskedPadding) {
  // Padding in the text (9 of 16 slots valid) and a masked camera; compaction drops both.
  auto obs = RandomObservation(m_->config, 8);
  obs.cameras[0].valid = false;
  ExactShortcuts padded{};
  padded.compact_prefix = false;
  EXPECT_LT(RelL2(Run(obs, CpuOptions(), ExactShortcuts{}), Run(obs, CpuOptions(), padded)), kTol);
}

TEST_F(Pi0ModelTest, PrefixIsUnaffectedByTheSuffix) {
  auto obs = RandomObservation(m_->config, 9);
  auto ep = m_->model->PrepareEpisode(ids_, mask_, CpuOptions()).value();
  ASSERT_TRUE(m_->model->Act(ep, obs.Request()).ok());
  std::vector<std::vector<float>> kv;
  for (int l = 0; l < m_->config.llm.depth; ++l) {
    for (int which = 0; which < 2; ++which) kv.push_back(TensorValues(m_->model->DebugPrefixKv(l, which).value()));
  }
  // Other state and noise, and the joint (NONE) pass in which suffix tokens share every attention.
  obs.state[1] += 1.0f;
  obs.noise[0] -= 2.0f;
  auto joint = m_->model->PrepareEpisode(ids_, mask_, CpuOptions(4, PrefixReuse::kNone)).value();
  ASSERT_TRUE(m_->model->Act(joint, obs.Request()).ok());
  size_t i = 0;
  for (int l = 0; l < m_->config.llm.depth; ++l) {
    for (int which = 0; which < 2; ++which, ++i) {
      EXPECT_EQ(TensorValues(m_->model->DebugPrefixKv(l, which).value()), kv[i]) << "layer " << l;
    }
  }
}

TEST_F(Pi0ModelTest, FusedProjectionsHoldTheSeparateWeights) {
  // qkv_w rows are q | k | v and gate_up_w rows are gate | up: so x·W_fusedᵀ is
  // [x·W_qᵀ | x·W_kᵀ | x·W_vᵀ] column for column (layout only, spec 2.7).
  const GemmaConfig& g = m_->config.llm;
  const GemmaLayerWeights& l = m_->model->weights().llm[1];
  const std::string p = std::string(kLlmPrefix) + "layers.1.";
  auto host_rows = [&](const std::string& name) {
    const Tensor& t = m_->weights.at(name);
    std::vector<float> v(t.numel());
    ConvertToFloat(t.dtype(), t.raw(), v.data(), v.size());
    return v;
  };
  auto device_rows = [&](const Tensor& t, int64_t r0, int64_t r1) { return TensorValues(t.Slice(r0, r1)); };
  EXPECT_EQ(device_rows(l.qkv_w, 0, g.q_dim()), host_rows(p + "self_attn.q_proj.weight"));
  EXPECT_EQ(device_rows(l.qkv_w, g.q_dim(), g.q_dim() + g.kv_dim()), host_rows(p + "self_attn.k_proj.weight"));
  EXPECT_EQ(device_rows(l.qkv_w, g.q_dim() + g.kv_dim(), g.qkv_dim()), host_rows(p + "self_attn.v_proj.weight"));
  EXPECT_EQ(device_rows(l.gate_up_w, 0, g.mlp_dim), host_rows(p + "mlp.gate_proj.weight"));
  EXPECT_EQ(device_rows(l.gate_up_w, g.mlp_dim, 2 * g.mlp_dim), host_rows(p + "mlp.up_proj.weight"));

  // And the fused GEMM equals the three separate ones on random input.
  Backend& b = *m_->backend;
  Rng rng(3);
  const int64_t rows = 5;
  Tensor x = b.Allocate(DType::kF32, {rows, g.width}).value();
  rng.FillNormal(x.data<float>(), x.numel(), 1.0f);
  Tensor fused = b.Allocate(DType::kF32, {rows, g.qkv_dim()}).value();
  ASSERT_TRUE(b.Gemm(x, l.qkv_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, fused).ok());
  int64_t col0 = 0;
  for (const char* name : {"q_proj", "k_proj", "v_proj"}) {
    const Tensor& w = m_->weights.at(p + "self_attn." + name + ".weight");
    Tensor wf = Tensor::Host(DType::kF32, w.shape()).value();
    ConvertToFloat(w.dtype(), w.raw(), wf.data<float>(), w.numel());
    Tensor part = b.Allocate(DType::kF32, {rows, w.dim(0)}).value();
    ASSERT_TRUE(b.Gemm(x, wf, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, part).ok());
    for (int64_t r = 0; r < rows; ++r) {
      for (int64_t j = 0; j < w.dim(0); ++j) {
        ASSERT_NEAR(part.data<float>()[r * w.dim(0) + j], fused.data<float>()[r * g.qkv_dim() + col0 + j], 1e-4);
      }
    }
    col0 += w.dim(0);
  }
}

TEST_F(Pi0ModelTest, InstructionCacheRunsBothReuseModesAlike) {
  const auto obs = RandomObservation(m_->config, 10);
  InferenceOptions per_act = CpuOptions(3);
  per_act.instruction_cache = InstructionCache::kOn;
  InferenceOptions none = per_act;
  none.prefix_reuse = PrefixReuse::kNone;
  const auto a = Run(obs, per_act);
  EXPECT_LT(RelL2(Run(obs, none), a), kTol);
  EXPECT_LT(RelL2(Run(obs, per_act, kNoShortcuts), a), kTol);
  // It is an approximation of exact pi0: the chunk differs from instruction_cache off.
  EXPECT_GT(RelL2(Run(obs, CpuOptions(3)), a), 1e-6);
}

// An episode's caches (instruction K/V, text embeddings, time projections) are copied into the
// arena only when the arena may no longer hold them: a robot's consecutive Acts skip the copies,
// and every result equals the one computed with the copies.
TEST_F(Pi0ModelTest, EpisodeCachesAreCopiedOnlyWhenTheArenaMayHaveLostThem) {
  std::vector<int32_t> other_ids;
  std::vector<uint8_t> other_mask;
  RandomPrompt(m_->config, 7, 23, other_ids, other_mask);
  const auto obs = RandomObservation(m_->config, 12);
  auto one_camera = obs;
  one_camera.cameras[1] = CameraInput{};  // fewer image rows: the text rows move (without the cache)
  InferenceOptions cached = CpuOptions(3);
  cached.instruction_cache = InstructionCache::kOn;
  for (const InferenceOptions& options : {CpuOptions(3), cached}) {
    SCOPED_TRACE(options.instruction_cache == InstructionCache::kOn ? "instruction cache" : "pi0");
    auto a = m_->model->PrepareEpisode(ids_, mask_, options);
    auto b = m_->model->PrepareEpisode(other_ids, other_mask, options);
    ASSERT_TRUE(a.ok() && b.ok());
    EXPECT_NE(a->serial, b->serial);
    int call = 0;
    auto act = [&](const Pi0Episode& ep, const testing_util::Observation& o, bool resident) {
      SCOPED_TRACE(::testing::Message() << "Act " << ++call);
      auto r = m_->model->Act(ep, o.Request());
      EXPECT_TRUE(r.ok()) << r.status();
      if (!r.ok()) return std::vector<float>{};
      EXPECT_EQ(r->episode_caches_resident, resident);
      return r->actions;
    };
    const std::vector<float> first = act(*a, obs, false);
    ASSERT_FALSE(first.empty());
    EXPECT_EQ(act(*a, obs, true), first);
    const std::vector<float> other = act(*b, obs, false);
    EXPECT_NE(other, first);
    EXPECT_EQ(act(*a, obs, false), first);
    EXPECT_EQ(act(*a, obs, true), first);
    // A rejected request writes nothing: the caches stay.
    auto bad = obs;
    bad.state.pop_back();
    EXPECT_FALSE(m_->model->Act(*a, bad.Request()).ok());
    EXPECT_EQ(act(*a, obs, true), first);
    // Preparing an episode with the instruction cache runs it in the arena.
    const bool cache = options.instruction_cache == InstructionCache::kOn;
    ASSERT_TRUE(m_->model->PrepareEpisode(other_ids, other_mask, options).ok());
    EXPECT_EQ(act(*a, obs, !cache), first);
    // Another camera layout (compaction drops the absent camera's tokens) changes the positions,
    // kv_len and key_valid, and without the instruction cache moves the text rows too.
    const std::vector<float> fewer = act(*a, one_camera, false);
    EXPECT_NE(fewer, first);
    EXPECT_EQ(act(*a, obs, false), first);
    const std::vector<float> other_fewer = act(*b, one_camera, false);
    EXPECT_EQ(act(*b, one_camera, true), other_fewer);
    EXPECT_EQ(act(*a, one_camera, false), fewer);
  }
  // Without compaction a masked camera keeps its rows but changes key_valid: its Act copies the
  // layout again, and the chunks equal those of Acts that copied everything.
  ExactShortcuts padded;
  padded.compact_prefix = false;
  auto ep = m_->model->PrepareEpisode(ids_, mask_, CpuOptions(3), padded);
  ASSERT_TRUE(ep.ok()) << ep.status();
  auto masked = obs;
  masked.cameras[1].valid = false;
  std::vector<float> chunk[2];
  for (int round = 0; round < 2; ++round) {
    for (int which = 0; which < 2; ++which) {
      auto r = m_->model->Act(*ep, (which == 0 ? obs : masked).Request());
      ASSERT_TRUE(r.ok()) << r.status();
      EXPECT_FALSE(r->episode_caches_resident) << "round " << round << ", camera layout " << which;
      if (round == 0) chunk[which] = r->actions;
      if (round == 1) {
        EXPECT_EQ(r->actions, chunk[which]) << "camera layout " << which;
      }
    }
  }
  EXPECT_NE(chunk[0], chunk[1]);
  auto again = m_->model->Act(*ep, masked.Request());
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(again->episode_caches_resident);
  EXPECT_EQ(again->actions, chunk[1]);
}

TEST_F(Pi0ModelTest, BadRequestsAreRejectedWithClearErrors) {
  auto obs = RandomObservation(m_->config, 12);
  auto ep = m_->model->PrepareEpisode(ids_, mask_, CpuOptions()).value();
  auto short_state = obs;
  short_state.state.pop_back();
  EXPECT_EQ(m_->model->Act(ep, short_state.Request()).status().code(), absl::StatusCode::kInvalidArgument);
  auto short_noise = obs;
  short_noise.noise.pop_back();
  EXPECT_EQ(m_->model->Act(ep, short_noise.Request()).status().code(), absl::StatusCode::kInvalidArgument);
  auto no_slot = obs;
  no_slot.cameras.pop_back();
  EXPECT_EQ(m_->model->Act(ep, no_slot.Request()).status().code(), absl::StatusCode::kInvalidArgument);
  auto empty_image = obs;
  empty_image.cameras[0].width = 0;
  EXPECT_EQ(m_->model->Act(ep, empty_image.Request()).status().code(), absl::StatusCode::kInvalidArgument);
  std::vector<int32_t> bad_ids = ids_;
  bad_ids[1] = static_cast<int32_t>(m_->config.vocab_size);
  EXPECT_EQ(m_->model->PrepareEpisode(bad_ids, mask_, CpuOptions()).status().code(),
            absl::StatusCode::kInvalidArgument);
  InferenceOptions bad_steps = CpuOptions();
  bad_steps.num_steps = 0;
  EXPECT_EQ(m_->model->PrepareEpisode(ids_, mask_, bad_steps).status().code(), absl::StatusCode::kInvalidArgument);
}

// The real pi0 widths (SigLIP So400m at 224, Gemma-2B, Gemma-300M, 32 × 50) with one layer per
// stack, so the real shapes run within CI time on the CPU.
TEST(Pi0ModelFullWidthTest, OneActAtRealShapes) {
  Pi0Config c = Pi0ConfigFromPreset("pi0").value();
  c.vision.depth = 1;
  c.llm.depth = 1;
  c.expert.depth = 1;
  c.vocab_size = 1024;
  auto m = MakeTestModel(c, 21);
  ASSERT_NE(m, nullptr);
  std::vector<int32_t> ids;
  std::vector<uint8_t> mask;
  RandomPrompt(c, 12, 4, ids, mask);
  auto obs = RandomObservation(c, 22);
  obs.cameras[1] = CameraInput{};
  obs.cameras[2] = CameraInput{};
  auto ep = m->model->PrepareEpisode(ids, mask, CpuOptions(2)).value();
  auto r = m->model->Act(ep, obs.Request());
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->actions.size(), 50u * 32u);
  for (float v : r->actions) ASSERT_TRUE(std::isfinite(v));
  EXPECT_EQ(r->work.prefix_tokens, 256 + 12);
  EXPECT_EQ(r->work.num_images, 1);
}

}  // namespace
}  // namespace blurr
