// State / action normalization statistics (pi0-spec.md sections 5.4, 5.5) in openpi's
// norm_stats.json format:
//
//   {"norm_stats": {"state":   {"mean": [...], "std": [...], "q01": [...], "q99": [...]},
//                   "actions": {"mean": [...], "std": [...], "q01": [...], "q99": [...]}}}
//
// at the robot's native dimensionality. pi0 uses the z-score form: state is normalized with
// (x - mean) / (std + 1e-6) before zero-padding to the model's action dim; the model's actions are
// unnormalized with x * (std + 1e-6) + mean (mean padded with 0 and std with 1 beyond the stats'
// dim) and truncated to the robot's action dim. q01/q99 are kept (pi0.5 uses them) but unused here.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/types/span.h"

namespace blurr {

inline constexpr float kNormStatsEpsilon = 1e-6f;

// Statistics of one feature vector.
struct FeatureStats {
  std::vector<float> mean;
  std::vector<float> std;
  std::vector<float> q01;  // optional: empty, or as long as mean
  std::vector<float> q99;  // optional: empty, or as long as mean

  int dim() const { return static_cast<int>(mean.size()); }
};

struct NormStats {
  FeatureStats state;
  FeatureStats actions;
};

// Checks that each feature has mean and std of one non-zero length (q01 and q99 empty or that
// length), every value finite and std >= 0.
absl::Status ValidateNormStats(const NormStats& stats);

// Parses norm_stats.json text (validated). Keys other than "state" and "actions" are ignored.
absl::StatusOr<NormStats> ParseNormStatsJson(absl::string_view text);
// Reads and parses a norm_stats.json file; errors name the file.
absl::StatusOr<NormStats> ReadNormStatsFile(const std::string& path);
// Serializes in the openpi format (floats written so that they parse back exactly).
std::string NormStatsToJson(const NormStats& stats);

// Normalizes a raw robot state of any dim <= action_dim (and <= the stats' dim) and zero-pads it to
// action_dim. Without stats (nullopt) only pads. Non-finite input is InvalidArgument.
absl::StatusOr<std::vector<float>> NormalizeState(const std::optional<NormStats>& stats,
                                                  absl::Span<const float> raw_state, int action_dim);

// Unnormalizes model actions `normalized` ([H, action_dim] row-major) and truncates each row to
// robot_action_dim (1..action_dim): returns [H, robot_action_dim]. Without stats only truncates.
// Non-finite input is InvalidArgument (a NaN must never reach a robot).
absl::StatusOr<std::vector<float>> UnnormalizeActions(const std::optional<NormStats>& stats,
                                                      absl::Span<const float> normalized, int action_dim,
                                                      int robot_action_dim);

// Synthetic stats for demos and tests, deterministic from `seed`: mean ~ N(0, 0.5),
// std ~ U[0.5, 1.5], q01/q99 = mean -/+ 2.326 std (the normal's 1% / 99% quantiles).
NormStats MakeSyntheticNormStats(uint64_t seed, int state_dim, int action_dim);

}  // namespace blurr
