#include "server/options_mapping.h"

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace blurr {

absl::StatusOr<InferenceOptions> InferenceOptionsFromProto(const v1::InferenceOptions& proto,
                                                           absl::string_view default_preset) {
  const std::string preset = proto.preset().empty() ? std::string(default_preset) : proto.preset();
  absl::StatusOr<InferenceOptions> base = InferenceOptionsFromPreset(preset);
  if (!base.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("options.preset '", preset, "' is unknown; use one of ",
                                                   absl::StrJoin(InferencePresetNames(), ", "),
                                                   " (or leave it empty for the server's default, ",
                                                   default_preset, ")"));
  }
  InferenceOptions o = *base;
  switch (proto.precision()) {
    case v1::PRECISION_UNSPECIFIED: break;
    case v1::PRECISION_FP32: o.precision = Precision::kFp32; break;
    case v1::PRECISION_BF16: o.precision = Precision::kBf16; break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("options.precision ", proto.precision(),
                                                     " is not a Precision value; use PRECISION_FP32 or PRECISION_BF16"));
  }
  if (proto.num_steps() != 0) {
    if (proto.num_steps() < 1 || proto.num_steps() > 50) {
      return absl::InvalidArgumentError(absl::StrCat("options.num_steps must be in 1..50 (0 = the preset's), got ",
                                                     proto.num_steps()));
    }
    o.num_steps = proto.num_steps();
  }
  switch (proto.prefix_reuse()) {
    case v1::PREFIX_REUSE_UNSPECIFIED: break;
    case v1::PREFIX_REUSE_NONE: o.prefix_reuse = PrefixReuse::kNone; break;
    case v1::PREFIX_REUSE_PER_ACT: o.prefix_reuse = PrefixReuse::kPerAct; break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("options.prefix_reuse ", proto.prefix_reuse(),
                                                     " is not a PrefixReuse value; use PREFIX_REUSE_NONE or "
                                                     "PREFIX_REUSE_PER_ACT"));
  }
  switch (proto.attention()) {
    case v1::ATTENTION_IMPL_UNSPECIFIED: break;
    case v1::ATTENTION_IMPL_NAIVE: o.attention = AttentionImpl::kNaive; break;
    case v1::ATTENTION_IMPL_FUSED: o.attention = AttentionImpl::kFused; break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("options.attention ", proto.attention(),
                                                     " is not an AttentionImpl value; use ATTENTION_IMPL_NAIVE or "
                                                     "ATTENTION_IMPL_FUSED"));
  }
  switch (proto.cuda_graphs()) {
    case v1::TOGGLE_UNSPECIFIED: break;
    case v1::TOGGLE_OFF: o.graphs = CudaGraphs::kOff; break;
    case v1::TOGGLE_ON: o.graphs = CudaGraphs::kOn; break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("options.cuda_graphs ", proto.cuda_graphs(), " is not a Toggle value; use TOGGLE_OFF or TOGGLE_ON"));
  }
  switch (proto.instruction_cache()) {
    case v1::TOGGLE_UNSPECIFIED: break;
    case v1::TOGGLE_OFF: o.instruction_cache = InstructionCache::kOff; break;
    case v1::TOGGLE_ON: o.instruction_cache = InstructionCache::kOn; break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("options.instruction_cache ", proto.instruction_cache(),
                                                     " is not a Toggle value; use TOGGLE_OFF or TOGGLE_ON"));
  }
  return o;
}

v1::InferenceOptions InferenceOptionsToProto(const InferenceOptions& options, absl::string_view preset) {
  v1::InferenceOptions p;
  p.set_preset(std::string(preset));
  switch (options.precision) {
    case Precision::kFp32: p.set_precision(v1::PRECISION_FP32); break;
    case Precision::kBf16: p.set_precision(v1::PRECISION_BF16); break;
  }
  p.set_num_steps(options.num_steps);
  switch (options.prefix_reuse) {
    case PrefixReuse::kNone: p.set_prefix_reuse(v1::PREFIX_REUSE_NONE); break;
    case PrefixReuse::kPerAct: p.set_prefix_reuse(v1::PREFIX_REUSE_PER_ACT); break;
  }
  switch (options.attention) {
    case AttentionImpl::kNaive: p.set_attention(v1::ATTENTION_IMPL_NAIVE); break;
    case AttentionImpl::kFused: p.set_attention(v1::ATTENTION_IMPL_FUSED); break;
  }
  switch (options.graphs) {
    case CudaGraphs::kOff: p.set_cuda_graphs(v1::TOGGLE_OFF); break;
    case CudaGraphs::kOn: p.set_cuda_graphs(v1::TOGGLE_ON); break;
  }
  switch (options.instruction_cache) {
    case InstructionCache::kOff: p.set_instruction_cache(v1::TOGGLE_OFF); break;
    case InstructionCache::kOn: p.set_instruction_cache(v1::TOGGLE_ON); break;
  }
  return p;
}

}  // namespace blurr
