// ModelSource: what every engine of one model shares, whatever its device — the geometry, the host
// weights (a mapped checkpoint, or synthetic weights generated once), the tokenizer, the norm
// stats and the model's identity. Immutable once loaded, so engines on several devices (and their
// worker threads) read one copy: loading a model for N devices holds one set of host weights, not N.
//
//   BLURR_ASSIGN_OR_RETURN(std::shared_ptr<const ModelSource> source, ModelSource::Load(options));
//   for (const Device& d : devices) BLURR_ASSIGN_OR_RETURN(engines[i], Engine::Create(source, {d}));
//
// Tools that drive Pi0Model directly (no Engine) can take config(), weights(), tokenizer() and
// norm_stats() from here instead of repeating the checkpoint-or-synthetic setup.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "engine/loader/checkpoint.h"
#include "engine/loader/norm_stats.h"
#include "engine/model/pi0_config.h"
#include "engine/model/weight_table.h"
#include "engine/tokenizer/tokenizer.h"

namespace blurr {

struct ModelSourceOptions {
  // Exactly one source of weights: a checkpoint directory, or a synthetic preset + seed
  // (deterministic weights generated in memory, with the bundled tokenizer and synthetic norm stats).
  std::string checkpoint_dir;
  std::string synthetic_preset;
  uint64_t synthetic_seed = 0;
  CheckpointLoadOptions load;
};

class ModelSource {
 public:
  // Maps the checkpoint (or generates the synthetic weights) and builds the tokenizer. Checks that
  // tokenizer, embedding and norm stats agree.
  static absl::StatusOr<std::shared_ptr<const ModelSource>> Load(const ModelSourceOptions& options);

  ModelSource(const ModelSource&) = delete;
  ModelSource& operator=(const ModelSource&) = delete;

  const Pi0Config& config() const { return config_; }
  // "pi0-tiny (synthetic, seed 7)", or the checkpoint's identity (layout, dtype, fingerprint).
  const std::string& identity() const { return identity_; }
  // Canonical name -> host tensor (viewing the mapped files, or the synthetic allocation).
  const HostWeights& weights() const { return checkpoint_ ? checkpoint_->weights : synthetic_weights_; }
  const Tokenizer& tokenizer() const { return *tokenizer_; }
  const std::optional<NormStats>& norm_stats() const { return norm_stats_; }
  // Raw robot state / action values (the norm stats' dims; the model's action dim without them).
  int robot_state_dim() const { return robot_state_dim_; }
  int robot_action_dim() const { return robot_action_dim_; }

 private:
  ModelSource() = default;

  Pi0Config config_;
  std::string identity_;
  std::optional<Checkpoint> checkpoint_;  // keeps the mapped files alive
  HostWeights synthetic_weights_;
  std::unique_ptr<Tokenizer> tokenizer_;
  std::optional<NormStats> norm_stats_;
  int robot_state_dim_ = 0;
  int robot_action_dim_ = 0;
};

}  // namespace blurr
