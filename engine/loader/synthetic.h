// Deterministic synthetic pi0 weights from a seed, for demos, tests and benchmarks.
//
// Element i of tensor `name` depends only on (seed, name, i): each tensor is cut into chunks of
// kSyntheticChunkElems elements and chunk c is drawn from its own Rng stream
// DeriveSeed(DeriveSeed(seed, name), c). So tensors are independent of the order they are made in,
// any range of a tensor can be generated alone (the checkpoint writer streams a 3.5B-parameter
// model through a small buffer) and chunks can be generated in parallel with identical results.
//
// Every value is mean + stddev * N(0, 1), with (mean, stddev) by role, chosen so that activations
// stay O(1) through every layer of the full pi0 (tokens enter at unit RMS, each residual branch
// adds a small fraction of it, attention logits are O(1)):
//   linear weights [out, in] (q/k/v, gate/up, fc1, projector, pi0 heads)  N(0, 1/sqrt(in))
//   residual-branch outputs (Gemma o_proj, down_proj; SigLIP out_proj, fc2)
//                                                         N(0, 0.5/sqrt(in * depth))
//   patch embedding [D, 3, p, p]                          N(0, 1/sqrt(3 p^2))
//   Gemma RMSNorm weights (stored as the offset w of 1+w)  N(0, 0.1)
//   SigLIP LayerNorm weights                              1 + N(0, 0.05)
//   biases (linear and LayerNorm)                         N(0, 0.02)
//   token embedding [vocab, C] (scaled by sqrt(C) later)  N(0, 1/sqrt(C))
//   vision position embedding                             N(0, 0.02)
#pragma once

#include <cstddef>
#include <cstdint>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/core/tensor.h"
#include "engine/model/pi0_config.h"
#include "engine/model/weight_table.h"

namespace blurr {

inline constexpr int64_t kSyntheticChunkElems = 1 << 16;

// The distribution of one tensor: value = mean + stddev * N(0, 1).
struct SyntheticInit {
  float mean = 0.0f;
  float stddev = 0.0f;
};

// The distribution for a tensor of Pi0WeightTable(config); InvalidArgument for a name the table
// does not know.
absl::StatusOr<SyntheticInit> SyntheticInitFor(const Pi0Config& config, const WeightSpec& spec);

// Writes elements [begin, begin + count) of tensor `name` (F32) to `out`.
void FillSyntheticValues(uint64_t seed, absl::string_view name, SyntheticInit init, int64_t begin, int64_t count,
                         float* out);

// One F32 tensor of the table by canonical name; NotFound for an unknown name.
absl::StatusOr<Tensor> MakeSyntheticTensor(const Pi0Config& config, uint64_t seed, absl::string_view name);

// Every tensor of Pi0WeightTable(config), F32 (uses several threads for large models).
absl::StatusOr<HostWeights> MakeSyntheticWeights(const Pi0Config& config, uint64_t seed);

}  // namespace blurr
