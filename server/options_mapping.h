// blurr.v1.InferenceOptions <-> the engine's InferenceOptions.
#pragma once

#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "blurr/v1/policy_service.pb.h"
#include "engine/model/inference_options.h"

namespace blurr {

// Starts from `proto.preset` (or `default_preset` when empty) and overrides every field the
// request specifies. INVALID_ARGUMENT for an unknown preset, an out-of-range enum value or
// num_steps outside 1..50, saying which values are accepted.
absl::StatusOr<InferenceOptions> InferenceOptionsFromProto(const v1::InferenceOptions& proto,
                                                           absl::string_view default_preset);

// Every field set (nothing UNSPECIFIED); `preset` names the preset the options came from.
v1::InferenceOptions InferenceOptionsToProto(const InferenceOptions& options, absl::string_view preset);

}  // namespace blurr
