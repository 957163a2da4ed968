#include "engine/model/inference_options.h"

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace blurr {
namespace {

template <typename E>
absl::StatusOr<E> ParseEnum(absl::string_view what, absl::string_view text,
                            std::initializer_list<std::pair<absl::string_view, E>> table) {
  const std::string lower = absl::AsciiStrToLower(text);
  std::vector<std::string> names;
  for (const auto& [name, value] : table) {
    if (lower == name) return value;
    names.emplace_back(name);
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown ", what, " '", text, "' (expected one of ", absl::StrJoin(names, ", "), ")"));
}

}  // namespace

absl::Status InferenceOptions::Validate() const {
  if (num_steps < 1 || num_steps > 50) {
    return absl::InvalidArgumentError(absl::StrCat("num_steps must be in 1..50, got ", num_steps));
  }
  return absl::OkStatus();
}

std::string InferenceOptions::ToString() const {
  return absl::StrCat("precision=", PrecisionName(precision), " num_steps=", num_steps,
                      " prefix_reuse=", PrefixReuseName(prefix_reuse), " attention=", AttentionImplName(attention),
                      " graphs=", CudaGraphsName(graphs), " instruction_cache=", InstructionCacheName(instruction_cache));
}

std::vector<std::string> InferencePresetNames() { return {"baseline", "pi0", "blurr"}; }

absl::StatusOr<InferenceOptions> InferenceOptionsFromPreset(absl::string_view name) {
  if (name == "baseline") {
    return InferenceOptions{Precision::kFp32, 10, PrefixReuse::kNone, AttentionImpl::kNaive, CudaGraphs::kOff,
                            InstructionCache::kOff};
  }
  if (name == "pi0") {
    return InferenceOptions{Precision::kBf16, 10, PrefixReuse::kPerAct, AttentionImpl::kFused, CudaGraphs::kOn,
                            InstructionCache::kOff};
  }
  if (name == "blurr") {
    return InferenceOptions{Precision::kBf16, 1, PrefixReuse::kPerAct, AttentionImpl::kFused, CudaGraphs::kOn,
                            InstructionCache::kOn};
  }
  return absl::NotFoundError(absl::StrCat("unknown inference preset '", name, "' (known: ",
                                          absl::StrJoin(InferencePresetNames(), ", "), ")"));
}

absl::StatusOr<Precision> ParsePrecision(absl::string_view text) {
  return ParseEnum<Precision>("precision", text, {{"fp32", Precision::kFp32}, {"bf16", Precision::kBf16}});
}
absl::StatusOr<PrefixReuse> ParsePrefixReuse(absl::string_view text) {
  return ParseEnum<PrefixReuse>("prefix_reuse", text,
                                {{"none", PrefixReuse::kNone}, {"per_act", PrefixReuse::kPerAct}});
}
absl::StatusOr<AttentionImpl> ParseAttentionImpl(absl::string_view text) {
  return ParseEnum<AttentionImpl>("attention", text,
                                  {{"naive", AttentionImpl::kNaive}, {"fused", AttentionImpl::kFused}});
}
absl::StatusOr<CudaGraphs> ParseCudaGraphs(absl::string_view text) {
  return ParseEnum<CudaGraphs>("graphs", text, {{"off", CudaGraphs::kOff}, {"on", CudaGraphs::kOn}});
}
absl::StatusOr<InstructionCache> ParseInstructionCache(absl::string_view text) {
  return ParseEnum<InstructionCache>("instruction_cache", text,
                                     {{"off", InstructionCache::kOff}, {"on", InstructionCache::kOn}});
}

absl::string_view PrecisionName(Precision p) {
  switch (p) {
    case Precision::kFp32: return "fp32";
    case Precision::kBf16: return "bf16";
  }
  return "?";
}
absl::string_view PrefixReuseName(PrefixReuse p) {
  switch (p) {
    case PrefixReuse::kNone: return "none";
    case PrefixReuse::kPerAct: return "per_act";
  }
  return "?";
}
absl::string_view AttentionImplName(AttentionImpl a) {
  switch (a) {
    case AttentionImpl::kNaive: return "naive";
    case AttentionImpl::kFused: return "fused";
  }
  return "?";
}
absl::string_view CudaGraphsName(CudaGraphs g) {
  switch (g) {
    case CudaGraphs::kOff: return "off";
    case CudaGraphs::kOn: return "on";
  }
  return "?";
}
absl::string_view InstructionCacheName(InstructionCache c) {
  switch (c) {
    case InstructionCache::kOff: return "off";
    case InstructionCache::kOn: return "on";
  }
  return "?";
}

}  // namespace blurr
