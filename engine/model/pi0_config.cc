#include "engine/model/pi0_config.h"

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace blurr {
namespace {

absl::Status Positive(absl::string_view what, int64_t value) {
  if (value > 0) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat(what, " must be positive, got ", value));
}

absl::Status ValidateGemma(absl::string_view which, const GemmaConfig& g) {
  for (auto [what, value] : {std::pair<const char*, int64_t>{"width", g.width}, {"depth", g.depth},
                             {"mlp_dim", g.mlp_dim}, {"num_heads", g.num_heads},
                             {"num_kv_heads", g.num_kv_heads}, {"head_dim", g.head_dim}}) {
    if (auto s = Positive(absl::StrCat(which, ".", what), value); !s.ok()) return s;
  }
  if (g.num_heads % g.num_kv_heads != 0) {
    return absl::InvalidArgumentError(absl::StrCat(which, ": num_heads ", g.num_heads,
                                                   " is not a multiple of num_kv_heads ", g.num_kv_heads));
  }
  if (g.head_dim % 2 != 0) {
    return absl::InvalidArgumentError(absl::StrCat(which, ": head_dim must be even for RoPE"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status Pi0Config::Validate() const {
  const VisionConfig& v = vision;
  for (auto [what, value] : {std::pair<const char*, int64_t>{"vision.image_size", v.image_size},
                             {"vision.patch_size", v.patch_size}, {"vision.width", v.width},
                             {"vision.depth", v.depth}, {"vision.mlp_dim", v.mlp_dim},
                             {"vision.num_heads", v.num_heads}, {"vocab_size", vocab_size},
                             {"action_dim", action_dim}, {"action_horizon", action_horizon},
                             {"max_token_len", max_token_len}, {"cameras", max_cameras()}}) {
    if (auto s = Positive(what, value); !s.ok()) return s;
  }
  if (v.image_size % v.patch_size != 0) {
    return absl::InvalidArgumentError(absl::StrCat("vision.image_size ", v.image_size,
                                                   " is not a multiple of patch_size ", v.patch_size));
  }
  if (v.width % v.num_heads != 0) {
    return absl::InvalidArgumentError("vision.width is not a multiple of vision.num_heads");
  }
  if (auto s = ValidateGemma("llm", llm); !s.ok()) return s;
  if (auto s = ValidateGemma("expert", expert); !s.ok()) return s;
  if (llm.depth != expert.depth || llm.num_heads != expert.num_heads ||
      llm.num_kv_heads != expert.num_kv_heads || llm.head_dim != expert.head_dim) {
    return absl::InvalidArgumentError(
        "llm and expert must share depth, num_heads, num_kv_heads and head_dim (joint attention)");
  }
  if (expert.width % 2 != 0) {
    return absl::InvalidArgumentError("expert.width must be even (sin|cos time embedding)");
  }
  return absl::OkStatus();
}

std::vector<std::string> Pi0PresetNames() { return {"pi0", "pi0-tiny"}; }

absl::StatusOr<Pi0Config> Pi0ConfigFromPreset(absl::string_view name) {
  if (name == "pi0") return Pi0Config{};
  if (name == "pi0-tiny") {
    Pi0Config c;
    c.name = "pi0-tiny";
    c.vision = VisionConfig{.image_size = 32, .patch_size = 8, .width = 64, .depth = 2, .mlp_dim = 128,
                            .num_heads = 4, .layer_norm_eps = 1e-6f};
    c.llm = GemmaConfig{.width = 64, .depth = 2, .mlp_dim = 128, .num_heads = 4, .num_kv_heads = 1,
                        .head_dim = 16, .rms_norm_eps = 1e-6f};
    c.expert = GemmaConfig{.width = 32, .depth = 2, .mlp_dim = 64, .num_heads = 4, .num_kv_heads = 1,
                           .head_dim = 16, .rms_norm_eps = 1e-6f};
    c.vocab_size = 1024;
    c.action_dim = 8;
    c.action_horizon = 10;
    c.max_token_len = 16;
    c.camera_names = {"base_0_rgb", "left_wrist_0_rgb"};
    return c;
  }
  return absl::NotFoundError(
      absl::StrCat("unknown model preset '", name, "' (known: ", absl::StrJoin(Pi0PresetNames(), ", "), ")"));
}

}  // namespace blurr
