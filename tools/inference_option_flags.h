// The inference-option flags of blurr-act, blurr-bench and blurr-dump (--steps, --prefix_reuse,
// --attention, --precision, --graphs, --instruction_cache), applied over a preset in one place.
// Each tool still defines its own ABSL_FLAGs — their defaults and help differ (blurr-dump's
// --precision and --steps are not overrides but always apply), and --help lists only the flags of
// the tool's own file — and copies their values here:
//
//   InferenceOptionFlags flags;
//   flags.steps = absl::GetFlag(FLAGS_steps);
//   flags.attention = absl::GetFlag(FLAGS_attention);
//   BLURR_RETURN_IF_ERROR(ApplyInferenceOptionFlags(flags, options));
#pragma once

#include <string>

#include "absl/status/status.h"
#include "engine/model/inference_options.h"

namespace blurr {

// An empty value (0 for steps) keeps the preset's; the others are parsed as ParsePrecision & co.
struct InferenceOptionFlags {
  int steps = 0;
  std::string prefix_reuse;
  std::string attention;
  std::string precision;
  std::string graphs;
  std::string instruction_cache;

  // Whether any flag overrides the preset.
  bool AnySet() const;
};

// Overrides `options` with every set flag, then validates them. A bad value is InvalidArgument
// naming it; `options` may then be partly overridden.
absl::Status ApplyInferenceOptionFlags(const InferenceOptionFlags& flags, InferenceOptions& options);

}  // namespace blurr
