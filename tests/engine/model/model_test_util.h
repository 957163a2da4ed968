// Shared helpers for the model tests: synthetic models on the CPU reference backend, random
// observations, and the relative-L2 comparison every numeric test uses.
#pragma once

#include <cmath>
#include <memory>
#include <vector>

#include <gtest/gtest.h>

#include "engine/backend/cpu/cpu_backend.h"
#include "engine/core/random.h"
#include "engine/loader/synthetic.h"
#include "engine/model/pi0_model.h"

namespace blurr::testing_util {

// The options the CPU reference runs: FP32, materialized attention, no graphs.
inline InferenceOptions CpuOptions(int steps = 4, PrefixReuse reuse = PrefixReuse::kPerAct) {
  InferenceOptions o;
  o.precision = Precision::kFp32;
  o.num_steps = steps;
  o.prefix_reuse = reuse;
  o.attention = AttentionImpl::kNaive;
  o.graphs = CudaGraphs::kOff;
  return o;
}

// Every exact shortcut off: the plain computation.
inline constexpr ExactShortcuts kNoShortcuts{false, false, false, false};

// ‖a − b‖ / ‖b‖; +inf if any value is NaN or the sizes differ.
inline double RelL2(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size() || a.empty()) return INFINITY;
  double num = 0, den = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    if (std::isnan(a[i]) || std::isnan(b[i])) return INFINITY;
    num += (double(a[i]) - b[i]) * (double(a[i]) - b[i]);
    den += double(b[i]) * b[i];
  }
  return std::sqrt(num / std::max(den, 1e-300));
}

inline std::vector<float> TensorValues(const Tensor& t) {
  return std::vector<float>(t.data<float>(), t.data<float>() + t.numel());
}

struct TestModel {
  Pi0Config config;
  HostWeights weights;
  std::unique_ptr<Backend> backend;
  std::unique_ptr<Pi0Model> model;
};

inline std::unique_ptr<TestModel> MakeTestModel(const Pi0Config& config, uint64_t seed) {
  auto m = std::make_unique<TestModel>();
  m->config = config;
  auto weights = MakeSyntheticWeights(config, seed);
  EXPECT_TRUE(weights.ok()) << weights.status();
  if (!weights.ok()) return nullptr;
  m->weights = *std::move(weights);
  m->backend = CreateCpuBackend().value();
  auto model = Pi0Model::Create(config, m->weights, m->backend.get());
  EXPECT_TRUE(model.ok()) << model.status();
  if (!model.ok()) return nullptr;
  m->model = *std::move(model);
  return m;
}

// A random observation with every camera present at its own (odd) size, a random state and noise.
struct Observation {
  std::vector<std::vector<uint8_t>> images;
  std::vector<CameraInput> cameras;
  std::vector<float> state, noise;

  // Camera pointers are taken from `images` here, so a copied Observation sees its own pixels.
  ActRequest Request() const {
    std::vector<CameraInput> cams = cameras;
    for (size_t i = 0; i < cams.size(); ++i) {
      if (cams[i].rgb != nullptr) cams[i].rgb = images[i].data();
    }
    return ActRequest{cams, state, noise};
  }
};

inline Observation RandomObservation(const Pi0Config& c, uint64_t seed) {
  Rng rng(seed);
  Observation o;
  o.images.resize(c.max_cameras());
  for (int i = 0; i < c.max_cameras(); ++i) {
    const int w = c.vision.image_size + 7 * i + 3;
    const int h = c.vision.image_size - 2 * i + 1;
    o.images[i].resize(static_cast<size_t>(w) * h * 3);
    for (uint8_t& px : o.images[i]) px = static_cast<uint8_t>(rng.NextU64() & 0xff);
    o.cameras.push_back(CameraInput{o.images[i].data(), w, h, true});
  }
  o.state.resize(c.action_dim);
  rng.FillNormal(o.state.data(), o.state.size(), 1.0f);
  o.noise.resize(static_cast<size_t>(c.action_horizon) * c.action_dim);
  rng.FillNormal(o.noise.data(), o.noise.size(), 1.0f);
  return o;
}

// A prompt of `valid` tokens (ids drawn from the vocabulary, BOS first) padded to max_token_len.
inline void RandomPrompt(const Pi0Config& c, int valid, uint64_t seed, std::vector<int32_t>& ids,
                         std::vector<uint8_t>& mask) {
  Rng rng(seed);
  ids.assign(c.max_token_len, 0);
  mask.assign(c.max_token_len, 0);
  for (int i = 0; i < valid; ++i) {
    ids[i] = i == 0 ? 2 : 4 + static_cast<int32_t>(rng.NextU64() % (c.vocab_size - 4));
    mask[i] = 1;
  }
}

}  // namespace blurr::testing_util
