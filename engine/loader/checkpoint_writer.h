// Writing a pi0 checkpoint directory that LoadCheckpoint reads back (checkpoint.h):
//
//   model.safetensors                  (or model-0000i-of-0000n.safetensors + model.safetensors.index.json
//                                       when the tensor data exceeds shard_bytes)
//   config.json                        {"blurr": <every Pi0Config field>, "blurr_checkpoint": {...}}
//   tokenizer.model                    the bytes given (not written when none are given)
//   assets/<asset_id>/norm_stats.json  when there are norm stats
//
// Layouts: kOpenpi writes canonical keys with the embedding as `paligemma_with_expert.paligemma.
// lm_head.weight` (no embed_tokens); kLerobot writes the old `model.` keys with the embedding as
// `model.paligemma_with_expert.paligemma.language_model.lm_head.weight` plus the zero expert lm_head
// `model.paligemma_with_expert.gemma_expert.lm_head.weight` [vocab, expert width], as the original
// lerobot/pi0 converter did.
//
// Synthetic checkpoints are streamed: tensors are generated, converted and written through a
// buffer of a few MiB, so writing the full 3.5B-parameter pi0 needs no more memory than that.
// Stale model files of an earlier write into the same directory are removed.
#pragma once

#include <cstdint>
#include <optional>
#include <string>

#include "absl/status/status.h"
#include "engine/core/dtype.h"
#include "engine/loader/checkpoint.h"
#include "engine/loader/norm_stats.h"
#include "engine/model/pi0_config.h"
#include "engine/model/weight_table.h"

namespace blurr {

// transformers' default max_shard_size ("5GB").
inline constexpr uint64_t kDefaultShardBytes = 5'000'000'000;

enum class ExpertLmHead {
  kLayoutDefault,  // zeros in the lerobot layout, absent in the openpi layout
  kZeros,          // always written (zeros)
  kNone,           // never written
};

enum class SyntheticNormStats {
  kFromSeed,  // WriteSyntheticCheckpoint writes MakeSyntheticNormStats(seed, ...) unless norm_stats is set
  kNone,      // only explicit norm_stats are written
};

struct CheckpointWriteOptions {
  CheckpointLayout layout = CheckpointLayout::kOpenpi;
  DType dtype = DType::kF32;  // on-disk dtype of every tensor: F32, BF16 or F16
  // Bytes of a SentencePiece model, written as tokenizer.model; empty writes none.
  std::string tokenizer_model;
  // Written to assets/<norm_stats_asset_id>/norm_stats.json.
  std::optional<NormStats> norm_stats;
  std::string norm_stats_asset_id = "synthetic";
  SyntheticNormStats synthetic_norm_stats = SyntheticNormStats::kFromSeed;
  // Dims of synthetic norm stats (clamped to the model's action dim): a robot with an 8-value
  // state (7 joints + gripper) and 7-value actions, for pi0-tiny and pi0 alike.
  int synthetic_state_dim = 8;
  int synthetic_action_dim = 7;
  // Tensor data per shard: when the total exceeds it the checkpoint is sharded, greedily in table
  // order (a tensor larger than this gets a shard of its own). Small values force sharding.
  uint64_t shard_bytes = kDefaultShardBytes;
  ExpertLmHead expert_lm_head = ExpertLmHead::kLayoutDefault;
  // Recorded as the "preset" of the blurr block ("" = config.name).
  std::string preset;
};

// Synthetic weights MakeSyntheticWeights(config, seed) would give, converted to options.dtype
// (round to nearest even), streamed to disk.
absl::Status WriteSyntheticCheckpoint(const std::string& dir, const Pi0Config& config, uint64_t seed,
                                      const CheckpointWriteOptions& options);

// `weights` must hold exactly the tensors of Pi0WeightTable(config) (host, F32/BF16/F16, right
// shapes), and may hold kExpertLmHeadName, which is then written instead of zeros.
absl::Status WriteCheckpoint(const std::string& dir, const Pi0Config& config, const HostWeights& weights,
                             const CheckpointWriteOptions& options);

}  // namespace blurr
