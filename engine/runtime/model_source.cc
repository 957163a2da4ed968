#include "engine/runtime/model_source.h"

#include <algorithm>

#include "absl/strings/str_cat.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"
#include "engine/loader/checkpoint_writer.h"
#include "engine/loader/synthetic.h"

namespace blurr {

absl::StatusOr<std::shared_ptr<const ModelSource>> ModelSource::Load(const ModelSourceOptions& options) {
  const bool from_dir = !options.checkpoint_dir.empty();
  const bool synthetic = !options.synthetic_preset.empty();
  if (from_dir == synthetic) {
    return absl::InvalidArgumentError("give exactly one of a checkpoint directory or a synthetic preset");
  }
  std::shared_ptr<ModelSource> s(new ModelSource());
  if (from_dir) {
    BLURR_ASSIGN_OR_RETURN(Checkpoint ckpt, LoadCheckpoint(options.checkpoint_dir, options.load));
    s->checkpoint_ = std::move(ckpt);
    s->config_ = s->checkpoint_->config;
    s->identity_ = s->checkpoint_->identity;
    s->norm_stats_ = s->checkpoint_->norm_stats;
    if (s->checkpoint_->tokenizer_model_path.has_value()) {
      BLURR_ASSIGN_OR_RETURN(s->tokenizer_, Tokenizer::FromFile(*s->checkpoint_->tokenizer_model_path));
    } else {
      BLURR_LOG(WARNING) << "no tokenizer.model in " << options.checkpoint_dir << ": using the bundled tokenizer";
      BLURR_ASSIGN_OR_RETURN(s->tokenizer_, Tokenizer::FromBundledModel());
    }
  } else {
    BLURR_ASSIGN_OR_RETURN(s->config_, Pi0ConfigFromPreset(options.synthetic_preset));
    BLURR_ASSIGN_OR_RETURN(s->tokenizer_, Tokenizer::FromBundledModel());
    s->config_.vocab_size = s->tokenizer_->vocab_size();
    BLURR_ASSIGN_OR_RETURN(s->synthetic_weights_, MakeSyntheticWeights(s->config_, options.synthetic_seed));
    // The same stats WriteSyntheticCheckpoint writes for this seed (robot dims 8 and 7).
    const CheckpointWriteOptions defaults;
    s->norm_stats_ = MakeSyntheticNormStats(options.synthetic_seed,
                                            std::min(defaults.synthetic_state_dim, s->config_.action_dim),
                                            std::min(defaults.synthetic_action_dim, s->config_.action_dim));
    s->identity_ = absl::StrCat(s->config_.name, " (synthetic, seed ", options.synthetic_seed, ")");
  }
  if (s->tokenizer_->vocab_size() > s->config_.vocab_size) {
    return absl::FailedPreconditionError(absl::StrCat("the tokenizer has ", s->tokenizer_->vocab_size(),
                                                      " pieces but the embedding only ", s->config_.vocab_size,
                                                      " rows: the checkpoint and tokenizer.model do not match"));
  }
  s->robot_state_dim_ = s->norm_stats_ ? static_cast<int>(s->norm_stats_->state.mean.size()) : s->config_.action_dim;
  s->robot_action_dim_ =
      s->norm_stats_ ? static_cast<int>(s->norm_stats_->actions.mean.size()) : s->config_.action_dim;
  if (s->robot_state_dim_ > s->config_.action_dim || s->robot_action_dim_ > s->config_.action_dim) {
    return absl::FailedPreconditionError(absl::StrCat("norm stats have ", s->robot_state_dim_, " state and ",
                                                      s->robot_action_dim_, " action dims, more than the model's ",
                                                      s->config_.action_dim));
  }
  return std::shared_ptr<const ModelSource>(std::move(s));
}

}  // namespace blurr
