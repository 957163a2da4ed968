// blurr-dump: runs the pi0 model on fixed inputs and writes what an independent reference needs to
// check it, layer by layer, into one safetensors file (tests/gpu/hf_reference_check.py reads it).
//
//   blurr-dump --checkpoint /tmp/ckpt --device cuda:0 --precision fp32 --cameras 2 --out dump.safetensors
//
// Inputs are fixed: the instruction (--instruction), images generated at the model's S×S (or
// --image files), a deterministic raw state (or --state), and explicit noise from --noise_seed.
// The model is driven directly (Pi0Model, not Engine), so everything stays in normalized space;
// its weights, tokenizer and norm stats come from a ModelSource, as Engine's do.
//
// Tensors written (F32 unless noted; N = filled camera slots, T = tokens per image, P = compacted
// prefix rows, C = LM width, L = LM depth, H = horizon, A = action dim):
//   prompt_ids      i32 [max_token_len]   tokenized prompt (openpi format: BOS, text, "\n", pad 0)
//   prompt_mask     u8  [max_token_len]
//   image_slots     i32 [N]               camera slot of each image (config camera order)
//   images              [N, 3, S, S]      preprocessed pixels in [-1, 1] (the CPU reference's
//                                         resize-with-pad of the uint8 images; identity for S×S)
//   image_tokens        [N·T, C]          projector output (Pi0Model::DebugImageTokens)
//   prefix_k, prefix_v  [L, P, NKV·HD]    per-layer prefix K (post-RoPE) and V (DebugPrefixKv);
//                                         rows = the compacted prefix [valid image rows; valid text rows]
//   raw_state           [robot state dim]
//   state               [A]               normalized, zero-padded state fed to the model
//   noise               [H, A]            x at t = 1
//   times               [num_steps]       t_k fed at each step of the full chunk
//   chunk_1step         [H, A]            a one-step Act: x1 = noise + (−1)·v(noise, t = 1)
//   velocity            [H, A]            v(noise, t = 1) = noise − chunk_1step
//   chunk               [H, A]            the num_steps Act (normalized space)
// Metadata: format, preset, options (resolved), precision, device, model, config (the "blurr" JSON
// block), instruction, cameras, prefix_tokens, noise_seed, and where the weights came from.
//
// Exit status: 0 on success, 2 for bad flags or inputs, 1 when the model fails.
#include <cmath>
#include <cstdio>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/backend/backend.h"
#include "engine/core/logging.h"
#include "engine/core/random.h"
#include "engine/core/status.h"
#include "engine/loader/norm_stats.h"
#include "engine/loader/pi0_config_json.h"
#include "engine/loader/safetensors.h"
#include "engine/model/inference_options.h"
#include "engine/model/pi0_model.h"
#include "engine/runtime/model_source.h"
#include "engine/tokenizer/tokenizer.h"
#include "tools/cli_flags.h"
#include "tools/image_io.h"
#include "tools/inference_option_flags.h"

ABSL_FLAG(std::string, checkpoint, "", "checkpoint directory (LeRobot / openpi layout)");
ABSL_FLAG(std::string, synthetic, "", "synthetic model preset instead of a checkpoint: pi0 or pi0-tiny");
ABSL_FLAG(uint64_t, seed, 0, "seed of the synthetic weights");
ABSL_FLAG(std::string, norm_stats_asset_id, "",
          "which assets/<id>/norm_stats.json to use when a checkpoint has several");
ABSL_FLAG(std::string, device, "cpu", "cpu, cuda or cuda:N");
ABSL_FLAG(std::string, precision, "fp32",
          "activation dtype of the backend: fp32 or bf16 (the CPU reference: fp32 only)");
ABSL_FLAG(int, cameras, 1, "camera slots to fill, from the first (the others are absent)");
ABSL_FLAG(std::vector<std::string>, image, {},
          "PNG/PPM files for the first slots, in order (the remaining filled slots get generated S×S images)");
ABSL_FLAG(std::string, instruction, "pick up the red block and put it in the blue bowl", "the language instruction");
ABSL_FLAG(std::string, state, "", "comma-separated raw robot state (default: a fixed deterministic state)");
ABSL_FLAG(uint64_t, noise_seed, 1234, "seed of the explicit noise x(t = 1)");
ABSL_FLAG(int, steps, 10, "Euler steps of the full chunk");
ABSL_FLAG(std::string, preset, "pi0", "inference preset the other options start from: baseline or pi0");
ABSL_FLAG(std::string, prefix_reuse, "", "none or per_act (default: the preset's)");
ABSL_FLAG(std::string, attention, "", "naive or fused (default: the preset's)");
ABSL_FLAG(std::string, graphs, "", "off or on (default: the preset's; always off on the CPU)");
ABSL_FLAG(std::string, out, "", "output safetensors file");
ABSL_FLAG(bool, quiet, false, "log only warnings and errors");

namespace blurr {
namespace {

constexpr char kUsage[] =
    "blurr-dump: run pi0 on fixed inputs and write every intermediate a reference check needs.\n"
    "usage: blurr-dump (--checkpoint DIR | --synthetic PRESET [--seed N]) --out FILE.safetensors\n"
    "                  [--device cpu|cuda:N] [--precision fp32|bf16] [--cameras N] [--steps N]";

// A usage error (exit 2) or a failure of the model (exit 1).
struct Failure {
  int code;
  absl::Status status;
};

int Report(const Failure& f) {
  std::fprintf(stderr, "blurr-dump: %s\n", std::string(f.status.message()).c_str());
  return f.code;
}

Failure Usage(absl::Status s) { return Failure{2, std::move(s)}; }
Failure Usage(absl::string_view message) { return Failure{2, absl::InvalidArgumentError(message)}; }
Failure Internal(absl::Status s) { return Failure{1, std::move(s)}; }

Tensor HostF32(Shape shape, const float* data) {
  Tensor t = Tensor::Host(DType::kF32, std::move(shape)).value();
  std::copy(data, data + t.numel(), t.data<float>());
  return t;
}

// openpi resize-with-pad of each image to S×S on the CPU reference backend, as the reference feeds it.
absl::StatusOr<Tensor> PreprocessOnCpu(const std::vector<RgbImage>& images, int image_size) {
  BLURR_ASSIGN_OR_RETURN(std::unique_ptr<Backend> cpu, CreateBackend(Device::Cpu(), DType::kF32));
  const int64_t n = static_cast<int64_t>(images.size());
  BLURR_ASSIGN_OR_RETURN(Tensor out, Tensor::Host(DType::kF32, {n, 3, image_size, image_size}));
  BLURR_ASSIGN_OR_RETURN(Tensor dev, cpu->Allocate(DType::kF32, {n, 3, image_size, image_size}));
  for (int64_t i = 0; i < n; ++i) {
    const RgbImage& im = images[i];
    BLURR_ASSIGN_OR_RETURN(Tensor raw, cpu->Allocate(DType::kU8, {im.height, im.width, 3}));
    BLURR_RETURN_IF_ERROR(cpu->CopyBytesFromHost(im.pixels.data(), raw));
    BLURR_RETURN_IF_ERROR(cpu->ResizeWithPad(raw, dev.Row(i)));
  }
  BLURR_RETURN_IF_ERROR(cpu->CopyToHost(dev, out));
  return out;
}

std::optional<Failure> Run() {
  if (absl::GetFlag(FLAGS_quiet)) SetMinLogLevel(LogLevel::kWarning);
  const std::string checkpoint_dir = absl::GetFlag(FLAGS_checkpoint);
  const std::string synthetic = absl::GetFlag(FLAGS_synthetic);
  if (checkpoint_dir.empty() == synthetic.empty()) {
    return Usage("give exactly one of --checkpoint DIR or --synthetic PRESET");
  }
  const std::string out_path = absl::GetFlag(FLAGS_out);
  if (out_path.empty()) return Usage("--out FILE is required");
  absl::StatusOr<Device> device = ParseDevice(absl::GetFlag(FLAGS_device));
  if (!device.ok()) return Usage(device.status());
  absl::StatusOr<Precision> precision = ParsePrecision(absl::GetFlag(FLAGS_precision));
  if (!precision.ok()) return Usage(precision.status());
  if (device->is_cpu() && *precision != Precision::kFp32) {
    return Usage("the CPU reference backend runs fp32 only (--precision fp32)");
  }
  absl::StatusOr<InferenceOptions> options = InferenceOptionsFromPreset(absl::GetFlag(FLAGS_preset));
  if (!options.ok()) return Usage(options.status());
  if (options->instruction_cache == InstructionCache::kOn) {
    return Usage("the instruction cache is BLURR's approximation, not pi0: use --preset pi0 or baseline");
  }
  // --precision and --steps always apply (defaults fp32 and 10); the others override the preset's.
  options->precision = *precision;
  options->num_steps = absl::GetFlag(FLAGS_steps);
  InferenceOptionFlags option_flags;
  option_flags.prefix_reuse = absl::GetFlag(FLAGS_prefix_reuse);
  option_flags.attention = absl::GetFlag(FLAGS_attention);
  option_flags.graphs = absl::GetFlag(FLAGS_graphs);
  if (absl::Status s = ApplyInferenceOptionFlags(option_flags, *options); !s.ok()) return Usage(s);
  if (device->is_cpu()) {  // what Engine::ResolveOptions does on the CPU reference
    options->graphs = CudaGraphs::kOff;
    options->attention = AttentionImpl::kNaive;
  }
  std::vector<float> raw_state;
  if (!ParseFloatList(absl::GetFlag(FLAGS_state), &raw_state)) {
    return Usage("--state must be comma-separated finite numbers");
  }
  std::vector<RgbImage> file_images;
  for (const std::string& path : absl::GetFlag(FLAGS_image)) {
    absl::StatusOr<RgbImage> image = ReadImageFile(path);
    if (!image.ok()) return Usage(image.status());
    file_images.push_back(*std::move(image));
  }

  ModelSourceOptions source_options;
  source_options.checkpoint_dir = checkpoint_dir;
  source_options.synthetic_preset = synthetic;
  source_options.synthetic_seed = absl::GetFlag(FLAGS_seed);
  source_options.load.norm_stats_asset_id = absl::GetFlag(FLAGS_norm_stats_asset_id);
  absl::StatusOr<std::shared_ptr<const ModelSource>> loaded = ModelSource::Load(source_options);
  if (!loaded.ok()) return Usage(loaded.status());
  const ModelSource& src = **loaded;
  const Pi0Config& c = src.config();
  const int n_cam = absl::GetFlag(FLAGS_cameras);
  if (n_cam < 1 || n_cam > c.max_cameras()) {
    return Usage(absl::StrCat("--cameras must be in [1, ", c.max_cameras(), "] for ", c.name));
  }
  if (static_cast<int>(file_images.size()) > n_cam) {
    return Usage(absl::StrCat("--image gives ", file_images.size(), " files for ", n_cam, " cameras"));
  }

  // ---- fixed inputs ------------------------------------------------------------------------------
  absl::StatusOr<TokenizedPrompt> prompt =
      TokenizePi0Prompt(src.tokenizer(), absl::GetFlag(FLAGS_instruction), c.max_token_len);
  if (!prompt.ok()) return Usage(prompt.status());
  const int state_dim = src.robot_state_dim();
  if (raw_state.empty()) {
    for (int i = 0; i < state_dim; ++i) raw_state.push_back(0.3f * std::sin(1.7f * static_cast<float>(i) + 0.4f));
  }
  if (static_cast<int>(raw_state.size()) != state_dim) {
    return Usage(absl::StrCat("--state must have ", state_dim, " values, got ", raw_state.size()));
  }
  absl::StatusOr<std::vector<float>> state = NormalizeState(src.norm_stats(), raw_state, c.action_dim);
  if (!state.ok()) return Usage(state.status());
  const int h = c.action_horizon;
  const int a = c.action_dim;
  std::vector<float> noise(static_cast<size_t>(h) * a);
  Rng(absl::GetFlag(FLAGS_noise_seed)).FillNormal(noise.data(), noise.size(), 1.0f);
  const int s_img = c.vision.image_size;
  std::vector<RgbImage> images = file_images;
  while (static_cast<int>(images.size()) < n_cam) {
    images.push_back(MakeSyntheticImage(s_img, s_img, 1000 + images.size()));
  }
  std::vector<CameraInput> cameras(c.max_cameras());
  std::vector<int32_t> slots;
  for (int i = 0; i < n_cam; ++i) {
    cameras[i] = CameraInput{images[i].pixels.data(), images[i].width, images[i].height, true};
    slots.push_back(i);
  }
  absl::StatusOr<Tensor> pixels = PreprocessOnCpu(images, s_img);
  if (!pixels.ok()) return Internal(pixels.status());

  // ---- the model ---------------------------------------------------------------------------------
  const DType dtype = *precision == Precision::kBf16 ? DType::kBF16 : DType::kF32;
  absl::StatusOr<std::unique_ptr<Backend>> backend = CreateBackend(*device, dtype);
  if (!backend.ok()) return Internal(backend.status());
  absl::StatusOr<std::unique_ptr<Pi0Model>> model = Pi0Model::Create(c, src.weights(), backend->get());
  if (!model.ok()) return Internal(model.status());
  Pi0Model& m = **model;
  const ActRequest request{cameras, *state, noise};

  InferenceOptions one_step = *options;
  one_step.num_steps = 1;
  absl::StatusOr<Pi0Episode> ep1 = m.PrepareEpisode(prompt->ids, prompt->mask, one_step);
  if (!ep1.ok()) return Internal(ep1.status());
  absl::StatusOr<ActResult> act1 = m.Act(*ep1, request);
  if (!act1.ok()) return Internal(act1.status());
  absl::StatusOr<Pi0Episode> ep = m.PrepareEpisode(prompt->ids, prompt->mask, *options);
  if (!ep.ok()) return Internal(ep.status());
  absl::StatusOr<ActResult> act = m.Act(*ep, request);
  if (!act.ok()) return Internal(act.status());

  // Hooks read the last Act's buffers: the full chunk's prefix (identical to the one-step Act's).
  absl::StatusOr<Tensor> image_tokens = m.DebugImageTokens();
  if (!image_tokens.ok()) return Internal(image_tokens.status());
  const GemmaConfig& g = c.llm;
  const int p = act->work.prefix_tokens;
  absl::StatusOr<Tensor> prefix_k = Tensor::Host(DType::kF32, {g.depth, p, g.kv_dim()});
  absl::StatusOr<Tensor> prefix_v = Tensor::Host(DType::kF32, {g.depth, p, g.kv_dim()});
  if (!prefix_k.ok() || !prefix_v.ok()) return Internal(absl::ResourceExhaustedError("host allocation failed"));
  for (int l = 0; l < g.depth; ++l) {
    for (int which = 0; which < 2; ++which) {
      absl::StatusOr<Tensor> kv = m.DebugPrefixKv(l, which);
      if (!kv.ok()) return Internal(kv.status());
      if (kv->shape() != Shape{p, g.kv_dim()}) {
        return Internal(
            absl::InternalError(absl::StrCat("DebugPrefixKv(", l, ") has shape ", ShapeToString(kv->shape()),
                                             ", expected [", p, ", ", g.kv_dim(), "]")));
      }
      const Tensor& dst = which == 0 ? *prefix_k : *prefix_v;
      std::copy(kv->data<float>(), kv->data<float>() + kv->numel(), dst.Row(l).data<float>());
    }
  }
  std::vector<float> velocity(noise.size());
  for (size_t i = 0; i < noise.size(); ++i) velocity[i] = noise[i] - act1->actions[i];

  // ---- write -------------------------------------------------------------------------------------
  Tensor ids = Tensor::Host(DType::kI32, {c.max_token_len}).value();
  std::copy(prompt->ids.begin(), prompt->ids.end(), ids.data<int32_t>());
  Tensor mask = Tensor::Host(DType::kU8, {c.max_token_len}).value();
  std::copy(prompt->mask.begin(), prompt->mask.end(), mask.data<uint8_t>());
  Tensor slot_t = Tensor::Host(DType::kI32, {n_cam}).value();
  std::copy(slots.begin(), slots.end(), slot_t.data<int32_t>());
  std::vector<std::pair<std::string, Tensor>> tensors = {
      {"prompt_ids", ids},
      {"prompt_mask", mask},
      {"image_slots", slot_t},
      {"images", *pixels},
      {"image_tokens", *image_tokens},
      {"prefix_k", *prefix_k},
      {"prefix_v", *prefix_v},
      {"raw_state", HostF32({static_cast<int64_t>(raw_state.size())}, raw_state.data())},
      {"state", HostF32({a}, state->data())},
      {"noise", HostF32({h, a}, noise.data())},
      {"times", HostF32({static_cast<int64_t>(ep->times.size())}, ep->times.data())},
      {"chunk_1step", HostF32({h, a}, act1->actions.data())},
      {"velocity", HostF32({h, a}, velocity.data())},
      {"chunk", HostF32({h, a}, act->actions.data())},
  };
  std::vector<std::string> camera_names(c.camera_names.begin(), c.camera_names.begin() + n_cam);
  SafetensorsMetadata meta = {
      {"format", "blurr-dump/1"},
      {"preset", absl::GetFlag(FLAGS_preset)},
      {"options", ep->options.ToString()},
      {"num_steps", absl::StrCat(ep->options.num_steps)},
      {"precision", std::string(PrecisionName(ep->options.precision))},
      {"device", (*backend)->Name()},
      {"device_arg", device->ToString()},
      {"model", src.identity()},
      {"config", Pi0ConfigToJson(c, c.name).dump()},
      {"weights", checkpoint_dir.empty() ? absl::StrCat("synthetic:", synthetic, ":", absl::GetFlag(FLAGS_seed))
                                         : absl::StrCat("checkpoint:", checkpoint_dir)},
      {"instruction", absl::GetFlag(FLAGS_instruction)},
      {"text_tokens", absl::StrCat(prompt->num_valid)},
      {"cameras", absl::StrJoin(camera_names, ",")},
      {"prefix_tokens", absl::StrCat(p)},
      {"noise_seed", absl::StrCat(absl::GetFlag(FLAGS_noise_seed))},
      {"velocity", "one-step Act at t = 1: velocity = noise - chunk_1step (x1 = x0 + dt*v, dt = -1)"},
  };
  if (absl::Status s = WriteSafetensors(out_path, tensors, meta); !s.ok()) return Internal(s);
  std::fprintf(stderr, "blurr-dump: wrote %s (%s, %s, %d cameras, %d prefix tokens, %d steps)\n", out_path.c_str(),
               (*backend)->Name().c_str(), ep->options.ToString().c_str(), n_cam, p, ep->options.num_steps);
  return std::nullopt;
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) {
  if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-dump", blurr::kUsage, "blurr_dump"); rc >= 0) return rc;
  if (std::optional<blurr::Failure> f = blurr::Run(); f.has_value()) return blurr::Report(*f);
  return 0;
}
