#include "engine/loader/checkpoint.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <set>

#include "absl/container/flat_hash_map.h"
#include "absl/container/flat_hash_set.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"
#include "engine/loader/json_util.h"
#include "engine/loader/pi0_config_json.h"
#include "engine/loader/safetensors.h"
#include "nlohmann/json.hpp"

namespace blurr {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;

constexpr char kLerobotPrefix[] = "model.";

// Old lerobot/pi0 key prefixes (after the leading "model.") and their canonical equivalents.
struct PrefixRule {
  const char* old_prefix;
  const char* canonical_prefix;
};
constexpr PrefixRule kLerobotRules[] = {
    {"paligemma_with_expert.paligemma.language_model.lm_head.weight", kEmbeddingName},
    {"paligemma_with_expert.paligemma.vision_tower.", "paligemma_with_expert.paligemma.model.vision_tower."},
    {"paligemma_with_expert.paligemma.multi_modal_projector.",
     "paligemma_with_expert.paligemma.model.multi_modal_projector."},
    {"paligemma_with_expert.paligemma.language_model.model.", "paligemma_with_expert.paligemma.model.language_model."},
};

// Keys that identify each layout.
constexpr char kOpenpiMarker[] = "paligemma_with_expert.paligemma.model.language_model.layers.";
constexpr char kPrefixedOpenpiMarker[] = "model.paligemma_with_expert.paligemma.model.language_model.layers.";
constexpr char kLerobotMarker[] = "model.paligemma_with_expert.paligemma.language_model.model.layers.";

constexpr int kListLimit = 8;  // names listed in one error message

std::string ListNames(const std::vector<std::string>& names) {
  std::vector<std::string> shown(names.begin(), names.begin() + std::min<size_t>(names.size(), kListLimit));
  std::string out = absl::StrJoin(shown, ", ");
  if (names.size() > shown.size()) absl::StrAppend(&out, ", ... (", names.size() - shown.size(), " more)");
  return out;
}

// How on-disk keys of the detected layout become canonical names.
enum class ModelPrefix { kNone, kStrip };  // kStrip: openpi layout saved as a LeRobot state dict ("model." + key)

struct LayoutMapping {
  CheckpointLayout layout = CheckpointLayout::kOpenpi;
  ModelPrefix prefix = ModelPrefix::kNone;

  std::string ToCanonical(absl::string_view key) const {
    if (layout == CheckpointLayout::kLerobot) return CanonicalTensorName(key, layout);
    if (prefix == ModelPrefix::kStrip && absl::StartsWith(key, kLerobotPrefix)) return std::string(key.substr(6));
    return std::string(key);
  }
  std::string ToDisk(absl::string_view canonical) const {
    if (layout == CheckpointLayout::kLerobot) return CheckpointTensorName(canonical, layout);
    return prefix == ModelPrefix::kStrip ? absl::StrCat(kLerobotPrefix, canonical) : std::string(canonical);
  }
};

absl::StatusOr<LayoutMapping> DetectLayout(const std::string& dir, const std::vector<std::string>& names) {
  bool openpi = false, prefixed = false, lerobot = false;
  for (const std::string& n : names) {
    openpi = openpi || absl::StartsWith(n, kOpenpiMarker);
    prefixed = prefixed || absl::StartsWith(n, kPrefixedOpenpiMarker);
    lerobot = lerobot || absl::StartsWith(n, kLerobotMarker);
  }
  const int found = int{openpi} + int{prefixed} + int{lerobot};
  if (found == 1) {
    if (lerobot) return LayoutMapping{CheckpointLayout::kLerobot, ModelPrefix::kNone};
    return LayoutMapping{CheckpointLayout::kOpenpi, prefixed ? ModelPrefix::kStrip : ModelPrefix::kNone};
  }
  std::vector<std::string> sample(names.begin(), names.begin() + std::min<size_t>(names.size(), 3));
  if (found == 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "checkpoint ", dir, ": unknown tensor layout: expected keys starting with '", kOpenpiMarker,
        "' (openpi / lerobot/pi0_base) or '", kLerobotMarker, "' (lerobot/pi0); found ", names.size(),
        " tensors such as ", sample.empty() ? std::string("(none)") : absl::StrJoin(sample, ", ")));
  }
  return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": mixed tensor layouts: keys start with more than one of '",
                                                 kOpenpiMarker, "', '", kPrefixedOpenpiMarker, "' and '", kLerobotMarker, "'"));
}

absl::Status ReadPositiveField(const json& root, const char* key, int& field, absl::string_view path) {
  auto it = root.find(key);
  if (it == root.end() || it->is_null()) return absl::OkStatus();
  BLURR_ASSIGN_OR_RETURN(int64_t v, loader_internal::JsonInt(*it, absl::StrCat(path, ": ", key), 1, 1 << 20));
  field = static_cast<int>(v);
  return absl::OkStatus();
}

struct ConfigChoice {
  Pi0Config config;
  bool from_blurr_block = false;
};

absl::StatusOr<ConfigChoice> ChooseConfig(const std::string& dir, const CheckpointLoadOptions& options) {
  ConfigChoice out;
  if (!options.preset.empty()) {
    BLURR_ASSIGN_OR_RETURN(out.config, Pi0ConfigFromPreset(options.preset));
    return out;
  }
  const std::string path = (fs::path(dir) / "config.json").string();
  absl::StatusOr<std::string> text = loader_internal::ReadFileToString(path);
  if (absl::IsNotFound(text.status())) {
    BLURR_ASSIGN_OR_RETURN(out.config, Pi0ConfigFromPreset("pi0"));
    return out;
  }
  if (!text.ok()) return text.status();
  json root = json::parse(*text, nullptr, /*allow_exceptions=*/false);
  if (root.is_discarded() || !root.is_object()) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": not a JSON object"));
  }
  try {
    if (auto it = root.find("blurr"); it != root.end()) {
      absl::StatusOr<Pi0Config> config = Pi0ConfigFromJson(*it);
      if (!config.ok()) {
        return absl::Status(config.status().code(), absl::StrCat(path, ": ", config.status().message()));
      }
      out.config = *std::move(config);
      out.from_blurr_block = true;
      return out;
    }
    // A LeRobot or openpi config: the pi0 geometry, with the two fields the weights cannot show.
    BLURR_ASSIGN_OR_RETURN(out.config, Pi0ConfigFromPreset("pi0"));
    BLURR_RETURN_IF_ERROR(ReadPositiveField(root, "action_horizon", out.config.action_horizon, path));
    BLURR_RETURN_IF_ERROR(ReadPositiveField(root, "chunk_size", out.config.action_horizon, path));
    BLURR_RETURN_IF_ERROR(ReadPositiveField(root, "max_token_len", out.config.max_token_len, path));
    BLURR_RETURN_IF_ERROR(ReadPositiveField(root, "tokenizer_max_length", out.config.max_token_len, path));
  } catch (const json::exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", e.what()));
  }
  return out;
}

bool ValidAssetId(absl::string_view id) {
  return !id.empty() && id != "." && id != ".." && !absl::StrContains(id, '/') && !absl::StrContains(id, '\\');
}

// Finds the norm stats file (see CheckpointLoadOptions); "" when there is none.
absl::StatusOr<std::string> FindNormStats(const std::string& dir, const CheckpointLoadOptions& options) {
  std::error_code ec;
  const fs::path assets = fs::path(dir) / "assets";
  std::vector<std::string> ids;
  if (fs::is_directory(assets, ec)) {
    for (fs::directory_iterator it(assets, ec), end; !ec && it != end; it.increment(ec)) {
      std::error_code file_ec;
      if (fs::is_regular_file(it->path() / "norm_stats.json", file_ec)) ids.push_back(it->path().filename().string());
    }
    std::sort(ids.begin(), ids.end());
  }
  const std::string listed = ids.empty() ? std::string("none") : absl::StrJoin(ids, ", ");
  if (!options.norm_stats_asset_id.empty()) {
    if (!ValidAssetId(options.norm_stats_asset_id)) {
      return absl::InvalidArgumentError(absl::StrCat("bad norm stats asset id '", options.norm_stats_asset_id, "'"));
    }
    if (std::find(ids.begin(), ids.end(), options.norm_stats_asset_id) == ids.end()) {
      return absl::NotFoundError(absl::StrCat("checkpoint ", dir, ": no assets/", options.norm_stats_asset_id,
                                              "/norm_stats.json (asset ids with norm stats: ", listed, ")"));
    }
    return (assets / options.norm_stats_asset_id / "norm_stats.json").string();
  }
  const fs::path top = fs::path(dir) / "norm_stats.json";
  if (fs::is_regular_file(top, ec)) return top.string();
  if (ids.empty()) return std::string();
  if (ids.size() == 1) return (assets / ids[0] / "norm_stats.json").string();
  return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": several asset ids have norm stats (", listed,
                                                 "); choose one with the norm stats asset id option"));
}

// 64-bit FNV-1a with a final avalanche; stable across platforms and runs.
class Fingerprinter {
 public:
  void Add(const void* data, size_t n) {
    const auto* p = static_cast<const unsigned char*>(data);
    for (size_t i = 0; i < n; ++i) {
      h_ ^= p[i];
      h_ *= 0x100000001b3ull;
    }
  }
  void Add(absl::string_view s) {
    Add(s.data(), s.size());
    Add("\0", 1);
  }
  void AddTensorSample(const Tensor& t) {
    constexpr size_t kPiece = 4096;
    const char* p = static_cast<const char*>(t.raw());
    const size_t n = t.nbytes();
    if (n <= 3 * kPiece) {
      Add(p, n);
      return;
    }
    Add(p, kPiece);
    Add(p + (n / 2 - kPiece / 2), kPiece);
    Add(p + (n - kPiece), kPiece);
  }
  std::string Hex() const {
    uint64_t z = h_;
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    z ^= z >> 31;
    return absl::StrFormat("%016x", z);
  }

 private:
  uint64_t h_ = 0xcbf29ce484222325ull;
};

// Normalization statistics that old LeRobot policies kept as buffers next to the model
// (`normalize_inputs.buffer_observation_state.mean`, ...): not weights, ignored.
bool IsLerobotNormBuffer(absl::string_view name) {
  return absl::StartsWith(name, "normalize_inputs.") || absl::StartsWith(name, "normalize_targets.") ||
         absl::StartsWith(name, "unnormalize_outputs.");
}

// Whether any of the (small) tensors `names` holds a finite value; LeRobot fills the buffers of a
// policy without dataset statistics with infinity.
bool HasFiniteValues(const SafetensorsSet& files, const std::vector<std::string>& names) {
  for (const std::string& n : names) {
    absl::StatusOr<Tensor> t = files.Get(n);
    if (!t.ok() || t->numel() > (1 << 20)) continue;
    std::vector<float> values(static_cast<size_t>(t->numel()));
    ConvertToFloat(t->dtype(), t->raw(), values.data(), values.size());
    for (float v : values) {
      if (std::isfinite(v)) return true;
    }
  }
  return false;
}

std::string ParamCount(int64_t n) {
  if (n >= 1'000'000'000) return absl::StrFormat("%.2fB", static_cast<double>(n) / 1e9);
  if (n >= 1'000'000) return absl::StrFormat("%.1fM", static_cast<double>(n) / 1e6);
  if (n >= 1'000) return absl::StrFormat("%.1fK", static_cast<double>(n) / 1e3);
  return absl::StrCat(n);
}

}  // namespace

absl::string_view CheckpointLayoutName(CheckpointLayout layout) {
  switch (layout) {
    case CheckpointLayout::kOpenpi: return "openpi";
    case CheckpointLayout::kLerobot: return "lerobot";
  }
  return "?";
}

absl::StatusOr<CheckpointLayout> ParseCheckpointLayout(absl::string_view name) {
  if (name == "openpi") return CheckpointLayout::kOpenpi;
  if (name == "lerobot") return CheckpointLayout::kLerobot;
  return absl::InvalidArgumentError(absl::StrCat("unknown checkpoint layout '", name, "' (expected openpi or lerobot)"));
}

std::string CheckpointTensorName(absl::string_view canonical, CheckpointLayout layout) {
  switch (layout) {
    case CheckpointLayout::kOpenpi: return std::string(canonical);
    case CheckpointLayout::kLerobot:
      for (const PrefixRule& r : kLerobotRules) {
        if (absl::StartsWith(canonical, r.canonical_prefix)) {
          return absl::StrCat(kLerobotPrefix, r.old_prefix, canonical.substr(std::strlen(r.canonical_prefix)));
        }
      }
      return absl::StrCat(kLerobotPrefix, canonical);
  }
  return std::string(canonical);
}

std::string CanonicalTensorName(absl::string_view on_disk, CheckpointLayout layout) {
  switch (layout) {
    case CheckpointLayout::kOpenpi: return std::string(on_disk);
    case CheckpointLayout::kLerobot: {
      if (!absl::StartsWith(on_disk, kLerobotPrefix)) return std::string(on_disk);
      const absl::string_view key = on_disk.substr(std::strlen(kLerobotPrefix));
      for (const PrefixRule& r : kLerobotRules) {
        if (absl::StartsWith(key, r.old_prefix)) {
          return absl::StrCat(r.canonical_prefix, key.substr(std::strlen(r.old_prefix)));
        }
      }
      return std::string(key);
    }
  }
  return std::string(on_disk);
}

absl::StatusOr<Checkpoint> LoadCheckpoint(const std::string& dir, const CheckpointLoadOptions& options) {
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) {
    return absl::NotFoundError(absl::StrCat("checkpoint directory ", dir, " does not exist or is not a directory"));
  }
  BLURR_ASSIGN_OR_RETURN(std::unique_ptr<SafetensorsSet> files, SafetensorsSet::OpenDirectory(dir));
  const std::vector<std::string> names = files->names();
  BLURR_ASSIGN_OR_RETURN(LayoutMapping mapping, DetectLayout(dir, names));

  // canonical -> on-disk.
  absl::flat_hash_map<std::string, std::string> disk_of;
  for (const std::string& n : names) {
    auto [it, inserted] = disk_of.emplace(mapping.ToCanonical(n), n);
    if (!inserted) {
      return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": tensors '", it->second, "' and '", n,
                                                     "' are the same tensor '", it->first, "'"));
    }
  }
  auto disk_name = [&](const std::string& canonical) {
    auto it = disk_of.find(canonical);
    return it == disk_of.end() ? std::string() : it->second;
  };

  BLURR_ASSIGN_OR_RETURN(ConfigChoice choice, ChooseConfig(dir, options));
  Pi0Config config = std::move(choice.config);

  // The tied embedding: lm_head or embed_tokens.
  std::vector<std::string> ignored;
  const std::string lm_head = disk_name(kEmbeddingName);
  const std::string embed_tokens = disk_name(kEmbedTokensName);
  std::string embedding = lm_head.empty() ? embed_tokens : lm_head;
  if (embedding.empty()) {
    return absl::NotFoundError(absl::StrCat("checkpoint ", dir, ": no token embedding: expected '",
                                            mapping.ToDisk(kEmbeddingName), "' or '", mapping.ToDisk(kEmbedTokensName), "'"));
  }
  if (!lm_head.empty() && !embed_tokens.empty()) {
    const SafetensorsEntry* a = files->Find(lm_head);
    const SafetensorsEntry* b = files->Find(embed_tokens);
    if (a->shape != b->shape || a->dtype_name != b->dtype_name) {
      return absl::InvalidArgumentError(absl::StrCat(
          "checkpoint ", dir, ": the tied embedding is stored twice with different shapes or dtypes: '", lm_head, "' ",
          a->dtype_name, ShapeToString(a->shape), " and '", embed_tokens, "' ", b->dtype_name, ShapeToString(b->shape)));
    }
    ignored.push_back(embed_tokens);
  }
  {
    const SafetensorsEntry* e = files->Find(embedding);
    if (e->shape.size() != 2 || e->shape[1] != config.llm.width || e->shape[0] <= 0) {
      return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": ", embedding, ": expected [<vocab>, ",
                                                     config.llm.width, "], got ", ShapeToString(e->shape)));
    }
    if (choice.from_blurr_block && e->shape[0] != config.vocab_size) {
      return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": config.json says vocab_size ",
                                                     config.vocab_size, " but ", embedding, " has ", e->shape[0],
                                                     " rows"));
    }
    config.vocab_size = e->shape[0];
  }
  if (absl::Status s = config.Validate(); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": bad model config: ", s.message()));
  }

  // Check every tensor of the table.
  const std::vector<WeightSpec> table = Pi0WeightTable(config);
  absl::flat_hash_set<std::string> used;
  std::vector<std::string> missing, bad_dtype, bad_shape;
  std::vector<std::pair<const WeightSpec*, std::string>> found;
  found.reserve(table.size());
  for (const WeightSpec& spec : table) {
    const std::string disk = spec.name == kEmbeddingName ? embedding : disk_name(spec.name);
    if (disk.empty()) {
      missing.push_back(mapping.ToDisk(spec.name));
      continue;
    }
    used.insert(disk);
    const SafetensorsEntry* e = files->Find(disk);
    if (!e->dtype) {
      bad_dtype.push_back(absl::StrCat(disk, ": dtype ", e->dtype_name, " is not supported (expected F32, BF16 or F16)"));
    } else if (e->shape != spec.shape) {
      bad_shape.push_back(absl::StrCat(disk, ": expected ", ShapeToString(spec.shape), ", got ", ShapeToString(e->shape)));
    }
    found.emplace_back(&spec, disk);
  }
  if (!missing.empty()) {
    return absl::NotFoundError(absl::StrCat("checkpoint ", dir, " (", CheckpointLayoutName(mapping.layout),
                                            " layout) is missing ", missing.size(), " of ", table.size(),
                                            " tensors: ", ListNames(missing)));
  }
  if (!bad_dtype.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": ", ListNames(bad_dtype)));
  }
  if (!bad_shape.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": ", absl::StrJoin(
        std::vector<std::string>(bad_shape.begin(), bad_shape.begin() + std::min<size_t>(bad_shape.size(), kListLimit)), "; "),
        bad_shape.size() > kListLimit ? absl::StrCat("; ... (", bad_shape.size() - kListLimit, " more)") : ""));
  }
  if (const std::string expert_lm_head = disk_name(kExpertLmHeadName); !expert_lm_head.empty()) {
    ignored.push_back(expert_lm_head);
  }
  std::vector<std::string> unused, lerobot_norm_buffers;
  for (const std::string& n : names) {
    if (used.contains(n) || std::find(ignored.begin(), ignored.end(), n) != ignored.end()) continue;
    if (IsLerobotNormBuffer(n)) {
      lerobot_norm_buffers.push_back(n);
      ignored.push_back(n);
      continue;
    }
    unused.push_back(n);
  }
  if (!unused.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("checkpoint ", dir, ": unused tensors (nothing in the model reads them, ",
                                                   unused.size(), " in all): ", ListNames(unused)));
  }

  Checkpoint ckpt;
  ckpt.dir = dir;
  ckpt.layout = mapping.layout;
  std::set<std::string> dtypes;
  int64_t params = 0;
  Fingerprinter fp;
  fp.Add(Pi0ConfigToJson(config, "").dump());
  for (const auto& [spec, disk] : found) {
    BLURR_ASSIGN_OR_RETURN(Tensor t, files->Get(disk));
    dtypes.insert(std::string(DTypeName(t.dtype())));
    params += t.numel();
    fp.Add(spec->name);
    fp.Add(DTypeName(t.dtype()));
    fp.Add(ShapeToString(t.shape()));
    fp.AddTensorSample(t);
    ckpt.weights.emplace(spec->name, std::move(t));
  }
  ckpt.dtype = dtypes.size() == 1 ? *dtypes.begin() : absl::StrCat("mixed ", absl::StrJoin(dtypes, "+"));
  ckpt.fingerprint = fp.Hex();
  ckpt.identity = absl::StrCat(config.name, " (", CheckpointLayoutName(ckpt.layout), " layout, ", ckpt.dtype, ", ",
                               ParamCount(params), " params, fingerprint ", ckpt.fingerprint, ")");
  std::sort(ignored.begin(), ignored.end());
  ckpt.ignored_tensors = std::move(ignored);
  ckpt.config = std::move(config);

  const fs::path tokenizer = fs::path(dir) / "tokenizer.model";
  if (fs::is_regular_file(tokenizer, ec)) ckpt.tokenizer_model_path = tokenizer.string();

  BLURR_ASSIGN_OR_RETURN(ckpt.norm_stats_path, FindNormStats(dir, options));
  if (!ckpt.norm_stats_path.empty()) {
    BLURR_ASSIGN_OR_RETURN(ckpt.norm_stats, ReadNormStatsFile(ckpt.norm_stats_path));
  } else if (HasFiniteValues(*files, lerobot_norm_buffers)) {
    BLURR_LOG(WARNING) << "checkpoint " << dir << " holds LeRobot normalization buffers ("
                       << lerobot_norm_buffers.front() << ", ...) with real statistics, which are not read; "
                       << "without a norm_stats.json the policy runs unnormalized";
  }
  return ckpt;
}

}  // namespace blurr
