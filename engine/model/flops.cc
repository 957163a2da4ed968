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
    if (work.shortcuts.cache_state_kv && steps >= 1) {
      // The state token in the first step only (its K/V then stays in the cache), the H action
      // queries in every step.
      expert_macs = GemmaStackMacs(ex, s, p + s, false) + (steps - 1) * GemmaStackMacs(ex, h, p + s, false);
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

WeightBytes CountActWeightBytes(const Pi0Config& config, const ActWork& work, double bytes_per_weight) {
  const VisionConfig& v = config.vision;
  const double d = v.width;
  const double siglip_layer = 4.0 * (d * d + d) + 2.0 * d * v.mlp_dim + v.mlp_dim + d + 4.0 * d;  // + LN
  const double siglip = v.patch_dim() * d + d + static_cast<double>(v.num_tokens()) * d + v.depth * siglip_layer +
                        2.0 * d + d * config.llm.width + config.llm.width;
  auto gemma_layers = [](const GemmaConfig& g, bool kv_only_last) {
    const double c = g.width;
    const double full = c * g.qkv_dim() + static_cast<double>(g.q_dim()) * c + 3.0 * c * g.mlp_dim + 2.0 * c;
    const double kv_only = c * 2.0 * g.kv_dim() + c;  // k | v rows and the attention norm
    return kv_only_last ? (g.depth - 1) * full + kv_only : g.depth * full;
  };
  const bool kv_only = work.shortcuts.kv_only_last_prefix_layer;
  const double steps = work.num_steps;
  const GemmaConfig& ex = config.expert;
  const double e = ex.width, a = config.action_dim;
  const double expert_pass = gemma_layers(ex, false) + e;  // + the final norm
  WeightBytes b;
  b.vision = work.num_images > 0 ? siglip : 0.0;
  const bool state_once = work.prefix_reuse == PrefixReuse::kPerAct && work.shortcuts.cache_state_kv;
  if (work.prefix_reuse == PrefixReuse::kNone) {
    b.prefix = steps * gemma_layers(config.llm, kv_only);
    b.expert = steps * expert_pass;
  } else {
    b.prefix = gemma_layers(config.llm, kv_only);
    b.expert = steps * expert_pass;  // the cached state token rides along in the first step
  }
  // Heads: action_in (A→E), action_time_mlp_in (2E→E; its time half only when not precomputed),
  // action_time_mlp_out (E→E), action_out (E→A), with biases; state_proj per step or once.
  const double time_half = work.shortcuts.precompute_time_proj ? 0.0 : e * e;
  const double per_step = (a * e + e) + (e * e + time_half + e) + (e * e + e) + (e * a + a);
  b.heads = steps * per_step + (state_once ? 1.0 : steps) * (a * e + e);
  b.vision *= bytes_per_weight;
  b.prefix *= bytes_per_weight;
  b.expert *= bytes_per_weight;
  b.heads *= bytes_per_weight;
  return b;
}

double CountInstructionCacheFlops(const Pi0Config& config, int text_tokens, const ExactShortcuts& shortcuts) {
  return 2.0 * GemmaStackMacs(config.llm, text_tokens, text_tokens, shortcuts.kv_only_last_prefix_layer);
}

}  // namespace blurr
