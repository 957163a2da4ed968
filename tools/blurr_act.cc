// blurr-act: runs Acts in-process, without the server — the quickest way to check a checkpoint,
// an option set or a machine.
//
//   blurr-act --synthetic pi0-tiny --seed 7 --instruction "put the spoon on the towel"
//   blurr-act --checkpoint /models/pi0 --device cuda:0 --image base_0_rgb=frame.png --repeat 20 --json
//
// Prints the action chunk (robot units) and per-stage timings; --json prints one JSON object.
// Bad arguments or files: a message on stderr and exit code 2.
#include <algorithm>
#include <cstdio>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "engine/core/logging.h"
#include "engine/runtime/engine.h"
#include "nlohmann/json.hpp"
#include "tools/cli_flags.h"
#include "tools/image_io.h"
#include "tools/inference_option_flags.h"

ABSL_FLAG(std::string, checkpoint, "", "checkpoint directory (LeRobot / openpi layout)");
ABSL_FLAG(std::string, synthetic, "", "synthetic model preset instead of a checkpoint: pi0 or pi0-tiny");
ABSL_FLAG(uint64_t, seed, 0, "seed of the synthetic weights");
ABSL_FLAG(std::string, norm_stats_asset_id, "", "which assets/<id>/norm_stats.json to use when a checkpoint has several");
ABSL_FLAG(std::string, device, "cpu", "cpu, cuda or cuda:N");
ABSL_FLAG(std::string, instruction, "pick up the red block", "the language instruction");
ABSL_FLAG(std::vector<std::string>, image, {},
          "camera=path of a PNG or PPM file, repeatable as a comma list (e.g. base_0_rgb=a.png,left_wrist_0_rgb=b.ppm)");
ABSL_FLAG(std::vector<std::string>, generate, {},
          "cameras to fill with a generated test image (default: the first camera when no --image is given)");
ABSL_FLAG(std::string, generated_size, "320x240", "WxH of generated images");
ABSL_FLAG(std::string, state, "", "comma-separated raw robot state (default: zeros)");
ABSL_FLAG(uint64_t, noise_seed, 0, "seed of the episode's noise RNG");
ABSL_FLAG(std::string, preset, "pi0", "inference preset: baseline, pi0 or blurr");
ABSL_FLAG(int, steps, 0, "Euler steps (0: the preset's)");
ABSL_FLAG(std::string, prefix_reuse, "", "none or per_act (default: the preset's)");
ABSL_FLAG(std::string, attention, "", "naive or fused (default: the preset's)");
ABSL_FLAG(std::string, precision, "", "fp32 or bf16 (default: the preset's)");
ABSL_FLAG(std::string, graphs, "", "off or on (default: the preset's)");
ABSL_FLAG(std::string, instruction_cache, "", "off or on (default: the preset's)");
ABSL_FLAG(int, repeat, 1, "number of Acts (the same observation, fresh noise each time)");
ABSL_FLAG(bool, json, false, "print one JSON object instead of text");
ABSL_FLAG(bool, quiet, false, "log only warnings and errors");

namespace blurr {
namespace {

constexpr char kUsage[] =
    "blurr-act: run pi0 Acts in-process.\n"
    "usage: blurr-act (--checkpoint DIR | --synthetic PRESET [--seed N]) [--instruction TEXT]\n"
    "                 [--image CAM=FILE,...] [--state v,v,...] [--repeat N] [--device cpu|cuda:N] [--json]";

int Fail(const absl::Status& status) {
  std::fprintf(stderr, "blurr-act: %s\n", std::string(status.message()).c_str());
  return 2;
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0.0 : v[v.size() / 2];
}

int Run() {
  if (absl::GetFlag(FLAGS_quiet) || absl::GetFlag(FLAGS_json)) SetMinLogLevel(LogLevel::kWarning);
  EngineOptions eo;
  eo.checkpoint_dir = absl::GetFlag(FLAGS_checkpoint);
  eo.synthetic_preset = absl::GetFlag(FLAGS_synthetic);
  eo.synthetic_seed = absl::GetFlag(FLAGS_seed);
  eo.load.norm_stats_asset_id = absl::GetFlag(FLAGS_norm_stats_asset_id);
  if (eo.checkpoint_dir.empty() == eo.synthetic_preset.empty()) {
    return Fail(absl::InvalidArgumentError("give exactly one of --checkpoint DIR or --synthetic PRESET"));
  }
  auto device = ParseDevice(absl::GetFlag(FLAGS_device));
  if (!device.ok()) return Fail(device.status());
  eo.device = *device;
  auto options = InferenceOptionsFromPreset(absl::GetFlag(FLAGS_preset));
  if (!options.ok()) return Fail(options.status());
  const InferenceOptionFlags option_flags{.steps = absl::GetFlag(FLAGS_steps),
                                          .prefix_reuse = absl::GetFlag(FLAGS_prefix_reuse),
                                          .attention = absl::GetFlag(FLAGS_attention),
                                          .precision = absl::GetFlag(FLAGS_precision),
                                          .graphs = absl::GetFlag(FLAGS_graphs),
                                          .instruction_cache = absl::GetFlag(FLAGS_instruction_cache)};
  if (auto s = ApplyInferenceOptionFlags(option_flags, *options); !s.ok()) return Fail(s);
  eo.precisions = {options->precision};  // load only the weights this run uses (GPU)
  const int repeat = absl::GetFlag(FLAGS_repeat);
  if (repeat < 1) return Fail(absl::InvalidArgumentError("--repeat must be at least 1"));
  std::vector<float> state;
  if (!ParseFloatList(absl::GetFlag(FLAGS_state), &state)) {
    return Fail(absl::InvalidArgumentError("--state must be comma-separated finite numbers"));
  }

  // Images: files first (fail before the model loads), generated ones once the cameras are known.
  std::vector<std::pair<std::string, RgbImage>> images;
  for (const std::string& item : absl::GetFlag(FLAGS_image)) {
    std::vector<std::string> parts = absl::StrSplit(item, absl::MaxSplits('=', 1));
    if (parts.size() != 2 || parts[0].empty() || parts[1].empty()) {
      return Fail(absl::InvalidArgumentError(absl::StrCat("--image expects CAMERA=FILE, got '", item, "'")));
    }
    auto image = ReadImageFile(parts[1]);
    if (!image.ok()) return Fail(image.status());
    images.emplace_back(parts[0], *std::move(image));
  }
  int gen_w = 0, gen_h = 0;
  {
    std::vector<std::string> wh = absl::StrSplit(absl::GetFlag(FLAGS_generated_size), 'x');
    if (wh.size() != 2 || !absl::SimpleAtoi(wh[0], &gen_w) || !absl::SimpleAtoi(wh[1], &gen_h) || gen_w <= 0 ||
        gen_h <= 0 || gen_w > 8192 || gen_h > 8192) {
      return Fail(absl::InvalidArgumentError("--generated_size must be WxH, e.g. 320x240"));
    }
  }

  auto engine = Engine::Create(eo);
  if (!engine.ok()) return Fail(engine.status());
  Engine& e = **engine;
  const Pi0Config& c = e.config();
  std::vector<std::string> generate = absl::GetFlag(FLAGS_generate);
  if (generate.empty() && images.empty()) generate.push_back(c.camera_names[0]);
  for (size_t i = 0; i < generate.size(); ++i) {
    images.emplace_back(generate[i], MakeSyntheticImage(gen_w, gen_h, 1000 + i));
  }
  if (state.empty()) state.assign(e.robot_state_dim(), 0.0f);

  auto episode = e.StartEpisode(absl::GetFlag(FLAGS_instruction), *options, absl::GetFlag(FLAGS_noise_seed));
  if (!episode.ok()) return Fail(episode.status());
  Observation obs;
  for (const auto& [camera, image] : images) {
    obs.images.push_back(NamedImage{camera, image.width, image.height, image.pixels.data()});
  }
  obs.state = state;

  std::vector<ActOutput> outs;
  for (int i = 0; i < repeat; ++i) {
    auto out = e.Act(**episode, obs);
    if (!out.ok()) return Fail(out.status());
    outs.push_back(*std::move(out));
  }
  const ActOutput& last = outs.back();
  std::vector<double> totals;
  for (const ActOutput& o : outs) totals.push_back(o.timings.total);
  const InferenceOptions& resolved = (*episode)->model.options;

  if (absl::GetFlag(FLAGS_json)) {
    nlohmann::json j;
    j["model"] = e.model_identity();
    j["device"] = e.backend().Name();
    j["options"] = resolved.ToString();
    j["instruction"] = (*episode)->instruction;
    j["horizon"] = last.horizon;
    j["action_dim"] = last.action_dim;
    j["actions"] = last.actions;
    j["acts"] = repeat;
    j["prefix_tokens"] = last.work.prefix_tokens;
    j["gflop_per_act"] = last.flops.total() / 1e9;
    auto& t = j["timings_s"];
    t["preprocess"] = last.timings.preprocess;
    t["vision"] = last.timings.vision;
    t["prefix"] = last.timings.prefix;
    t["denoise"] = last.timings.denoise;
    t["postprocess"] = last.timings.postprocess;
    t["total"] = last.timings.total;
    t["total_median"] = Median(totals);
    std::printf("%s\n", j.dump().c_str());
    return 0;
  }
  std::printf("model:       %s\n", e.model_identity().c_str());
  std::printf("device:      %s\n", e.backend().Name().c_str());
  std::printf("options:     %s\n", resolved.ToString().c_str());
  std::printf("instruction: \"%s\" (%d tokens)\n", (*episode)->instruction.c_str(), (*episode)->prompt.num_valid);
  std::printf("prefix:      %d tokens (%d images)\n", last.work.prefix_tokens, last.work.num_images);
  std::printf("chunk:       %d x %d (robot units), Act #%lld\n", last.horizon, last.action_dim,
              static_cast<long long>(last.step_index));
  for (int r = 0; r < last.horizon; ++r) {
    std::printf("  [%2d]", r);
    for (int a = 0; a < last.action_dim; ++a) std::printf(" %9.5f", last.actions[r * last.action_dim + a]);
    std::printf("\n");
  }
  const ActTimings& tm = last.timings;
  std::printf("timings (last Act, ms): preprocess %.3f  vision %.3f  prefix %.3f  denoise %.3f  postprocess %.3f  total %.3f\n",
              tm.preprocess * 1e3, tm.vision * 1e3, tm.prefix * 1e3, tm.denoise * 1e3, tm.postprocess * 1e3,
              tm.total * 1e3);
  std::printf("Acts: %d, median total %.3f ms, %.3f GFLOP per Act (%.2f GFLOP/s)\n", repeat, Median(totals) * 1e3,
              last.flops.total() / 1e9, last.flops.total() / 1e9 / std::max(Median(totals), 1e-12));
  return 0;
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) {
  if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-act", blurr::kUsage, "blurr_act"); rc >= 0) return rc;
  return blurr::Run();
}
