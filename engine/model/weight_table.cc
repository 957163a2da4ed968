#include "engine/model/weight_table.h"

#include "absl/strings/str_cat.h"

namespace blurr {
namespace {

void AddGemmaLayers(const std::string& prefix, const GemmaConfig& g, std::vector<WeightSpec>& out) {
  const int64_t c = g.width;
  for (int i = 0; i < g.depth; ++i) {
    const std::string p = absl::StrCat(prefix, "layers.", i, ".");
    out.push_back({p + "input_layernorm.weight", {c}});
    out.push_back({p + "self_attn.q_proj.weight", {g.q_dim(), c}});
    out.push_back({p + "self_attn.k_proj.weight", {g.kv_dim(), c}});
    out.push_back({p + "self_attn.v_proj.weight", {g.kv_dim(), c}});
    out.push_back({p + "self_attn.o_proj.weight", {c, g.q_dim()}});
    out.push_back({p + "post_attention_layernorm.weight", {c}});
    out.push_back({p + "mlp.gate_proj.weight", {g.mlp_dim, c}});
    out.push_back({p + "mlp.up_proj.weight", {g.mlp_dim, c}});
    out.push_back({p + "mlp.down_proj.weight", {c, g.mlp_dim}});
  }
  out.push_back({prefix + "norm.weight", {c}});
}

}  // namespace

std::vector<WeightSpec> Pi0WeightTable(const Pi0Config& config) {
  std::vector<WeightSpec> t;
  const VisionConfig& v = config.vision;
  const int64_t d = v.width;
  const std::string vp = kVisionPrefix;
  t.push_back({vp + "embeddings.patch_embedding.weight", {d, 3, v.patch_size, v.patch_size}});
  t.push_back({vp + "embeddings.patch_embedding.bias", {d}});
  t.push_back({vp + "embeddings.position_embedding.weight", {v.num_tokens(), d}});
  for (int i = 0; i < v.depth; ++i) {
    const std::string p = absl::StrCat(vp, "encoder.layers.", i, ".");
    t.push_back({p + "layer_norm1.weight", {d}});
    t.push_back({p + "layer_norm1.bias", {d}});
    for (const char* proj : {"q_proj", "k_proj", "v_proj", "out_proj"}) {
      t.push_back({absl::StrCat(p, "self_attn.", proj, ".weight"), {d, d}});
      t.push_back({absl::StrCat(p, "self_attn.", proj, ".bias"), {d}});
    }
    t.push_back({p + "layer_norm2.weight", {d}});
    t.push_back({p + "layer_norm2.bias", {d}});
    t.push_back({p + "mlp.fc1.weight", {v.mlp_dim, d}});
    t.push_back({p + "mlp.fc1.bias", {v.mlp_dim}});
    t.push_back({p + "mlp.fc2.weight", {d, v.mlp_dim}});
    t.push_back({p + "mlp.fc2.bias", {d}});
  }
  t.push_back({vp + "post_layernorm.weight", {d}});
  t.push_back({vp + "post_layernorm.bias", {d}});
  t.push_back({std::string(kProjectorPrefix) + "weight", {config.llm.width, d}});
  t.push_back({std::string(kProjectorPrefix) + "bias", {config.llm.width}});
  t.push_back({kEmbeddingName, {config.vocab_size, config.llm.width}});
  AddGemmaLayers(kLlmPrefix, config.llm, t);
  AddGemmaLayers(kExpertPrefix, config.expert, t);
  const int64_t e = config.expert.width;
  const int64_t a = config.action_dim;
  t.push_back({"state_proj.weight", {e, a}});
  t.push_back({"state_proj.bias", {e}});
  t.push_back({"action_in_proj.weight", {e, a}});
  t.push_back({"action_in_proj.bias", {e}});
  t.push_back({"action_time_mlp_in.weight", {e, 2 * e}});
  t.push_back({"action_time_mlp_in.bias", {e}});
  t.push_back({"action_time_mlp_out.weight", {e, e}});
  t.push_back({"action_time_mlp_out.bias", {e}});
  t.push_back({"action_out_proj.weight", {a, e}});
  t.push_back({"action_out_proj.bias", {a}});
  return t;
}

}  // namespace blurr
