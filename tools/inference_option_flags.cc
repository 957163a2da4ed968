#include "tools/inference_option_flags.h"

#include "engine/core/status.h"

namespace blurr {

bool InferenceOptionFlags::AnySet() const {
  return steps != 0 || !prefix_reuse.empty() || !attention.empty() || !precision.empty() || !graphs.empty() ||
         !instruction_cache.empty();
}

absl::Status ApplyInferenceOptionFlags(const InferenceOptionFlags& flags, InferenceOptions& options) {
  if (flags.steps != 0) options.num_steps = flags.steps;
  if (!flags.prefix_reuse.empty()) {
    BLURR_ASSIGN_OR_RETURN(options.prefix_reuse, ParsePrefixReuse(flags.prefix_reuse));
  }
  if (!flags.attention.empty()) {
    BLURR_ASSIGN_OR_RETURN(options.attention, ParseAttentionImpl(flags.attention));
  }
  if (!flags.precision.empty()) {
    BLURR_ASSIGN_OR_RETURN(options.precision, ParsePrecision(flags.precision));
  }
  if (!flags.graphs.empty()) {
    BLURR_ASSIGN_OR_RETURN(options.graphs, ParseCudaGraphs(flags.graphs));
  }
  if (!flags.instruction_cache.empty()) {
    BLURR_ASSIGN_OR_RETURN(options.instruction_cache, ParseInstructionCache(flags.instruction_cache));
  }
  return options.Validate();
}

}  // namespace blurr
