// Pi0Config: every number that fixes the geometry of a pi0 model, with named presets.
//
//   pi0       the real pi0 base geometry (pi0-spec.md section 1): SigLIP So400m/14 at 224x224,
//             Gemma-2B prefix LM, Gemma-300M action expert, action dim 32, horizon 50,
//             48 text tokens, 3 camera slots.
//   pi0-tiny  the same structure at tiny widths (2 layers everywhere, 2 query heads over 1 KV head,
//             2 camera slots, 32x32 images): an Act runs on one CPU core in milliseconds.
//
// Shape letters used across engine/model: B batch, T tokens, C width, NH query heads, NKV KV heads,
// HD head dim, F MLP width, P prefix tokens, S suffix tokens (1 state + H actions), H horizon,
// A action dim.
#pragma once

#include <cstdint>
#include <string>
#include "absl/strings/string_view.h"
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace blurr {

struct VisionConfig {
  int image_size = 224;  // square input, pixels
  int patch_size = 14;   // stride == patch size, VALID conv
  int width = 1152;      // D
  int depth = 27;
  int mlp_dim = 4304;
  int num_heads = 16;
  float layer_norm_eps = 1e-6f;

  int grid() const { return image_size / patch_size; }
  int num_tokens() const { return grid() * grid(); }  // tokens per image (256 for pi0)
  int head_dim() const { return width / num_heads; }  // 72 for pi0
  int patch_dim() const { return 3 * patch_size * patch_size; }
};

struct GemmaConfig {
  int width = 2048;  // C
  int depth = 18;
  int mlp_dim = 16384;
  int num_heads = 8;
  int num_kv_heads = 1;
  int head_dim = 256;
  float rms_norm_eps = 1e-6f;

  int q_dim() const { return num_heads * head_dim; }
  int kv_dim() const { return num_kv_heads * head_dim; }
  int qkv_dim() const { return q_dim() + 2 * kv_dim(); }
};

struct Pi0Config {
  std::string name = "pi0";
  VisionConfig vision;
  GemmaConfig llm;     // Gemma-2B: prefix (images + text)
  GemmaConfig expert{.width = 1024, .depth = 18, .mlp_dim = 4096, .num_heads = 8, .num_kv_heads = 1,
                     .head_dim = 256, .rms_norm_eps = 1e-6f};  // Gemma-300M action expert: suffix
  int64_t vocab_size = 257152;
  int action_dim = 32;      // A: state and action padding dim
  int action_horizon = 50;  // H
  int max_token_len = 48;   // text slots
  std::vector<std::string> camera_names = {"base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"};
  float rope_max_wavelength = 10000.0f;
  float time_min_period = 4e-3f;
  float time_max_period = 4.0f;

  int max_cameras() const { return static_cast<int>(camera_names.size()); }
  int suffix_len() const { return 1 + action_horizon; }  // S
  int max_prefix_len() const { return max_cameras() * vision.num_tokens() + max_token_len; }

  // Checks every invariant the forward pass relies on (equal depth, heads, head dim of the two
  // experts; divisibility; positive sizes).
  absl::Status Validate() const;
};

// Names accepted by Pi0ConfigFromPreset.
std::vector<std::string> Pi0PresetNames();
// "pi0" or "pi0-tiny"; NotFound with the list of presets otherwise.
absl::StatusOr<Pi0Config> Pi0ConfigFromPreset(absl::string_view name);

}  // namespace blurr
