// Analytic FLOP count of one Act, from the shapes actually executed (pi0-spec.md section 6).
// Only GEMM-like work counts (linear layers, q·kᵀ, P·v); norms, RoPE, softmax, activations and
// residual adds are under 1% and ignored. FLOP = 2 · multiply-add.
#pragma once

#include "engine/model/inference_options.h"
#include "engine/model/pi0_config.h"

namespace blurr {

// What one Act executed.
struct ActWork {
  int num_images = 1;           // SigLIP passes
  int prefix_tokens = 0;        // P: rows of the prefix K/V (images + text, padding included if not compacted)
  int prefix_query_tokens = 0;  // prefix rows that run as queries (P, or the image rows with the instruction cache)
  int num_steps = 10;
  PrefixReuse prefix_reuse = PrefixReuse::kPerAct;
  ExactShortcuts shortcuts;
};

struct FlopCount {
  double vision = 0;   // SigLIP + projector
  double prefix = 0;   // Gemma-2B over the prefix (every step's worth under PrefixReuse::kNone)
  double expert = 0;   // action expert over the suffix, all steps (and the state pass)
  double heads = 0;    // state_proj, action_in_proj, action_time_mlp_*, action_out_proj, all steps
  double total() const { return vision + prefix + expert + heads; }
};

FlopCount CountActFlops(const Pi0Config& config, const ActWork& work);

// FLOPs of computing one episode's instruction K/V with InstructionCache::kOn (n text tokens).
double CountInstructionCacheFlops(const Pi0Config& config, int text_tokens, const ExactShortcuts& shortcuts);

}  // namespace blurr
