// The BLURR inference knobs (design.md section 4): every option really changes what executes, so
// the speed/accuracy trade-off of each can be measured. Options are per episode.
#pragma once

#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/backend/backend.h"

namespace blurr {

enum class Precision : uint8_t { kFp32, kBf16 };
enum class PrefixReuse : uint8_t {
  kNone,    // the naive baseline: the whole prefix is recomputed jointly with the suffix at every step
  kPerAct,  // prefix K/V computed once per Act and read by every flow step
};
enum class CudaGraphs : uint8_t { kOff, kOn };
enum class InstructionCache : uint8_t {
  kOff,  // exact pi0: the instruction attends to the images; only exactly reusable state is cached
  kOn,   // BLURR: prefix laid out [instruction; images], the instruction attends only to itself, and
         // its per-layer K/V is computed once per episode (an approximation, measured, never hidden)
};

struct InferenceOptions {
  Precision precision = Precision::kBf16;
  int num_steps = 10;  // Euler flow-matching steps, 1..50
  PrefixReuse prefix_reuse = PrefixReuse::kPerAct;
  AttentionImpl attention = AttentionImpl::kFused;
  CudaGraphs graphs = CudaGraphs::kOn;
  InstructionCache instruction_cache = InstructionCache::kOff;

  absl::Status Validate() const;
  // "precision=bf16 num_steps=10 prefix_reuse=per_act attention=fused graphs=on instruction_cache=off"
  std::string ToString() const;
  friend bool operator==(const InferenceOptions&, const InferenceOptions&) = default;
};

// The exact shortcuts of pi0-spec.md section 2.7. All on by default: each is exact, and each can be
// switched off so tests can prove it equal to the plain computation (and FLOPs can be compared).
struct ExactShortcuts {
  bool compact_prefix = true;          // drop absent/masked cameras and text padding from the prefix
  bool kv_only_last_prefix_layer = true;  // last prefix layer computes only K and V
  bool cache_state_kv = true;          // the state token runs in the first step only; later steps reuse its K/V
  bool precompute_time_proj = true;    // time_emb(t_k)·W_τᵀ + b computed once per episode per step k
  friend bool operator==(const ExactShortcuts&, const ExactShortcuts&) = default;
};

// "baseline", "pi0", "blurr" (design.md section 4).
std::vector<std::string> InferencePresetNames();
absl::StatusOr<InferenceOptions> InferenceOptionsFromPreset(absl::string_view name);

// Each option's text form, for flags and the wire: fp32|bf16, none|per_act, naive|fused, off|on.
absl::StatusOr<Precision> ParsePrecision(absl::string_view text);
absl::StatusOr<PrefixReuse> ParsePrefixReuse(absl::string_view text);
absl::StatusOr<AttentionImpl> ParseAttentionImpl(absl::string_view text);
absl::StatusOr<CudaGraphs> ParseCudaGraphs(absl::string_view text);
absl::StatusOr<InstructionCache> ParseInstructionCache(absl::string_view text);
absl::string_view PrecisionName(Precision p);
absl::string_view PrefixReuseName(PrefixReuse p);
absl::string_view AttentionImplName(AttentionImpl a);
absl::string_view CudaGraphsName(CudaGraphs g);
absl::string_view InstructionCacheName(InstructionCache c);

}  // namespace blurr
