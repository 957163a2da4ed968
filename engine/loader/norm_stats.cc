#include "engine/loader/norm_stats.h"

#include <cmath>

#include "absl/strings/str_cat.h"
#include "engine/core/random.h"
#include "engine/core/status.h"
#include "engine/loader/json_util.h"
#include "nlohmann/json.hpp"

namespace blurr {
namespace {

using json = nlohmann::json;
using loader_internal::JsonDoubleForFloat;
using loader_internal::JsonFloat;

absl::Status ValidateFeature(absl::string_view which, const FeatureStats& f) {
  if (f.mean.empty()) return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': mean is empty"));
  if (f.std.size() != f.mean.size()) {
    return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': mean has ", f.mean.size(),
                                                   " values but std has ", f.std.size()));
  }
  for (const auto& [name, v] : {std::pair<const char*, const std::vector<float>*>{"q01", &f.q01}, {"q99", &f.q99}}) {
    if (!v->empty() && v->size() != f.mean.size()) {
      return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': mean has ", f.mean.size(),
                                                     " values but ", name, " has ", v->size()));
    }
  }
  for (const auto& [name, v] : {std::pair<const char*, const std::vector<float>*>{"mean", &f.mean}, {"std", &f.std},
                                {"q01", &f.q01}, {"q99", &f.q99}}) {
    for (size_t i = 0; i < v->size(); ++i) {
      if (!std::isfinite((*v)[i])) {
        return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': ", name, "[", i, "] is not finite"));
      }
    }
  }
  for (size_t i = 0; i < f.std.size(); ++i) {
    if (f.std[i] < 0.0f) {
      return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': std[", i, "] = ", f.std[i], " is negative"));
    }
  }
  return absl::OkStatus();
}

enum class Presence { kRequired, kOptional };

absl::StatusOr<std::vector<float>> ParseVector(const json& obj, absl::string_view which, const char* key,
                                               Presence presence) {
  auto it = obj.find(key);
  if (it == obj.end() || it->is_null()) {
    if (presence == Presence::kRequired) return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': missing \"", key, "\""));
    return std::vector<float>();
  }
  if (!it->is_array()) return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "': \"", key, "\" is not an array"));
  std::vector<float> out;
  out.reserve(it->size());
  for (size_t i = 0; i < it->size(); ++i) {
    BLURR_ASSIGN_OR_RETURN(float v, JsonFloat((*it)[i], absl::StrCat("norm stats '", which, "': ", key, "[", i, "]")));
    out.push_back(v);
  }
  return out;
}

absl::StatusOr<FeatureStats> ParseFeature(const json& stats, const char* which) {
  auto it = stats.find(which);
  if (it == stats.end()) return absl::InvalidArgumentError(absl::StrCat("norm stats: no \"", which, "\" entry"));
  if (!it->is_object()) return absl::InvalidArgumentError(absl::StrCat("norm stats '", which, "' is not an object"));
  FeatureStats f;
  BLURR_ASSIGN_OR_RETURN(f.mean, ParseVector(*it, which, "mean", Presence::kRequired));
  BLURR_ASSIGN_OR_RETURN(f.std, ParseVector(*it, which, "std", Presence::kRequired));
  BLURR_ASSIGN_OR_RETURN(f.q01, ParseVector(*it, which, "q01", Presence::kOptional));
  BLURR_ASSIGN_OR_RETURN(f.q99, ParseVector(*it, which, "q99", Presence::kOptional));
  return f;
}

json FeatureToJson(const FeatureStats& f) {
  json out = json::object();
  auto vec = [](const std::vector<float>& v) {
    json a = json::array();
    for (float x : v) a.push_back(JsonDoubleForFloat(x));
    return a;
  };
  out["mean"] = vec(f.mean);
  out["std"] = vec(f.std);
  if (!f.q01.empty()) out["q01"] = vec(f.q01);
  if (!f.q99.empty()) out["q99"] = vec(f.q99);
  return out;
}

absl::Status CheckFinite(absl::Span<const float> values, absl::string_view what) {
  for (size_t i = 0; i < values.size(); ++i) {
    if (!std::isfinite(values[i])) {
      return absl::InvalidArgumentError(absl::StrCat(what, "[", i, "] = ", values[i], " is not finite"));
    }
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status ValidateNormStats(const NormStats& stats) {
  BLURR_RETURN_IF_ERROR(ValidateFeature("state", stats.state));
  return ValidateFeature("actions", stats.actions);
}

absl::StatusOr<NormStats> ParseNormStatsJson(absl::string_view text) {
  json root = json::parse(text.begin(), text.end(), nullptr, /*allow_exceptions=*/false);
  if (root.is_discarded()) return absl::InvalidArgumentError("norm stats: not valid JSON");
  if (!root.is_object()) return absl::InvalidArgumentError("norm stats: not a JSON object");
  auto it = root.find("norm_stats");
  if (it == root.end() || !it->is_object()) return absl::InvalidArgumentError("norm stats: no \"norm_stats\" object");
  NormStats stats;
  try {
    BLURR_ASSIGN_OR_RETURN(stats.state, ParseFeature(*it, "state"));
    BLURR_ASSIGN_OR_RETURN(stats.actions, ParseFeature(*it, "actions"));
  } catch (const json::exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("norm stats: ", e.what()));
  }
  BLURR_RETURN_IF_ERROR(ValidateNormStats(stats));
  return stats;
}

absl::StatusOr<NormStats> ReadNormStatsFile(const std::string& path) {
  BLURR_ASSIGN_OR_RETURN(std::string text, loader_internal::ReadFileToString(path));
  absl::StatusOr<NormStats> stats = ParseNormStatsJson(text);
  if (!stats.ok()) return absl::Status(stats.status().code(), absl::StrCat(path, ": ", stats.status().message()));
  return stats;
}

std::string NormStatsToJson(const NormStats& stats) {
  json root;
  root["norm_stats"]["state"] = FeatureToJson(stats.state);
  root["norm_stats"]["actions"] = FeatureToJson(stats.actions);
  return root.dump(2) + "\n";
}

absl::StatusOr<std::vector<float>> NormalizeState(const std::optional<NormStats>& stats,
                                                  absl::Span<const float> raw_state, int action_dim) {
  if (action_dim <= 0) return absl::InvalidArgumentError(absl::StrCat("action_dim must be positive, got ", action_dim));
  const int n = static_cast<int>(raw_state.size());
  if (raw_state.size() > static_cast<size_t>(action_dim)) {
    return absl::InvalidArgumentError(
        absl::StrCat("state has ", raw_state.size(), " values, more than the model's action dim ", action_dim));
  }
  BLURR_RETURN_IF_ERROR(CheckFinite(raw_state, "state"));
  std::vector<float> out(action_dim, 0.0f);
  if (!stats) {
    for (int i = 0; i < n; ++i) out[i] = raw_state[i];
    return out;
  }
  if (n > stats->state.dim()) {
    return absl::InvalidArgumentError(
        absl::StrCat("state has ", n, " values but the norm stats cover only ", stats->state.dim()));
  }
  for (int i = 0; i < n; ++i) {
    out[i] = (raw_state[i] - stats->state.mean[i]) / (stats->state.std[i] + kNormStatsEpsilon);
  }
  return out;
}

absl::StatusOr<std::vector<float>> UnnormalizeActions(const std::optional<NormStats>& stats,
                                                      absl::Span<const float> normalized, int action_dim,
                                                      int robot_action_dim) {
  if (action_dim <= 0) return absl::InvalidArgumentError(absl::StrCat("action_dim must be positive, got ", action_dim));
  if (robot_action_dim <= 0 || robot_action_dim > action_dim) {
    return absl::InvalidArgumentError(
        absl::StrCat("robot action dim ", robot_action_dim, " must be in [1, ", action_dim, "]"));
  }
  if (normalized.size() % action_dim != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("actions have ", normalized.size(), " values, not a multiple of the action dim ", action_dim));
  }
  BLURR_RETURN_IF_ERROR(CheckFinite(normalized, "actions"));
  const size_t horizon = normalized.size() / action_dim;
  std::vector<float> out(horizon * robot_action_dim);
  for (size_t h = 0; h < horizon; ++h) {
    for (int i = 0; i < robot_action_dim; ++i) {
      const float x = normalized[h * action_dim + i];
      float mean = 0.0f, std = 1.0f;
      if (stats && i < stats->actions.dim()) {
        mean = stats->actions.mean[i];
        std = stats->actions.std[i];
      }
      out[h * robot_action_dim + i] = stats ? x * (std + kNormStatsEpsilon) + mean : x;
    }
  }
  return out;
}

NormStats MakeSyntheticNormStats(uint64_t seed, int state_dim, int action_dim) {
  auto make = [seed](absl::string_view stream, int dim) {
    Rng rng(DeriveSeed(seed, stream.data(), stream.size()));
    FeatureStats f;
    for (int i = 0; i < dim; ++i) {
      const float mean = 0.5f * rng.Normal();
      const float std = 0.5f + rng.Uniform();
      f.mean.push_back(mean);
      f.std.push_back(std);
      f.q01.push_back(mean - 2.326f * std);
      f.q99.push_back(mean + 2.326f * std);
    }
    return f;
  };
  return NormStats{make("norm_stats.state", state_dim), make("norm_stats.actions", action_dim)};
}

}  // namespace blurr
