#include "engine/loader/pi0_config_json.h"

#include <climits>
#include <string>

#include "absl/strings/str_cat.h"
#include "engine/core/status.h"
#include "engine/loader/json_util.h"

namespace blurr {
namespace {

using json = nlohmann::json;
using loader_internal::JsonDoubleForFloat;
using loader_internal::JsonFloat;
using loader_internal::JsonInt;

json GemmaToJson(const GemmaConfig& g) {
  return json{{"width", g.width},         {"depth", g.depth},
              {"mlp_dim", g.mlp_dim},     {"num_heads", g.num_heads},
              {"num_kv_heads", g.num_kv_heads}, {"head_dim", g.head_dim},
              {"rms_norm_eps", JsonDoubleForFloat(g.rms_norm_eps)}};
}

// Reads the listed members of `obj` into their fields; any other key is an error.
struct IntField {
  const char* key;
  int* value;
};
struct FloatField {
  const char* key;
  float* value;
};

absl::Status ReadFields(const json& obj, absl::string_view where, std::initializer_list<IntField> ints,
                        std::initializer_list<FloatField> floats) {
  if (!obj.is_object()) return absl::InvalidArgumentError(absl::StrCat(where, ": expected a JSON object"));
  for (auto it = obj.begin(); it != obj.end(); ++it) {
    const std::string what = absl::StrCat(where, ".", it.key());
    bool known = false;
    for (const IntField& f : ints) {
      if (it.key() != f.key) continue;
      BLURR_ASSIGN_OR_RETURN(int64_t v, JsonInt(*it, what, INT_MIN, INT_MAX));
      *f.value = static_cast<int>(v);
      known = true;
    }
    for (const FloatField& f : floats) {
      if (it.key() != f.key) continue;
      BLURR_ASSIGN_OR_RETURN(*f.value, JsonFloat(*it, what));
      known = true;
    }
    if (!known) return absl::InvalidArgumentError(absl::StrCat(what, ": unknown key"));
  }
  return absl::OkStatus();
}

absl::Status ReadGemma(const json& obj, absl::string_view where, GemmaConfig& g) {
  return ReadFields(obj, where,
                    {{"width", &g.width}, {"depth", &g.depth}, {"mlp_dim", &g.mlp_dim}, {"num_heads", &g.num_heads},
                     {"num_kv_heads", &g.num_kv_heads}, {"head_dim", &g.head_dim}},
                    {{"rms_norm_eps", &g.rms_norm_eps}});
}

}  // namespace

json Pi0ConfigToJson(const Pi0Config& c, absl::string_view preset) {
  json out;
  out["preset"] = std::string(preset);
  out["name"] = c.name;
  out["vision"] = json{{"image_size", c.vision.image_size}, {"patch_size", c.vision.patch_size},
                       {"width", c.vision.width},           {"depth", c.vision.depth},
                       {"mlp_dim", c.vision.mlp_dim},       {"num_heads", c.vision.num_heads},
                       {"layer_norm_eps", JsonDoubleForFloat(c.vision.layer_norm_eps)}};
  out["llm"] = GemmaToJson(c.llm);
  out["expert"] = GemmaToJson(c.expert);
  out["vocab_size"] = c.vocab_size;
  out["action_dim"] = c.action_dim;
  out["action_horizon"] = c.action_horizon;
  out["max_token_len"] = c.max_token_len;
  out["camera_names"] = c.camera_names;
  out["rope_max_wavelength"] = JsonDoubleForFloat(c.rope_max_wavelength);
  out["time_min_period"] = JsonDoubleForFloat(c.time_min_period);
  out["time_max_period"] = JsonDoubleForFloat(c.time_max_period);
  return out;
}

absl::StatusOr<Pi0Config> Pi0ConfigFromJson(const json& block) {
  if (!block.is_object()) return absl::InvalidArgumentError("config.json \"blurr\": expected a JSON object");
  std::string preset = "pi0";
  if (auto it = block.find("preset"); it != block.end()) {
    if (!it->is_string()) return absl::InvalidArgumentError("blurr.preset: expected a string");
    preset = it->get<std::string>();
  }
  BLURR_ASSIGN_OR_RETURN(Pi0Config c, Pi0ConfigFromPreset(preset));
  for (auto it = block.begin(); it != block.end(); ++it) {
    const std::string& key = it.key();
    const std::string what = absl::StrCat("blurr.", key);
    if (key == "preset") continue;
    if (key == "name") {
      if (!it->is_string()) return absl::InvalidArgumentError(absl::StrCat(what, ": expected a string"));
      c.name = it->get<std::string>();
    } else if (key == "vision") {
      BLURR_RETURN_IF_ERROR(ReadFields(*it, what,
                                       {{"image_size", &c.vision.image_size}, {"patch_size", &c.vision.patch_size},
                                        {"width", &c.vision.width}, {"depth", &c.vision.depth},
                                        {"mlp_dim", &c.vision.mlp_dim}, {"num_heads", &c.vision.num_heads}},
                                       {{"layer_norm_eps", &c.vision.layer_norm_eps}}));
    } else if (key == "llm") {
      BLURR_RETURN_IF_ERROR(ReadGemma(*it, what, c.llm));
    } else if (key == "expert") {
      BLURR_RETURN_IF_ERROR(ReadGemma(*it, what, c.expert));
    } else if (key == "vocab_size") {
      BLURR_ASSIGN_OR_RETURN(c.vocab_size, JsonInt(*it, what, 1, INT64_MAX));
    } else if (key == "camera_names") {
      if (!it->is_array()) return absl::InvalidArgumentError(absl::StrCat(what, ": expected an array of strings"));
      c.camera_names.clear();
      for (const json& name : *it) {
        if (!name.is_string()) return absl::InvalidArgumentError(absl::StrCat(what, ": expected an array of strings"));
        c.camera_names.push_back(name.get<std::string>());
      }
    } else {
      // The remaining scalar fields.
      json one = json::object();
      one[key] = *it;
      BLURR_RETURN_IF_ERROR(ReadFields(one, "blurr",
                                       {{"action_dim", &c.action_dim}, {"action_horizon", &c.action_horizon},
                                        {"max_token_len", &c.max_token_len}},
                                       {{"rope_max_wavelength", &c.rope_max_wavelength},
                                        {"time_min_period", &c.time_min_period},
                                        {"time_max_period", &c.time_max_period}}));
    }
  }
  return c;
}

}  // namespace blurr
