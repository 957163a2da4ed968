// blurr-make-checkpoint: writes a deterministic synthetic pi0 checkpoint directory that
// LoadCheckpoint reads back (model.safetensors or shards + index, config.json, tokenizer.model,
// assets/synthetic/norm_stats.json).
//
//   blurr-make-checkpoint --preset pi0-tiny --seed 1 --layout lerobot --dtype bf16 --out /tmp/ckpt
//   blurr-make-checkpoint --preset pi0 --layers 1 --out /tmp/pi0-1layer      (full widths, 1 layer)
//
// Exit status: 0 on success, 2 for bad flags, 1 when writing fails.
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/reflection.h"
#include "absl/flags/usage.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "engine/core/dtype.h"
#include "engine/loader/checkpoint.h"
#include "engine/loader/checkpoint_writer.h"
#include "engine/model/pi0_config.h"
#if defined(BLURR_HAVE_BUNDLED_TOKENIZER)
#include "engine/tokenizer/bundled_model.h"
#endif

ABSL_FLAG(std::string, preset, "pi0-tiny", "model geometry: pi0 or pi0-tiny");
ABSL_FLAG(uint64_t, seed, 0, "seed of the synthetic weights and norm stats");
ABSL_FLAG(std::string, layout, "lerobot", "tensor layout: openpi (lerobot/pi0_base) or lerobot (lerobot/pi0)");
ABSL_FLAG(std::string, dtype, "bf16", "on-disk dtype: bf16, f32 or f16");
ABSL_FLAG(std::string, out, "", "output directory (created if missing)");
ABSL_FLAG(int32_t, layers, 0, "if > 0, the depth of the LM, the action expert and the vision tower");
ABSL_FLAG(uint64_t, shard_bytes, blurr::kDefaultShardBytes,
          "tensor bytes per shard; larger checkpoints are sharded with model.safetensors.index.json");
ABSL_FLAG(int64_t, vocab, 1024,
          "vocabulary size (embedding rows); must match the tokenizer written (the bundled one has 1024)");
ABSL_FLAG(std::string, tokenizer_model, "",
          "SentencePiece .model file to write as tokenizer.model (default: the bundled BLURR tokenizer)");

namespace {

[[noreturn]] void UsageError(absl::string_view message) {
  std::fprintf(stderr, "blurr-make-checkpoint: %s\n(run with --help for the flags)\n", std::string(message).c_str());
  std::exit(2);
}

// absl::ParseCommandLine exits with status 1 on an unknown flag or a bad value; check those first
// so that bad flags exit with 2 and say why.
void PrecheckFlags(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    absl::string_view arg = argv[i];
    if (arg == "--") break;
    if (!absl::StartsWith(arg, "-")) UsageError(absl::StrCat("unexpected argument '", arg, "'"));
    arg.remove_prefix(absl::StartsWith(arg, "--") ? 2 : 1);
    const size_t eq = arg.find('=');
    const absl::string_view name = arg.substr(0, eq);
    absl::CommandLineFlag* flag = absl::FindCommandLineFlag(name);
    if (flag == nullptr && absl::StartsWith(name, "no")) {
      absl::CommandLineFlag* negated = absl::FindCommandLineFlag(name.substr(2));
      if (negated != nullptr && negated->IsOfType<bool>() && eq == absl::string_view::npos) continue;
    }
    if (flag == nullptr) UsageError(absl::StrCat("unknown flag --", name));
    if (flag->IsOfType<bool>() && eq == absl::string_view::npos) continue;
    std::string value;
    if (eq != absl::string_view::npos) {
      value = std::string(arg.substr(eq + 1));
    } else if (i + 1 < argc) {
      value = argv[++i];
    } else {
      UsageError(absl::StrCat("flag --", name, " needs a value"));
    }
    std::string error;
    if (!flag->ParseFrom(value, &error)) UsageError(absl::StrCat("bad value '", value, "' for --", name, ": ", error));
  }
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "writes a synthetic pi0 checkpoint: blurr-make-checkpoint --preset pi0-tiny --seed 1 --out DIR");
  PrecheckFlags(argc, argv);
  absl::ParseCommandLine(argc, argv);

  const std::string out = absl::GetFlag(FLAGS_out);
  if (out.empty()) UsageError("--out is required");
  absl::StatusOr<blurr::Pi0Config> config = blurr::Pi0ConfigFromPreset(absl::GetFlag(FLAGS_preset));
  if (!config.ok()) UsageError(config.status().message());
  absl::StatusOr<blurr::CheckpointLayout> layout = blurr::ParseCheckpointLayout(absl::GetFlag(FLAGS_layout));
  if (!layout.ok()) UsageError(layout.status().message());
  absl::StatusOr<blurr::DType> dtype = blurr::ParseDType(absl::GetFlag(FLAGS_dtype));
  if (!dtype.ok() || !(*dtype == blurr::DType::kF32 || *dtype == blurr::DType::kBF16 || *dtype == blurr::DType::kF16)) {
    UsageError(absl::StrCat("--dtype must be bf16, f32 or f16, got '", absl::GetFlag(FLAGS_dtype), "'"));
  }
  const int layers = absl::GetFlag(FLAGS_layers);
  if (layers < 0 || layers > 1000) UsageError(absl::StrCat("--layers must be in [0, 1000], got ", layers));
  if (layers > 0) {
    config->llm.depth = layers;
    config->expert.depth = layers;
    config->vision.depth = layers;
  }
  const int64_t vocab = absl::GetFlag(FLAGS_vocab);
  if (vocab <= 0 || vocab > (int64_t{1} << 24)) UsageError(absl::StrCat("--vocab must be in [1, 2^24], got ", vocab));
  config->vocab_size = vocab;
  if (absl::GetFlag(FLAGS_shard_bytes) == 0) UsageError("--shard_bytes must be positive");
  if (absl::Status s = config->Validate(); !s.ok()) UsageError(s.message());

  blurr::CheckpointWriteOptions options;
  options.layout = *layout;
  options.dtype = *dtype;
  options.shard_bytes = absl::GetFlag(FLAGS_shard_bytes);
  options.preset = absl::GetFlag(FLAGS_preset);
  const std::string tokenizer_path = absl::GetFlag(FLAGS_tokenizer_model);
  if (!tokenizer_path.empty()) {
    std::ifstream in(tokenizer_path, std::ios::binary);
    std::stringstream bytes;
    bytes << in.rdbuf();
    if (!in || bytes.str().empty()) UsageError(absl::StrCat("--tokenizer_model: cannot read '", tokenizer_path, "'"));
    options.tokenizer_model = bytes.str();
  } else {
#if defined(BLURR_HAVE_BUNDLED_TOKENIZER)
    options.tokenizer_model = std::string(blurr::BundledTokenizerModel());
    if (vocab != blurr::BundledTokenizerVocabSize()) {
      std::fprintf(stderr, "blurr-make-checkpoint: warning: --vocab %lld differs from the bundled tokenizer's %d pieces\n",
                   static_cast<long long>(vocab), blurr::BundledTokenizerVocabSize());
    }
#else
    std::fprintf(stderr, "blurr-make-checkpoint: warning: no bundled tokenizer in this build and no "
                         "--tokenizer_model; writing no tokenizer.model\n");
#endif
  }

  if (absl::Status s = blurr::WriteSyntheticCheckpoint(out, *config, absl::GetFlag(FLAGS_seed), options); !s.ok()) {
    std::fprintf(stderr, "blurr-make-checkpoint: %s\n", std::string(s.message()).c_str());
    return 1;
  }
  std::printf("wrote %s checkpoint (%s layout, %s, seed %llu, %d layers) to %s\n", config->name.c_str(),
              std::string(blurr::CheckpointLayoutName(*layout)).c_str(), std::string(blurr::DTypeName(*dtype)).c_str(),
              static_cast<unsigned long long>(absl::GetFlag(FLAGS_seed)), config->llm.depth, out.c_str());
  return 0;
}
