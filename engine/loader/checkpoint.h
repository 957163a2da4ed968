// Loading a pi0 checkpoint directory into canonical host weights.
//
//   BLURR_ASSIGN_OR_RETURN(Checkpoint ckpt, LoadCheckpoint("/models/pi0", {}));
//   ckpt.weights.at(kEmbeddingName)   // a host Tensor viewing the mmapped file
//
// A checkpoint directory holds:
//   model.safetensors, or model.safetensors.index.json + its shards   (required)
//   config.json          our {"blurr": {...}} block (pi0_config_json.h), or a LeRobot / openpi
//                        config, or absent
//   tokenizer.model      SentencePiece model (optional)
//   norm_stats.json or assets/<asset_id>/norm_stats.json              (optional, norm_stats.h)
//
// Tensor layouts (pi0-spec.md section 4), detected from the keys:
//   kOpenpi   openpi PyTorch / `lerobot/pi0_base`: `paligemma_with_expert.paligemma.model.
//             language_model.layers...`, no prefix. Canonical names are these keys. A LeRobot
//             in-memory state dict of this layout (`model.` prefix) is accepted too.
//   kLerobot  the original `lerobot/pi0` (Feb 2025): `model.paligemma_with_expert.paligemma.
//             language_model.model.layers...`, everything under `model.`.
// The tied token embedding may be stored as the lm_head or as embed_tokens, in either layout; when
// both are present (same shape and dtype) the lm_head is used and embed_tokens is ignored. The
// action expert's lm_head (never used by pi0) is ignored, and so are the normalization buffers old
// LeRobot policies saved beside the model (`normalize_inputs.*`, `normalize_targets.*`,
// `unnormalize_outputs.*`; a warning is logged when they hold real statistics and there is no
// norm_stats.json). Every other tensor in the files must be one the model reads.
//
// Geometry: from the "blurr" block of config.json when present; otherwise the `pi0` preset (or
// options.preset), with action_horizon / max_token_len taken from a LeRobot ("chunk_size",
// "tokenizer_max_length") or openpi ("action_horizon", "max_token_len") config.json when present.
// vocab_size is always the embedding's row count (a "blurr" block that says otherwise is an error).
// Every tensor is checked against
// Pi0WeightTable(config): name, shape and dtype (F32, BF16 or F16; dtypes may be mixed).
#pragma once

#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/core/tensor.h"
#include "engine/loader/norm_stats.h"
#include "engine/model/pi0_config.h"
#include "engine/model/weight_table.h"

namespace blurr {

enum class CheckpointLayout {
  kOpenpi,   // openpi PyTorch / lerobot/pi0_base
  kLerobot,  // original lerobot/pi0
};

// "openpi", "lerobot".
absl::string_view CheckpointLayoutName(CheckpointLayout layout);
absl::StatusOr<CheckpointLayout> ParseCheckpointLayout(absl::string_view name);

// The name a canonical tensor has on disk in `layout` (the embedding: its lm_head name).
std::string CheckpointTensorName(absl::string_view canonical, CheckpointLayout layout);
// The canonical name of an on-disk key of `layout` (identity for keys it does not know).
std::string CanonicalTensorName(absl::string_view on_disk, CheckpointLayout layout);

// Canonical names with a special role.
inline constexpr char kEmbedTokensName[] = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
inline constexpr char kExpertLmHeadName[] = "paligemma_with_expert.gemma_expert.lm_head.weight";

struct CheckpointLoadOptions {
  // A preset that fixes the geometry instead of config.json ("" = decide from config.json).
  std::string preset;
  // Which assets/<norm_stats_asset_id>/norm_stats.json to use; required when there are several
  // and no <dir>/norm_stats.json. "" = the only one, if any.
  std::string norm_stats_asset_id;
};

struct Checkpoint {
  std::string dir;
  Pi0Config config;
  // Canonical name -> host tensor in its on-disk dtype, viewing the mapped files.
  HostWeights weights;
  CheckpointLayout layout = CheckpointLayout::kOpenpi;
  // "f32", "bf16", "f16", or e.g. "mixed bf16+f32".
  std::string dtype;
  // `<dir>/tokenizer.model` when that file exists.
  std::optional<std::string> tokenizer_model_path;
  std::optional<NormStats> norm_stats;
  std::string norm_stats_path;  // "" when no stats
  // On-disk names present but deliberately unused (expert lm_head, duplicate embedding, LeRobot
  // normalization buffers), sorted.
  std::vector<std::string> ignored_tensors;
  // Identifies the weights: "pi0-tiny (openpi layout, bf16, 1.2M params, fingerprint 0123...)".
  // The fingerprint hashes the config, every tensor's name, dtype and shape and a sample of its
  // bytes (first, middle and last 4 KiB); it does not depend on the layout or on sharding.
  std::string identity;
  std::string fingerprint;  // the 16 hex digits alone
};

absl::StatusOr<Checkpoint> LoadCheckpoint(const std::string& dir, const CheckpointLoadOptions& options);

}  // namespace blurr
