#include "engine/model/flops.h"

namespace blurr {
namespace {

// Multiply-adds of one Gemma layer's linear layers per token (q, k, v, o, gate, up, down).
double GemmaLinearMacs(const GemmaConfig& g) {
  const double c = g.width;
  return c * g.qkv_dim() + static_cast<double>(g.q_dim()) * c + 3.0 * c * g.mlp_dim;
}

// Multiply-adds of q·kᵀ and P·v for `queries` rows over `keys` keys.
double AttentionMacs(const GemmaConfig& g, double queries, double keys) {
  return 2.0 * g.q_dim() * queries * keys;
}

// One Gemma stack pass: `queries` tokens (the rows that need outputs) over `keys` keys; with
// `kv_only_last`, the last layer computes only the K/V projection of its tokens.
double GemmaStackMacs(const GemmaConfig& g, double queries, double keys, bool kv_only_last) {
  double macs = 0;
  for (int layer = 0; layer < g.depth; ++layer) {
    if (kv_only_last && layer == g.depth - 1) {
      macs += queries * g.width * 2.0 * g.kv_dim();
    } else {
      macs += queries * GemmaLinearMacs(g) + AttentionMacs(g, queries, keys);
    }
  }
  return macs;
}

}  // namespace

FlopCount CountActFlops(const Pi0Config& config, const ActWork& work) {
  const VisionConfig& v = config.vision;
  const GemmaConfig& llm = config.llm;
  const GemmaConfig& ex = config.expert;
  const double t = v.num_tokens();
  const double d = v.width;
  const double h = config.action_horizon;
  const double a = config.action_dim;
  const double e = ex.width;
  const double p = work.prefix_tokens;
  const double pq = work.prefix_query_tokens;
  const double s = config.suffix_len();
  const double steps = work.num_steps;

  FlopCount f;
  const double vision_layer = 4.0 * t * d * d + 2.0 * t * t * d + 2.0 * t * d * v.mlp_dim;
  const double vision_image = t * v.patch_dim() * d + v.depth * vision_layer + t * d * llm.width;
  f.vision = 2.0 * work.num_images * vision_image;

  const bool kv_only = work.shortcuts.kv_only_last_prefix_layer;
  const double prefix_pass = GemmaStackMacs(llm, pq, p, kv_only);
  double expert_macs = 0;
  if (work.prefix_reuse == PrefixReuse::kNone) {
    // Joint pass at every step: the prefix and all S suffix tokens (the state token included).
    f.prefix = 2.0 * steps * prefix_pass;
    expert_macs = steps * GemmaStackMacs(ex, s, p + s, false);
  } else {
    f.prefix = 2.0 * prefix_pass;
    if (work.shortcuts.cache_state_kv) {
      // The state token once (its last layer only K/V), then H action queries per step.
      expert_macs = GemmaStackMacs(ex, 1, p + 1, true) + steps * GemmaStackMacs(ex, h, p + s, false);
    } else {
      expert_macs = steps * GemmaStackMacs(ex, s, p + s, false);
    }
  }
  f.expert = 2.0 * expert_macs;

  // Heads per step: action_in, the action half of action_time_mlp_in (+ the time half unless
  // precomputed), action_time_mlp_out, action_out; state_proj per step, or once with the cache.
  const double time_half = work.shortcuts.precompute_time_proj ? 0.0 : h * e * e;
  const double per_step = h * a * e + h * e * e + time_half + h * e * e + h * e * a;
  const bool state_once = work.prefix_reuse == PrefixReuse::kPerAct && work.shortcuts.cache_state_kv;
  const double state = a * e * (state_once ? 1.0 : steps);
  f.heads = 2.0 * (steps * per_step + state);
  return f;
}

double CountInstructionCacheFlops(const Pi0Config& config, int text_tokens, const ExactShortcuts& shortcuts) {
  return 2.0 * GemmaStackMacs(config.llm, text_tokens, text_tokens, shortcuts.kv_only_last_prefix_layer);
}

}  // namespace blurr
