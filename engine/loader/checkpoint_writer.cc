#include "engine/loader/checkpoint_writer.h"

#include <algorithm>
#include <cstring>
#include <filesystem>
#include <vector>

#include "absl/container/flat_hash_set.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "engine/core/status.h"
#include "engine/loader/json_util.h"
#include "engine/loader/pi0_config_json.h"
#include "engine/loader/safetensors.h"
#include "engine/loader/synthetic.h"
#include "nlohmann/json.hpp"

namespace blurr {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;

// Elements converted and written per step (16 MiB of floats); a multiple of the synthetic chunk.
constexpr int64_t kStreamElems = 64 * kSyntheticChunkElems;

enum class SourceKind { kSynthetic, kWeights, kZeros };

struct PlannedTensor {
  std::string canonical;
  std::string disk_name;
  Shape shape;
  uint64_t bytes = 0;
  SourceKind kind = SourceKind::kZeros;
  SyntheticInit init;              // kSynthetic
  const Tensor* source = nullptr;  // kWeights
};

struct WeightSource {
  std::optional<uint64_t> seed;         // synthetic weights
  const HostWeights* weights = nullptr;  // or given ones
};

// "model-00001-of-00003.safetensors".
bool IsShardName(absl::string_view name) {
  constexpr absl::string_view kPattern = "model-#####-of-#####.safetensors";
  if (name.size() != kPattern.size()) return false;
  for (size_t i = 0; i < name.size(); ++i) {
    if (kPattern[i] == '#' ? !(name[i] >= '0' && name[i] <= '9') : name[i] != kPattern[i]) return false;
  }
  return true;
}

bool IsFloat(DType d) { return d == DType::kF32 || d == DType::kBF16 || d == DType::kF16; }

absl::StatusOr<std::vector<PlannedTensor>> Plan(const Pi0Config& config, const WeightSource& src,
                                                const CheckpointWriteOptions& options) {
  std::vector<PlannedTensor> plan;
  const size_t elem = DTypeSize(options.dtype);
  for (const WeightSpec& spec : Pi0WeightTable(config)) {
    PlannedTensor p;
    p.canonical = spec.name;
    p.disk_name = CheckpointTensorName(spec.name, options.layout);
    p.shape = spec.shape;
    p.bytes = static_cast<uint64_t>(ShapeNumel(spec.shape)) * elem;
    if (src.weights == nullptr) {
      p.kind = SourceKind::kSynthetic;
      BLURR_ASSIGN_OR_RETURN(p.init, SyntheticInitFor(config, spec));
    } else {
      auto it = src.weights->find(spec.name);
      if (it == src.weights->end()) return absl::InvalidArgumentError(absl::StrCat("weights lack tensor '", spec.name, "'"));
      const Tensor& t = it->second;
      if (!t.defined() || !t.device().is_cpu() || !IsFloat(t.dtype())) {
        return absl::InvalidArgumentError(absl::StrCat("tensor '", spec.name, "' must be a host F32/BF16/F16 tensor, got ",
                                                       t.defined() ? t.DebugString() : std::string("undefined")));
      }
      if (t.shape() != spec.shape) {
        return absl::InvalidArgumentError(absl::StrCat(spec.name, ": expected ", ShapeToString(spec.shape), ", got ",
                                                       ShapeToString(t.shape())));
      }
      p.kind = SourceKind::kWeights;
      p.source = &t;
    }
    plan.push_back(std::move(p));
  }
  if (src.weights != nullptr) {
    absl::flat_hash_set<std::string> known;
    for (const PlannedTensor& p : plan) known.insert(p.canonical);
    known.insert(kExpertLmHeadName);
    std::vector<std::string> extra;
    for (const auto& [name, t] : *src.weights) {
      if (!known.contains(name)) extra.push_back(name);
    }
    if (!extra.empty()) {
      std::sort(extra.begin(), extra.end());
      return absl::InvalidArgumentError(absl::StrCat("weights hold tensors outside the pi0 weight table: ",
                                                     absl::StrJoin(extra, ", ")));
    }
  }
  const bool expert_lm_head =
      options.expert_lm_head == ExpertLmHead::kZeros ||
      (options.expert_lm_head == ExpertLmHead::kLayoutDefault && options.layout == CheckpointLayout::kLerobot);
  if (expert_lm_head) {
    PlannedTensor p;
    p.canonical = kExpertLmHeadName;
    p.disk_name = CheckpointTensorName(kExpertLmHeadName, options.layout);
    p.shape = {config.vocab_size, config.expert.width};
    p.bytes = static_cast<uint64_t>(ShapeNumel(p.shape)) * elem;
    p.kind = SourceKind::kZeros;
    if (src.weights != nullptr) {
      if (auto it = src.weights->find(kExpertLmHeadName); it != src.weights->end()) {
        if (it->second.shape() != p.shape || !IsFloat(it->second.dtype()) || !it->second.device().is_cpu()) {
          return absl::InvalidArgumentError(absl::StrCat(kExpertLmHeadName, ": expected a host float tensor ",
                                                         ShapeToString(p.shape), ", got ", it->second.DebugString()));
        }
        p.kind = SourceKind::kWeights;
        p.source = &it->second;
      }
    }
    plan.push_back(std::move(p));
  }
  return plan;
}

// Streams one planned tensor into `sink` in options.dtype.
class TensorStreamer {
 public:
  TensorStreamer(const WeightSource& src, DType dtype)
      : src_(src), dtype_(dtype), floats_(kStreamElems), converted_(kStreamElems * DTypeSize(dtype)) {}

  absl::Status Stream(const PlannedTensor& p, SafetensorsSink& sink) {
    const int64_t numel = ShapeNumel(p.shape);
    if (p.kind == SourceKind::kWeights && p.source->dtype() == dtype_) {
      return sink.Append(p.source->raw(), p.source->nbytes());
    }
    const size_t in_elem = p.kind == SourceKind::kWeights ? DTypeSize(p.source->dtype()) : 0;
    for (int64_t b = 0; b < numel; b += kStreamElems) {
      const int64_t n = std::min(kStreamElems, numel - b);
      switch (p.kind) {
        case SourceKind::kSynthetic:
          FillSyntheticValues(*src_.seed, p.canonical, p.init, b, n, floats_.data());
          break;
        case SourceKind::kWeights:
          ConvertToFloat(p.source->dtype(), static_cast<const char*>(p.source->raw()) + b * in_elem, floats_.data(),
                         static_cast<size_t>(n));
          break;
        case SourceKind::kZeros:
          std::fill(floats_.begin(), floats_.begin() + n, 0.0f);
          break;
      }
      if (dtype_ == DType::kF32) {
        BLURR_RETURN_IF_ERROR(sink.Append(floats_.data(), static_cast<size_t>(n) * sizeof(float)));
      } else {
        ConvertFromFloat(floats_.data(), dtype_, converted_.data(), static_cast<size_t>(n));
        BLURR_RETURN_IF_ERROR(sink.Append(converted_.data(), static_cast<size_t>(n) * DTypeSize(dtype_)));
      }
    }
    return absl::OkStatus();
  }

 private:
  const WeightSource& src_;
  DType dtype_;
  std::vector<float> floats_;
  std::vector<char> converted_;
};

absl::Status WriteShard(const std::string& path, const std::vector<const PlannedTensor*>& tensors,
                        const SafetensorsMetadata& metadata, TensorStreamer& streamer, DType dtype) {
  std::vector<SafetensorsTensorInfo> infos;
  infos.reserve(tensors.size());
  for (const PlannedTensor* p : tensors) infos.push_back({p->disk_name, dtype, p->shape});
  return WriteSafetensorsStreaming(path, infos, metadata,
                                   [&](size_t i, SafetensorsSink& sink) { return streamer.Stream(*tensors[i], sink); });
}

std::string PresetFor(const Pi0Config& config, const CheckpointWriteOptions& options) {
  if (!options.preset.empty()) return options.preset;
  const std::vector<std::string> presets = Pi0PresetNames();
  return std::find(presets.begin(), presets.end(), config.name) != presets.end() ? config.name : std::string("pi0");
}

absl::Status Write(const std::string& dir, const Pi0Config& config, const WeightSource& src,
                   const CheckpointWriteOptions& options) {
  BLURR_RETURN_IF_ERROR(config.Validate());
  if (!IsFloat(options.dtype)) {
    return absl::InvalidArgumentError(absl::StrCat("checkpoint dtype must be f32, bf16 or f16, got ", DTypeName(options.dtype)));
  }
  if (options.shard_bytes == 0) return absl::InvalidArgumentError("shard_bytes must be positive");
  const std::string preset = PresetFor(config, options);
  BLURR_RETURN_IF_ERROR(Pi0ConfigFromPreset(preset).status());
  const absl::string_view asset = options.norm_stats_asset_id;
  if (asset.empty() || asset == "." || asset == ".." || asset.find('/') != asset.npos) {
    return absl::InvalidArgumentError(absl::StrCat("bad norm stats asset id '", asset, "'"));
  }

  std::optional<NormStats> stats = options.norm_stats;
  if (!stats && src.seed && options.synthetic_norm_stats == SyntheticNormStats::kFromSeed) {
    stats = MakeSyntheticNormStats(*src.seed, std::clamp(options.synthetic_state_dim, 1, config.action_dim),
                                   std::clamp(options.synthetic_action_dim, 1, config.action_dim));
  }
  if (stats) BLURR_RETURN_IF_ERROR(ValidateNormStats(*stats));

  BLURR_ASSIGN_OR_RETURN(std::vector<PlannedTensor> plan, Plan(config, src, options));

  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec || !fs::is_directory(dir, ec)) {
    return absl::FailedPreconditionError(absl::StrCat("cannot create checkpoint directory ", dir));
  }

  // Shards: greedy in plan order.
  std::vector<std::vector<const PlannedTensor*>> shards(1);
  uint64_t shard_used = 0, total = 0;
  for (const PlannedTensor& p : plan) {
    if (!shards.back().empty() && shard_used + p.bytes > options.shard_bytes) {
      shards.emplace_back();
      shard_used = 0;
    }
    shards.back().push_back(&p);
    shard_used += p.bytes;
    total += p.bytes;
  }

  SafetensorsMetadata metadata = {{"format", "pt"},
                                  {"blurr.layout", std::string(CheckpointLayoutName(options.layout))},
                                  {"blurr.model", config.name}};
  if (src.seed) metadata["blurr.synthetic_seed"] = absl::StrCat(*src.seed);

  TensorStreamer streamer(src, options.dtype);
  std::vector<std::string> written;  // model file names
  if (shards.size() == 1) {
    written.push_back("model.safetensors");
    BLURR_RETURN_IF_ERROR(WriteShard((fs::path(dir) / written.back()).string(), shards[0], metadata, streamer, options.dtype));
  } else {
    json weight_map = json::object();
    for (size_t i = 0; i < shards.size(); ++i) {
      const std::string name = absl::StrFormat("model-%05d-of-%05d.safetensors", i + 1, shards.size());
      BLURR_RETURN_IF_ERROR(WriteShard((fs::path(dir) / name).string(), shards[i], metadata, streamer, options.dtype));
      for (const PlannedTensor* p : shards[i]) weight_map[p->disk_name] = name;
      written.push_back(name);
    }
    json index;
    index["metadata"] = {{"total_size", total}};
    index["weight_map"] = std::move(weight_map);
    written.push_back("model.safetensors.index.json");
    BLURR_RETURN_IF_ERROR(loader_internal::WriteStringToFile((fs::path(dir) / written.back()).string(), index.dump(2) + "\n"));
  }

  json cfg;
  cfg["blurr"] = Pi0ConfigToJson(config, preset);
  cfg["blurr_checkpoint"] = {{"layout", CheckpointLayoutName(options.layout)}, {"dtype", DTypeName(options.dtype)}};
  if (src.seed) cfg["blurr_checkpoint"]["synthetic_seed"] = *src.seed;
  BLURR_RETURN_IF_ERROR(loader_internal::WriteStringToFile((fs::path(dir) / "config.json").string(), cfg.dump(2) + "\n"));

  if (!options.tokenizer_model.empty()) {
    BLURR_RETURN_IF_ERROR(
        loader_internal::WriteStringToFile((fs::path(dir) / "tokenizer.model").string(), options.tokenizer_model));
  }
  if (stats) {
    const fs::path assets = fs::path(dir) / "assets" / std::string(asset);
    fs::create_directories(assets, ec);
    if (ec) return absl::FailedPreconditionError(absl::StrCat("cannot create ", assets.string()));
    BLURR_RETURN_IF_ERROR(loader_internal::WriteStringToFile((assets / "norm_stats.json").string(), NormStatsToJson(*stats)));
  }

  // Remove model files of an earlier checkpoint in this directory that would shadow or confuse ours.
  std::vector<fs::path> stale;
  for (fs::directory_iterator it(dir, ec), end; !ec && it != end; it.increment(ec)) {
    const std::string name = it->path().filename().string();
    const bool model_file = name == "model.safetensors" || name == "model.safetensors.index.json" || IsShardName(name);
    if (model_file && std::find(written.begin(), written.end(), name) == written.end()) stale.push_back(it->path());
  }
  for (const fs::path& p : stale) fs::remove(p, ec);
  return absl::OkStatus();
}

}  // namespace

absl::Status WriteSyntheticCheckpoint(const std::string& dir, const Pi0Config& config, uint64_t seed,
                                      const CheckpointWriteOptions& options) {
  WeightSource src;
  src.seed = seed;
  return Write(dir, config, src, options);
}

absl::Status WriteCheckpoint(const std::string& dir, const Pi0Config& config, const HostWeights& weights,
                             const CheckpointWriteOptions& options) {
  WeightSource src;
  src.weights = &weights;
  return Write(dir, config, src, options);
}

}  // namespace blurr
