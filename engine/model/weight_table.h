// The checkpoint tensor table: every tensor a pi0 checkpoint must provide, by its canonical name and
// expected shape. Canonical names are the openpi PyTorch / `lerobot/pi0_base` keys (pi0-spec.md
// section 4.3); engine/loader maps the other layouts onto them. PyTorch `[out, in]` shapes.
#pragma once

#include <string>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "engine/core/tensor.h"
#include "engine/model/pi0_config.h"

namespace blurr {

struct WeightSpec {
  std::string name;  // canonical key, e.g. "paligemma_with_expert.gemma_expert.model.norm.weight"
  Shape shape;
};

// Every tensor the model reads, in a stable order (vision, projector, embedding, LM, expert, heads).
std::vector<WeightSpec> Pi0WeightTable(const Pi0Config& config);

// Canonical key prefixes.
inline constexpr char kVisionPrefix[] =
    "paligemma_with_expert.paligemma.model.vision_tower.vision_model.";
inline constexpr char kProjectorPrefix[] = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.";
inline constexpr char kLlmPrefix[] = "paligemma_with_expert.paligemma.model.language_model.";
inline constexpr char kExpertPrefix[] = "paligemma_with_expert.gemma_expert.model.";
// The token embedding, stored under the tied lm_head name in the openpi layout.
inline constexpr char kEmbeddingName[] = "paligemma_with_expert.paligemma.lm_head.weight";

// Host tensors of a checkpoint by canonical name, in their on-disk dtype (F32, BF16 or F16); they may
// view an mmapped file.
using HostWeights = absl::flat_hash_map<std::string, Tensor>;

}  // namespace blurr
