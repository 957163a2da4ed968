// blurr-bench: Act latency of the pi0 engine for option sets, and the BLURR paper's ablation.
//
//   blurr-bench --synthetic pi0 --device cuda:0 --preset pi0,blurr --cameras 1,2,3
//   blurr-bench --synthetic pi0 --device cuda:0 --ablation --cameras 1 --json_out ablation.json
//   blurr-bench --synthetic pi0-tiny --device cpu --acts 3 --warmup 1 --json        (CI smoke)
//
// Each row is one InferenceOptions at one camera count: an episode is prepared, `--warmup` Acts run
// (the first one records the CUDA graphs), then `--acts` Acts are timed, each with fresh noise on the
// same observation (224×224 images for pi0; an instruction that fills the 48 text slots). Reported
// per row: median / p10 / p90 Act latency, the median of each stage (ActTimings: the backend's time
// marks between stages, CUDA events on a GPU), GFLOP per Act (the analytic count of what executed)
// and the achieved TFLOP/s, the backend's peak allocation and the card's memory in use, and the
// card's name.
//
// Act latency comes from CUDA events on a GPU (act_timer.h says exactly what they span) and from
// the host clock on the CPU; the host-clock span of the same call is reported beside it.
//
// --ablation measures, in one run, the rows of the BLURR paper's ablation in order, each adding one
// change to the row before: baseline (FP32, 10 steps, no prefix reuse, naive attention, no graphs)
// → +BF16 → +graphs → 6 steps → 4 steps → +prefix reuse → +fused attention → 1 step; then the pi0
// preset (all on, 10 steps). Speed-ups are against the baseline row.
//
// Precision: a backend computes in one activation dtype, so the benchmark keeps one backend and
// model per dtype it needs, creating them in turn (all rows of one dtype run together, FP32 first
// when the ablation asks for it; the previous model is freed before the next is built, so peak
// memory is one model's). Results are printed in row order. The host weights (one ModelSource: a
// checkpoint's mapped files, or synthetic weights generated once) are shared by every model. On the
// CPU reference, rows resolve to what it executes (FP32, no graphs, naive attention), as
// Engine::ResolveOptions does; the resolved options are printed with every row.
//
// A benchmark measures; nothing here passes or fails on a time. Exit status: 0, 2 for bad flags or
// inputs, 1 when the model fails.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "benchmarks/act_timer.h"
#include "engine/backend/backend.h"
#include "engine/core/logging.h"
#include "engine/core/random.h"
#include "engine/core/status.h"
#include "engine/loader/norm_stats.h"
#include "engine/model/inference_options.h"
#include "engine/model/pi0_model.h"
#include "engine/runtime/model_source.h"
#include "engine/tokenizer/tokenizer.h"
#include "nlohmann/json.hpp"
#include "tools/cli_flags.h"
#include "tools/image_io.h"
#include "tools/inference_option_flags.h"

ABSL_FLAG(std::string, checkpoint, "", "checkpoint directory (LeRobot / openpi layout)");
ABSL_FLAG(std::string, synthetic, "", "synthetic model preset instead of a checkpoint: pi0 or pi0-tiny");
ABSL_FLAG(uint64_t, seed, 0, "seed of the synthetic weights");
ABSL_FLAG(std::string, norm_stats_asset_id, "",
          "which assets/<id>/norm_stats.json to use when a checkpoint has several");
ABSL_FLAG(std::string, device, "cuda:0", "cpu, cuda or cuda:N");
ABSL_FLAG(std::vector<std::string>, preset, {"pi0"},
          "inference presets to measure, comma-separated: baseline, pi0, blurr");
ABSL_FLAG(std::vector<std::string>, cameras, {"1"}, "camera counts to measure, comma-separated (e.g. 1,2,3)");
ABSL_FLAG(std::vector<std::string>, batch, {"1"},
          "robots per model pass, comma-separated (e.g. 1,16): a row of B > 1 times Pi0Model::ActBatch over B "
          "episodes (latency per batch; acts/s counts every robot's chunk)");
ABSL_FLAG(bool, ablation, false, "measure the BLURR ablation rows (instead of --preset) at each camera count");
ABSL_FLAG(int, steps, 0, "Euler steps (0: the preset's)");
ABSL_FLAG(std::string, prefix_reuse, "", "none or per_act (default: the preset's)");
ABSL_FLAG(std::string, attention, "", "naive or fused (default: the preset's)");
ABSL_FLAG(std::string, precision, "", "fp32 or bf16 (default: the preset's)");
ABSL_FLAG(std::string, graphs, "", "off or on (default: the preset's)");
ABSL_FLAG(std::string, instruction_cache, "", "off or on (default: the preset's)");
ABSL_FLAG(int, acts, 200, "timed Acts per row");
ABSL_FLAG(int, warmup, 20, "untimed Acts per row before timing (the first records the CUDA graphs)");
ABSL_FLAG(double, row_time_limit_s, 0,
          "stop timing a row after this many seconds of timed Acts (0: no limit); the row reports how many ran");
ABSL_FLAG(std::string, instruction, "", "the instruction (default: generated to fill --text_tokens)");
ABSL_FLAG(int, text_tokens, 0,
          "prompt tokens of the generated instruction, BOS and \"\\n\" included (0: max_token_len, 48 for pi0)");
ABSL_FLAG(std::string, image_size, "", "WxH of the camera images (default: the model's S×S, 224x224 for pi0)");
ABSL_FLAG(uint64_t, noise_seed, 0, "seed of the per-Act noise");
ABSL_FLAG(bool, json, false, "print one JSON object instead of the table");
ABSL_FLAG(std::string, json_out, "", "also write the JSON object to this file");
ABSL_FLAG(bool, quiet, false, "log only warnings and errors");

namespace blurr {
namespace {

using nlohmann::json;

constexpr char kUsage[] =
    "blurr-bench: Act latency of the pi0 engine per option set, and the BLURR ablation.\n"
    "usage: blurr-bench (--checkpoint DIR | --synthetic PRESET) [--device cuda:0|cpu]\n"
    "                   [--preset pi0,blurr,... | --ablation] [--cameras 1,2,3] [--batch 1,16] [--acts 200]\n"
    "                   [--warmup 20]"
    "                   [--json | --json_out FILE]";

struct Failure {
  int code;
  absl::Status status;
};
Failure Usage(absl::Status s) { return Failure{2, std::move(s)}; }
Failure Usage(absl::string_view m) { return Failure{2, absl::InvalidArgumentError(m)}; }
Failure Internal(absl::Status s) { return Failure{1, std::move(s)}; }

// ---- rows ----------------------------------------------------------------------------------------

struct Row {
  std::string name;
  InferenceOptions requested;
  int cameras = 1;
  bool ablation = false;
  int batch = 1;  // episodes per model pass
};

struct Stats {
  double median = 0, p10 = 0, p90 = 0, mean = 0, min = 0, max = 0;
};

// Percentiles with linear interpolation between order statistics (numpy's default).
Stats Summarize(std::vector<double> v) {
  Stats s;
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  auto pct = [&](double q) {
    const double pos = q * static_cast<double>(v.size() - 1);
    const size_t lo = static_cast<size_t>(std::floor(pos));
    const size_t hi = std::min(lo + 1, v.size() - 1);
    return v[lo] + (pos - static_cast<double>(lo)) * (v[hi] - v[lo]);
  };
  s.median = pct(0.5);
  s.p10 = pct(0.1);
  s.p90 = pct(0.9);
  double sum = 0;
  for (double x : v) sum += x;
  s.mean = sum / static_cast<double>(v.size());
  s.min = v.front();
  s.max = v.back();
  return s;
}

json StatsJsonMs(const Stats& s) {
  return json{{"median", s.median * 1e3}, {"p10", s.p10 * 1e3}, {"p90", s.p90 * 1e3},
              {"mean", s.mean * 1e3},     {"min", s.min * 1e3}, {"max", s.max * 1e3}};
}

struct RowResult {
  InferenceOptions resolved;
  int acts = 0;
  Stats latency;                                           // the timer's (CUDA events on a GPU)
  Stats host_latency;                                      // host clock around the same call
  Stats preprocess, vision, prefix, denoise, postprocess;  // ActTimings
  double flops = 0;
  FlopCount flop_parts;
  WeightBytes weight_bytes;
  int prefix_tokens = 0;
  int text_tokens = 0;
  int64_t graph_kernels = -1;  // kernel launches per Act (per batch) in its CUDA graphs (-1: no graphs)
  // Host time of the row's first Act: what a cold start costs on top of a warm Act (the GEMM plans
  // and their timing, scratch growth and graph capture that earlier rows did not already do).
  double first_act_s = 0;
  size_t peak_alloc_bytes = 0;
  std::optional<size_t> device_used_bytes;
  double wall_s = 0;
};

// The roofline floor of a row's stages (flops.h Roofline: the H100's measured ceilings), as the
// stages are timed: the denoise stage holds the expert and the heads, and with
// prefix_reuse=none the prefix passes too.
struct StageFloors {
  double vision = 0, prefix = 0, denoise = 0;
  double total() const { return vision + prefix + denoise; }
};
StageFloors Floors(const RowResult& r) {
  const Roofline roof;
  StageFloors f;
  f.vision = roof.Floor(r.flop_parts.vision, r.weight_bytes.vision);
  const double prefix = roof.Floor(r.flop_parts.prefix, r.weight_bytes.prefix);
  const double expert = roof.Floor(r.flop_parts.expert + r.flop_parts.heads, r.weight_bytes.expert + r.weight_bytes.heads);
  if (r.resolved.prefix_reuse == PrefixReuse::kNone) {
    f.denoise = prefix + expert;
  } else {
    f.prefix = prefix;
    f.denoise = expert;
  }
  return f;
}

// The nine rows of the BLURR ablation, each adding one change to the one before.
std::vector<std::pair<std::string, InferenceOptions>> AblationRows() {
  std::vector<std::pair<std::string, InferenceOptions>> rows;
  InferenceOptions o;
  o.precision = Precision::kFp32;
  o.num_steps = 10;
  o.prefix_reuse = PrefixReuse::kNone;
  o.attention = AttentionImpl::kNaive;
  o.graphs = CudaGraphs::kOff;
  o.instruction_cache = InstructionCache::kOff;
  rows.emplace_back("baseline", o);
  o.precision = Precision::kBf16;
  rows.emplace_back("+bf16", o);
  o.graphs = CudaGraphs::kOn;
  rows.emplace_back("+graphs", o);
  o.num_steps = 6;
  rows.emplace_back("6 steps", o);
  o.num_steps = 4;
  rows.emplace_back("4 steps", o);
  o.prefix_reuse = PrefixReuse::kPerAct;
  rows.emplace_back("+prefix reuse", o);
  o.attention = AttentionImpl::kFused;
  rows.emplace_back("+fused attention", o);
  o.num_steps = 1;
  rows.emplace_back("1 step", o);
  rows.emplace_back("pi0 preset", InferenceOptionsFromPreset("pi0").value());
  return rows;
}

// The option overrides of the preset rows.
InferenceOptionFlags OptionFlags() {
  return InferenceOptionFlags{.steps = absl::GetFlag(FLAGS_steps),
                              .prefix_reuse = absl::GetFlag(FLAGS_prefix_reuse),
                              .attention = absl::GetFlag(FLAGS_attention),
                              .precision = absl::GetFlag(FLAGS_precision),
                              .graphs = absl::GetFlag(FLAGS_graphs),
                              .instruction_cache = absl::GetFlag(FLAGS_instruction_cache)};
}

// What `backend` executes for `o` (as Engine::ResolveOptions).
InferenceOptions Resolve(InferenceOptions o, const Backend& backend) {
  if (backend.activation_dtype() == DType::kF32) o.precision = Precision::kFp32;
  if (!backend.SupportsGraphs()) o.graphs = CudaGraphs::kOff;
  if (backend.device().is_cpu()) o.attention = AttentionImpl::kNaive;
  return o;
}

// The activation dtype a row needs on `device` (the CPU reference has only F32).
DType RowDType(const InferenceOptions& o, Device device) {
  if (device.is_cpu()) return DType::kF32;
  return o.precision == Precision::kBf16 ? DType::kBF16 : DType::kF32;
}

// An instruction whose prompt has at least `target` tokens (TokenizePi0Prompt cuts at max_len).
absl::StatusOr<std::string> MakeInstruction(const Tokenizer& tokenizer, int target, int max_len) {
  static constexpr const char* kWords[] = {
      "pick",    "up",       "the",    "red",    "block", "on",   "the",  "left", "and",   "place",
      "it",      "gently",   "inside", "the",    "blue",  "bowl", "next", "to",   "the",   "green",
      "cup",     "then",     "move",   "the",    "arm",   "back", "to",   "the",  "start", "position",
      "without", "touching", "the",    "yellow", "towel", "or",   "the",  "spoon"};
  std::string text;
  for (int i = 0; i < 8 * max_len; ++i) {
    if (!text.empty()) text += " ";
    text += kWords[i % (sizeof(kWords) / sizeof(kWords[0]))];
    BLURR_ASSIGN_OR_RETURN(TokenizedPrompt p, TokenizePi0Prompt(tokenizer, text, max_len));
    if (p.num_valid >= target) return text;
  }
  return absl::InternalError("could not build an instruction of the requested length");
}

struct Inputs {
  std::vector<RgbImage> images;  // one per camera slot (all slots; a row uses the first n)
  std::vector<float> state;      // normalized, padded
  TokenizedPrompt prompt;
  std::string instruction;
};

// One backend + model of one activation dtype.
struct ModelSlot {
  std::unique_ptr<Backend> backend;
  std::unique_ptr<Pi0Model> model;
};

absl::StatusOr<RowResult> RunRow(const Row& row, ModelSlot& slot, const Inputs& in, bench::ActTimer& timer,
                                 Device device, int acts, int warmup, double time_limit_s) {
  Pi0Model& m = *slot.model;
  const Pi0Config& c = m.config();
  RowResult r;
  r.resolved = Resolve(row.requested, *slot.backend);
  BLURR_RETURN_IF_ERROR(m.ReserveBatch(row.batch));
  // B robots with the same instruction and cameras, each with its own noise.
  std::vector<Pi0Episode> episodes;
  for (int b = 0; b < row.batch; ++b) {
    BLURR_ASSIGN_OR_RETURN(Pi0Episode episode, m.PrepareEpisode(in.prompt.ids, in.prompt.mask, r.resolved));
    episodes.push_back(std::move(episode));
  }
  std::vector<const Pi0Episode*> episode_ptrs;
  for (const Pi0Episode& e : episodes) episode_ptrs.push_back(&e);
  std::vector<CameraInput> cameras(c.max_cameras());
  for (int i = 0; i < row.cameras; ++i) {
    const RgbImage& im = in.images[i];
    cameras[i] = CameraInput{im.pixels.data(), im.width, im.height, true};
  }
  const size_t chunk = static_cast<size_t>(c.action_horizon) * c.action_dim;
  std::vector<float> noise(chunk * row.batch);
  Rng rng(absl::GetFlag(FLAGS_noise_seed));
  std::vector<ActRequest> requests;
  for (int b = 0; b < row.batch; ++b) {
    requests.push_back(ActRequest{cameras, in.state, absl::MakeConstSpan(noise).subspan(b * chunk, chunk)});
  }
  // One Act, or one batch: the single Act through Act (the path every caller of one robot takes).
  auto run = [&]() -> absl::StatusOr<ActResult> {
    if (row.batch == 1) return m.Act(episodes[0], requests[0]);
    BLURR_ASSIGN_OR_RETURN(std::vector<ActResult> all, m.ActBatch(episode_ptrs, requests));
    ActResult sum = all[0];
    for (size_t b = 1; b < all.size(); ++b) {
      sum.flops.vision += all[b].flops.vision;
      sum.flops.prefix += all[b].flops.prefix;
      sum.flops.expert += all[b].flops.expert;
      sum.flops.heads += all[b].flops.heads;
    }
    return sum;
  };
  for (int i = 0; i < warmup; ++i) {
    rng.FillNormal(noise.data(), noise.size(), 1.0f);
    const auto t0 = std::chrono::steady_clock::now();
    BLURR_ASSIGN_OR_RETURN(ActResult warm, run());
    if (i == 0) r.first_act_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    (void)warm;
  }
  std::vector<double> lat, host, pre, vis, pfx, den, post;
  const auto row_start = std::chrono::steady_clock::now();
  for (int i = 0; i < acts; ++i) {
    rng.FillNormal(noise.data(), noise.size(), 1.0f);
    BLURR_RETURN_IF_ERROR(timer.Start());
    const auto t0 = std::chrono::steady_clock::now();
    absl::StatusOr<ActResult> out = run();
    const auto t1 = std::chrono::steady_clock::now();
    BLURR_ASSIGN_OR_RETURN(double seconds, timer.Stop());
    if (!out.ok()) return out.status();
    lat.push_back(seconds);
    host.push_back(std::chrono::duration<double>(t1 - t0).count());
    const ActTimings& t = out->timings;
    pre.push_back(t.preprocess);
    vis.push_back(t.vision);
    pfx.push_back(t.prefix);
    den.push_back(t.denoise);
    post.push_back(t.postprocess);
    r.flops = out->flops.total();
    r.flop_parts = out->flops;
    // A batch reads each weight once, like one Act.
    r.weight_bytes =
        CountActWeightBytes(m.config(), out->work, r.resolved.precision == Precision::kFp32 ? 4.0 : 2.0);
    r.prefix_tokens = out->work.prefix_tokens;
    r.graph_kernels = out->graph_kernels;
    if (time_limit_s > 0 &&
        std::chrono::duration<double>(std::chrono::steady_clock::now() - row_start).count() > time_limit_s) {
      break;
    }
  }
  r.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - row_start).count();
  if (warmup == 0 && !host.empty()) r.first_act_s = host.front();  // no warm-up: the first timed Act
  r.acts = static_cast<int>(lat.size());
  r.latency = Summarize(lat);
  r.host_latency = Summarize(host);
  r.preprocess = Summarize(pre);
  r.vision = Summarize(vis);
  r.prefix = Summarize(pfx);
  r.denoise = Summarize(den);
  r.postprocess = Summarize(post);
  r.text_tokens = episodes[0].num_text_tokens;
  r.peak_alloc_bytes = slot.backend->MemoryStats().peak_bytes;
  r.device_used_bytes = bench::CudaDeviceMemoryUsed(device);
  return r;
}

std::optional<Failure> Run() {
  const bool json_only = absl::GetFlag(FLAGS_json);
  if (absl::GetFlag(FLAGS_quiet) || json_only) SetMinLogLevel(LogLevel::kWarning);
  if (absl::GetFlag(FLAGS_checkpoint).empty() == absl::GetFlag(FLAGS_synthetic).empty()) {
    return Usage("give exactly one of --checkpoint DIR or --synthetic PRESET");
  }
  absl::StatusOr<Device> device = ParseDevice(absl::GetFlag(FLAGS_device));
  if (!device.ok()) return Usage(device.status());
  const int acts = absl::GetFlag(FLAGS_acts);
  const int warmup = absl::GetFlag(FLAGS_warmup);
  if (acts < 1) return Usage("--acts must be at least 1");
  if (warmup < 0) return Usage("--warmup must be >= 0");
  const double time_limit = absl::GetFlag(FLAGS_row_time_limit_s);
  if (!(time_limit >= 0)) return Usage("--row_time_limit_s must be >= 0");
  std::vector<int> camera_counts;
  for (const std::string& s : absl::GetFlag(FLAGS_cameras)) {
    int n = 0;
    if (!absl::SimpleAtoi(s, &n) || n < 1) return Usage(absl::StrCat("--cameras: bad camera count '", s, "'"));
    camera_counts.push_back(n);
  }
  if (camera_counts.empty()) return Usage("--cameras needs at least one count");
  std::vector<int> batch_sizes;
  for (const std::string& s : absl::GetFlag(FLAGS_batch)) {
    int n = 0;
    if (!absl::SimpleAtoi(s, &n) || n < 1 || n > 256) return Usage(absl::StrCat("--batch: bad batch size '", s, "' (1..256)"));
    batch_sizes.push_back(n);
  }
  if (batch_sizes.empty()) return Usage("--batch needs at least one size");
  const bool ablation = absl::GetFlag(FLAGS_ablation);
  const InferenceOptionFlags option_flags = OptionFlags();
  if (ablation && option_flags.AnySet()) {
    return Usage("--ablation fixes every option of its rows; drop --steps/--precision/... overrides");
  }
  if (ablation && (batch_sizes.size() != 1 || batch_sizes[0] != 1)) {
    return Usage("--ablation measures single Acts; drop --batch");
  }
  std::vector<Row> rows;
  for (int n : camera_counts) {
    if (ablation) {
      for (auto& [name, o] : AblationRows()) rows.push_back(Row{name, o, n, true});
      continue;
    }
    for (const std::string& preset : absl::GetFlag(FLAGS_preset)) {
      absl::StatusOr<InferenceOptions> o = InferenceOptionsFromPreset(preset);
      if (!o.ok()) return Usage(o.status());
      if (absl::Status s = ApplyInferenceOptionFlags(option_flags, *o); !s.ok()) return Usage(s);
      for (int b : batch_sizes) rows.push_back(Row{b == 1 ? preset : absl::StrCat(preset, " x", b), *o, n, false, b});
    }
  }
  if (rows.empty()) return Usage("nothing to measure (--preset is empty)");
  int img_w = 0, img_h = 0;
  if (const std::string size = absl::GetFlag(FLAGS_image_size); !size.empty()) {
    std::vector<std::string> wh = absl::StrSplit(size, 'x');
    if (wh.size() != 2 || !absl::SimpleAtoi(wh[0], &img_w) || !absl::SimpleAtoi(wh[1], &img_h) || img_w <= 0 ||
        img_h <= 0 || img_w > 8192 || img_h > 8192) {
      return Usage("--image_size must be WxH, e.g. 640x480");
    }
  }

  // ---- weights, inputs ---------------------------------------------------------------------------
  const auto load_start = std::chrono::steady_clock::now();
  ModelSourceOptions source_options;
  source_options.checkpoint_dir = absl::GetFlag(FLAGS_checkpoint);
  source_options.synthetic_preset = absl::GetFlag(FLAGS_synthetic);
  source_options.synthetic_seed = absl::GetFlag(FLAGS_seed);
  source_options.load.norm_stats_asset_id = absl::GetFlag(FLAGS_norm_stats_asset_id);
  absl::StatusOr<std::shared_ptr<const ModelSource>> loaded = ModelSource::Load(source_options);
  if (!loaded.ok()) return Usage(loaded.status());
  const ModelSource& src = **loaded;
  const Pi0Config& c = src.config();
  const double load_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - load_start).count();
  for (int n : camera_counts) {
    if (n > c.max_cameras())
      return Usage(absl::StrCat("--cameras ", n, ": ", c.name, " has ", c.max_cameras(), " slots"));
  }
  Inputs in;
  const int target_tokens = absl::GetFlag(FLAGS_text_tokens) > 0 ? absl::GetFlag(FLAGS_text_tokens) : c.max_token_len;
  in.instruction = absl::GetFlag(FLAGS_instruction);
  if (in.instruction.empty()) {
    absl::StatusOr<std::string> text = MakeInstruction(src.tokenizer(), target_tokens, c.max_token_len);
    if (!text.ok()) return Internal(text.status());
    in.instruction = *text;
  }
  absl::StatusOr<TokenizedPrompt> prompt = TokenizePi0Prompt(src.tokenizer(), in.instruction, c.max_token_len);
  if (!prompt.ok()) return Usage(prompt.status());
  in.prompt = *prompt;
  if (img_w == 0) img_w = img_h = c.vision.image_size;
  for (int i = 0; i < c.max_cameras(); ++i) in.images.push_back(MakeSyntheticImage(img_w, img_h, 1000 + i));
  {
    std::vector<float> raw(src.robot_state_dim());
    for (size_t i = 0; i < raw.size(); ++i) raw[i] = 0.3f * std::sin(1.7f * static_cast<float>(i) + 0.4f);
    absl::StatusOr<std::vector<float>> state = NormalizeState(src.norm_stats(), raw, c.action_dim);
    if (!state.ok()) return Internal(state.status());
    in.state = *state;
  }
  absl::StatusOr<std::unique_ptr<bench::ActTimer>> timer = bench::ActTimer::Create(*device);
  if (!timer.ok()) return Internal(timer.status());

  // ---- measure, one dtype at a time (FP32 first, so the baseline runs before the rest) -----------
  std::vector<std::optional<RowResult>> results(rows.size());
  std::vector<DType> dtypes;
  for (const Row& row : rows) {
    const DType dt = RowDType(row.requested, *device);
    if (std::find(dtypes.begin(), dtypes.end(), dt) == dtypes.end()) dtypes.push_back(dt);
  }
  std::stable_sort(dtypes.begin(), dtypes.end(), [](DType a, DType b) { return a == DType::kF32 && b != DType::kF32; });
  std::string backend_name;
  std::map<std::string, double> model_create_s;
  for (DType dt : dtypes) {
    ModelSlot slot;
    const auto create_start = std::chrono::steady_clock::now();
    absl::StatusOr<std::unique_ptr<Backend>> backend = CreateBackend(*device, dt);
    if (!backend.ok()) return Internal(backend.status());
    slot.backend = *std::move(backend);
    absl::StatusOr<std::unique_ptr<Pi0Model>> model = Pi0Model::Create(c, src.weights(), slot.backend.get());
    if (!model.ok()) return Internal(model.status());
    slot.model = *std::move(model);
    backend_name = slot.backend->Name();
    model_create_s[std::string(DTypeName(dt))] =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - create_start).count();
    for (size_t i = 0; i < rows.size(); ++i) {
      if (RowDType(rows[i].requested, *device) != dt) continue;
      if (!json_only) {
        std::fprintf(stderr, "blurr-bench: measuring %s, %d camera(s) ...\n", rows[i].name.c_str(), rows[i].cameras);
      }
      absl::StatusOr<RowResult> r = RunRow(rows[i], slot, in, **timer, *device, acts, warmup, time_limit);
      if (!r.ok()) {
        return Internal(absl::Status(r.status().code(), absl::StrCat(rows[i].name, ", ", rows[i].cameras,
                                                                     " camera(s): ", r.status().message())));
      }
      results[i] = *std::move(r);
    }
    // The slot (model, then backend) is freed here, before the next dtype's is built.
  }

  // ---- report ------------------------------------------------------------------------------------
  const std::string card = bench::CudaDeviceName(*device).value_or(backend_name);
  auto baseline_of = [&](size_t i) -> const RowResult* {
    if (!rows[i].ablation) return nullptr;
    for (size_t j = 0; j < rows.size(); ++j) {
      if (rows[j].ablation && rows[j].cameras == rows[i].cameras && rows[j].name == "baseline") return &*results[j];
    }
    return nullptr;
  };
  json j;
  j["tool"] = "blurr-bench";
  j["model"] = src.identity();
  j["device"] = backend_name;
  j["card"] = card;
  j["timer"] = (*timer)->kind();
  j["acts"] = acts;
  j["warmup"] = warmup;
  j["row_time_limit_s"] = time_limit;
  j["instruction"] = in.instruction;
  j["prompt_tokens"] = in.prompt.num_valid;
  j["image_size"] = absl::StrCat(img_w, "x", img_h);
  j["ablation"] = ablation;
  j["weights_load_s"] = load_s;
  j["model_create_s"] = model_create_s;
  j["rows"] = json::array();
  for (size_t i = 0; i < rows.size(); ++i) {
    const RowResult& r = *results[i];
    json row;
    row["name"] = rows[i].name;
    row["cameras"] = rows[i].cameras;
    row["batch"] = rows[i].batch;
    row["acts_per_s"] = r.latency.median > 0 ? rows[i].batch / r.latency.median : 0.0;
    row["requested"] = rows[i].requested.ToString();
    row["options"] = r.resolved.ToString();
    row["acts"] = r.acts;
    row["latency_ms"] = StatsJsonMs(r.latency);
    row["host_latency_ms"] = StatsJsonMs(r.host_latency);
    row["stages_median_ms"] = json{{"preprocess", r.preprocess.median * 1e3},
                                   {"vision", r.vision.median * 1e3},
                                   {"prefix", r.prefix.median * 1e3},
                                   {"denoise", r.denoise.median * 1e3},
                                   {"postprocess", r.postprocess.median * 1e3}};
    row["gflop"] = r.flops / 1e9;
    row["gflop_parts"] = json{{"vision", r.flop_parts.vision / 1e9},
                              {"prefix", r.flop_parts.prefix / 1e9},
                              {"expert", r.flop_parts.expert / 1e9},
                              {"heads", r.flop_parts.heads / 1e9}};
    row["tflops"] = r.latency.median > 0 ? r.flops / r.latency.median / 1e12 : 0.0;
    {
      const StageFloors f = Floors(r);
      row["weight_gb"] = json{{"vision", r.weight_bytes.vision / 1e9},
                              {"prefix", r.weight_bytes.prefix / 1e9},
                              {"expert", r.weight_bytes.expert / 1e9},
                              {"heads", r.weight_bytes.heads / 1e9}};
      row["floor_ms"] = json{{"vision", f.vision * 1e3},
                             {"prefix", f.prefix * 1e3},
                             {"denoise", f.denoise * 1e3},
                             {"total", f.total() * 1e3}};
      row["floor_pct"] = r.latency.median > 0 ? 100.0 * f.total() / r.latency.median : 0.0;
    }
    row["prefix_tokens"] = r.prefix_tokens;
    row["text_tokens"] = r.text_tokens;
    row["graph_kernels"] = r.graph_kernels >= 0 ? json(r.graph_kernels) : json(nullptr);
    row["first_act_ms"] = r.first_act_s * 1e3;
    row["peak_alloc_bytes"] = r.peak_alloc_bytes;
    row["device_used_bytes"] = r.device_used_bytes ? json(*r.device_used_bytes) : json(nullptr);
    row["wall_s"] = r.wall_s;
    if (const RowResult* base = baseline_of(i); base != nullptr && r.latency.median > 0) {
      row["speedup_vs_baseline"] = base->latency.median / r.latency.median;
    }
    j["rows"].push_back(row);
  }
  if (const std::string path = absl::GetFlag(FLAGS_json_out); !path.empty()) {
    std::ofstream f(path);
    f << j.dump(2) << "\n";
    if (!f) return Internal(absl::UnavailableError(absl::StrCat("cannot write --json_out ", path)));
  }
  if (json_only) {
    std::printf("%s\n", j.dump().c_str());
    return std::nullopt;
  }
  std::printf("blurr-bench: %s on %s (card: %s); latency by %s; %d timed Acts/row after %d warm-up\n",
              src.identity().c_str(), backend_name.c_str(), card.c_str(), (*timer)->kind(), acts, warmup);
  std::printf("instruction: %d prompt tokens; images %dx%d\n", in.prompt.num_valid, img_w, img_h);
  std::printf("%-17s %4s %5s %5s %9s %9s %9s %7s %9s %8s %8s %8s %8s %8s %9s %7s\n", "row", "cams", "P", "acts",
              "median ms", "p10 ms", "p90 ms", "speedup", "GFLOP", "TFLOP/s", "peak GB", "vision", "prefix", "denoise",
              "floor ms", "%floor");
  for (size_t i = 0; i < rows.size(); ++i) {
    const RowResult& r = *results[i];
    const RowResult* base = baseline_of(i);
    const std::string speedup = base != nullptr && r.latency.median > 0
                                    ? absl::StrFormat("%.2fx", base->latency.median / r.latency.median)
                                    : "-";
    const StageFloors f = Floors(r);
    std::printf("%-17s %4d %5d %5d %9.3f %9.3f %9.3f %7s %9.2f %8.2f %8.3f %8.3f %8.3f %8.3f %9.3f %6.0f%%\n",
                rows[i].name.c_str(), rows[i].cameras, r.prefix_tokens, r.acts, r.latency.median * 1e3,
                r.latency.p10 * 1e3, r.latency.p90 * 1e3, speedup.c_str(), r.flops / 1e9,
                r.latency.median > 0 ? r.flops / r.latency.median / 1e12 : 0.0, r.peak_alloc_bytes / 1e9,
                r.vision.median * 1e3, r.prefix.median * 1e3, r.denoise.median * 1e3, f.total() * 1e3,
                r.latency.median > 0 ? 100.0 * f.total() / r.latency.median : 0.0);
  }
  std::printf(
      "stage medians in ms (the backend's marks between stages: CUDA events on a GPU; with prefix_reuse=none the prefix runs "
      "inside denoise); peak GB = the backend's peak allocation; floor = sum over stages of max(FLOPs / 790 "
      "TFLOP/s, weight bytes / 3.0 TB/s), %%floor = floor / median\n");
  for (size_t i = 0; i < rows.size(); ++i) {
    const RowResult& r = *results[i];
    const std::string extra =
        absl::StrCat(r.graph_kernels >= 0 ? absl::StrCat(", ", r.graph_kernels, " kernels per Act in graphs") : "",
                     absl::StrFormat(", first Act %.1f ms", r.first_act_s * 1e3),
                     rows[i].batch > 1 && r.latency.median > 0
                         ? absl::StrFormat(", %d robots per pass: %.1f Acts/s", rows[i].batch,
                                           rows[i].batch / r.latency.median)
                         : "");
    std::printf("  %-17s %d cam: %s%s\n", rows[i].name.c_str(), rows[i].cameras, r.resolved.ToString().c_str(),
                extra.c_str());
  }
  return std::nullopt;
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) {
  if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-bench", blurr::kUsage, "blurr_bench"); rc >= 0) return rc;
  if (std::optional<blurr::Failure> f = blurr::Run(); f.has_value()) {
    std::fprintf(stderr, "blurr-bench: %s\n", std::string(f->status.message()).c_str());
    return f->code;
  }
  return 0;
}
