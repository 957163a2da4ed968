// Pi0Config <-> JSON: the "blurr" block of a checkpoint's config.json.
//
//   {"blurr": {"preset": "pi0-tiny", "name": "pi0-tiny", "vision": {...}, "llm": {...},
//              "expert": {...}, "vocab_size": 1024, "action_dim": 8, ...}}
//
// Every Pi0Config field is written; floats are written so that they read back bit for bit. Reading
// starts from the named preset and overrides each field present; an unknown key is an error (a typo
// must not silently fall back to the preset's value).
#pragma once

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/model/pi0_config.h"
#include "nlohmann/json.hpp"

namespace blurr {

// `preset` is recorded as the starting point for readers (it need not equal config.name).
nlohmann::json Pi0ConfigToJson(const Pi0Config& config, absl::string_view preset);

// Reads a block written by Pi0ConfigToJson. The result is not validated (callers call Validate()).
absl::StatusOr<Pi0Config> Pi0ConfigFromJson(const nlohmann::json& block);

}  // namespace blurr
