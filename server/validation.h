// Request validation: everything a client can get wrong is caught here, before the engine, with
// INVALID_ARGUMENT and a message that says what to send instead.
#pragma once

#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"
#include "blurr/v1/policy_service.pb.h"
#include "engine/runtime/engine.h"

namespace blurr {

constexpr size_t kInstructionMaxBytes = 4096;
constexpr int kImageMaxSide = 4096;  // pixels, width and height

// What an observation must match (from the loaded model).
struct ObservationSpec {
  std::vector<std::string> cameras;  // the model's camera names, in slot order
  int state_dim = 0;                 // raw robot state values
  int noise_values = 0;              // horizon × model action dim (explicit noise)
};

// Non-empty (not only whitespace), at most kInstructionMaxBytes bytes.
absl::Status ValidateInstruction(absl::string_view instruction);

// Every image: a known camera (once), RAW_RGB8, 1..kImageMaxSide pixels a side, exactly
// width·height·3 bytes; at least one image; state_dim finite values; noise empty or
// noise_values finite values.
absl::Status ValidateObservation(const v1::Observation& observation, const ObservationSpec& spec);

// The engine's view of a validated observation: image pointers into `observation`'s bytes, which
// must outlive the result.
Observation ToEngineObservation(const v1::Observation& observation);

}  // namespace blurr
