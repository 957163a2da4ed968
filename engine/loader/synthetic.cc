#include "engine/loader/synthetic.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <system_error>
#include <thread>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "engine/core/random.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

SyntheticInit Normal(double stddev) { return SyntheticInit{0.0f, static_cast<float>(stddev)}; }

int64_t FanIn(const WeightSpec& spec) {
  if (spec.shape.size() < 2 || spec.shape[0] == 0) return 1;
  return std::max<int64_t>(1, ShapeNumel(spec.shape) / spec.shape[0]);
}

SyntheticInit Linear(const WeightSpec& spec) { return Normal(1.0 / std::sqrt(static_cast<double>(FanIn(spec)))); }

// Output projection of a residual branch in a stack of `depth` blocks.
SyntheticInit ResidualOut(const WeightSpec& spec, int depth) {
  return Normal(0.5 / std::sqrt(static_cast<double>(FanIn(spec)) * std::max(depth, 1)));
}

uint64_t ChunkSeed(uint64_t tensor_seed, int64_t chunk) {
  char bytes[8];
  for (int i = 0; i < 8; ++i) bytes[i] = static_cast<char>(static_cast<uint64_t>(chunk) >> (8 * i));
  return DeriveSeed(tensor_seed, bytes, sizeof(bytes));
}

// Runs fn(0..n-1) on up to 16 threads (fewer if threads cannot be started).
template <typename Fn>
void ParallelFor(size_t n, const Fn& fn) {
  std::atomic<size_t> next{0};
  auto work = [&] {
    for (size_t i; (i = next.fetch_add(1)) < n;) fn(i);
  };
  const size_t threads = std::min<size_t>(std::clamp(std::thread::hardware_concurrency(), 1u, 16u), n);
  std::vector<std::thread> pool;
  for (size_t i = 1; i < threads; ++i) {
    try {
      pool.emplace_back(work);
    } catch (const std::system_error&) {
      break;  // run with the threads we have
    }
  }
  work();
  for (std::thread& t : pool) t.join();
}

void FillSerial(uint64_t seed, absl::string_view name, SyntheticInit init, int64_t begin, int64_t count, float* out) {
  if (count <= 0) return;
  const uint64_t tensor_seed = DeriveSeed(seed, name.data(), name.size());
  const int64_t end = begin + count;
  for (int64_t chunk = begin / kSyntheticChunkElems; chunk * kSyntheticChunkElems < end; ++chunk) {
    const int64_t chunk_begin = chunk * kSyntheticChunkElems;
    const int64_t lo = std::max(begin, chunk_begin);
    const int64_t hi = std::min(end, chunk_begin + kSyntheticChunkElems);
    Rng rng(ChunkSeed(tensor_seed, chunk));
    for (int64_t i = chunk_begin; i < lo; ++i) rng.Normal();  // skip to `begin`
    float* dst = out + (lo - begin);
    for (int64_t i = lo; i < hi; ++i) *dst++ = init.mean + init.stddev * rng.Normal();
  }
}

}  // namespace

absl::StatusOr<SyntheticInit> SyntheticInitFor(const Pi0Config& config, const WeightSpec& spec) {
  const absl::string_view n = spec.name;
  const bool matrix = spec.shape.size() >= 2;
  if (n == kEmbeddingName) return Normal(1.0 / std::sqrt(static_cast<double>(config.llm.width)));
  if (absl::StartsWith(n, kVisionPrefix)) {
    const absl::string_view rest = n.substr(std::strlen(kVisionPrefix));
    if (rest == "embeddings.position_embedding.weight") return Normal(0.02);
    if (absl::EndsWith(rest, ".bias")) return Normal(0.02);
    if (absl::EndsWith(rest, "layer_norm1.weight") || absl::EndsWith(rest, "layer_norm2.weight") ||
        rest == "post_layernorm.weight") {
      return SyntheticInit{1.0f, 0.05f};
    }
    if (absl::EndsWith(rest, "self_attn.out_proj.weight") || absl::EndsWith(rest, "mlp.fc2.weight")) {
      return ResidualOut(spec, config.vision.depth);
    }
    if (matrix) return Linear(spec);  // patch embedding (fan-in 3 p^2), q/k/v, fc1
  }
  for (const auto& [prefix, depth] : {std::pair<absl::string_view, int>{kLlmPrefix, config.llm.depth},
                                      {kExpertPrefix, config.expert.depth}}) {
    if (!absl::StartsWith(n, prefix)) continue;
    const absl::string_view rest = n.substr(prefix.size());
    if (absl::EndsWith(rest, "layernorm.weight") || rest == "norm.weight") return Normal(0.1);
    if (absl::EndsWith(rest, "o_proj.weight") || absl::EndsWith(rest, "down_proj.weight")) {
      return ResidualOut(spec, depth);
    }
    if (matrix) return Linear(spec);
  }
  if (absl::StartsWith(n, kProjectorPrefix) || !absl::StrContains(n, "paligemma_with_expert")) {
    // Projector and the pi0 heads (state_proj, action_in_proj, action_time_mlp_*, action_out_proj).
    if (absl::EndsWith(n, ".bias")) return Normal(0.02);
    if (matrix) return Linear(spec);
  }
  return absl::InvalidArgumentError(absl::StrCat("no synthetic initialisation for tensor '", n, "' ",
                                                 ShapeToString(spec.shape)));
}

void FillSyntheticValues(uint64_t seed, absl::string_view name, SyntheticInit init, int64_t begin, int64_t count,
                         float* out) {
  // Large ranges are split at chunk boundaries over threads; the values do not depend on the split.
  constexpr int64_t kPieceElems = 4 * kSyntheticChunkElems;
  if (count < 2 * kPieceElems) {
    FillSerial(seed, name, init, begin, count, out);
    return;
  }
  std::vector<std::pair<int64_t, int64_t>> pieces;  // [lo, hi)
  const int64_t end = begin + count;
  for (int64_t lo = begin; lo < end;) {
    const int64_t hi = std::min(end, (lo / kPieceElems + 1) * kPieceElems);
    pieces.emplace_back(lo, hi);
    lo = hi;
  }
  ParallelFor(pieces.size(), [&](size_t i) {
    const auto [lo, hi] = pieces[i];
    FillSerial(seed, name, init, lo, hi - lo, out + (lo - begin));
  });
}

absl::StatusOr<Tensor> MakeSyntheticTensor(const Pi0Config& config, uint64_t seed, absl::string_view name) {
  for (const WeightSpec& spec : Pi0WeightTable(config)) {
    if (spec.name != name) continue;
    BLURR_ASSIGN_OR_RETURN(SyntheticInit init, SyntheticInitFor(config, spec));
    BLURR_ASSIGN_OR_RETURN(Tensor t, Tensor::Host(DType::kF32, spec.shape));
    FillSyntheticValues(seed, spec.name, init, 0, t.numel(), t.data<float>());
    return t;
  }
  return absl::NotFoundError(absl::StrCat("tensor '", name, "' is not in the pi0 weight table"));
}

absl::StatusOr<HostWeights> MakeSyntheticWeights(const Pi0Config& config, uint64_t seed) {
  BLURR_RETURN_IF_ERROR(config.Validate());
  const std::vector<WeightSpec> table = Pi0WeightTable(config);
  struct Job {
    const WeightSpec* spec;
    SyntheticInit init;
    float* data;
    int64_t begin, count;
  };
  HostWeights weights;
  std::vector<Job> jobs;
  for (const WeightSpec& spec : table) {
    BLURR_ASSIGN_OR_RETURN(SyntheticInit init, SyntheticInitFor(config, spec));
    BLURR_ASSIGN_OR_RETURN(Tensor t, Tensor::Host(DType::kF32, spec.shape));
    // Jobs of 16 chunks, so threads share out large tensors too.
    constexpr int64_t kJobElems = 16 * kSyntheticChunkElems;
    for (int64_t b = 0; b < t.numel(); b += kJobElems) {
      jobs.push_back({&spec, init, t.data<float>() + b, b, std::min(kJobElems, t.numel() - b)});
    }
    weights.emplace(spec.name, std::move(t));
  }
  ParallelFor(jobs.size(), [&](size_t j) {
    const Job& job = jobs[j];
    FillSerial(seed, job.spec->name, job.init, job.begin, job.count, job.data);
  });
  return weights;
}

}  // namespace blurr
