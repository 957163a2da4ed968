// blurr-cli: a command-line client of the BLURR policy server.
//
//   blurr-cli info [--server HOST:PORT] [--json]
//   blurr-cli run  [--acts N] [--instruction TEXT] [--image CAM=FILE,...] [--generate CAM,...]
//                  [--state v,v,...] [--stream] [--json]
//   blurr-cli load --robots N --seconds T [--lockstep] [--image_size 224x224] [--cameras 1] [--json]
//
// info prints the server's model, geometry, devices (each with its episodes, cache bytes, queue and
// memory: where episodes are placed) and limits. run plays one episode of N Acts on
// the same observation (PNG/PPM files or generated test images) and prints each chunk with its
// latency. load runs N robots in closed loop for T seconds and reports p50/p90/p99 latency, Act/s,
// the (client − engine) serving overhead and errors by code.
//
// Exit codes: 0 success; 1 an RPC failed (run, info) or no Act succeeded (load); 2 bad arguments
// or unreadable files.
#include <algorithm>
#include <cstdio>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "client/cpp/load_runner.h"
#include "client/cpp/policy_client.h"
#include "google/protobuf/util/json_util.h"
#include "nlohmann/json.hpp"
#include "tools/cli_flags.h"
#include "tools/image_io.h"

// Connection (every command).
ABSL_FLAG(std::string, server, "127.0.0.1:50051", "the server, HOST:PORT");
ABSL_FLAG(int, timeout_ms, 10000, "deadline of each call in milliseconds");
ABSL_FLAG(int, attempts, 4, "attempts per call on UNAVAILABLE (1 = no retry)");
ABSL_FLAG(bool, tls, false, "connect with TLS (system roots unless --tls_ca)");
ABSL_FLAG(std::string, tls_ca, "", "PEM file of the root CA that signed the server's certificate (implies --tls)");
ABSL_FLAG(std::string, tls_cert, "", "PEM client certificate for mTLS (with --tls_key)");
ABSL_FLAG(std::string, tls_key, "", "PEM client key for mTLS (with --tls_cert)");
ABSL_FLAG(std::string, tls_server_name, "", "name to check in the server's certificate; empty: the host");
ABSL_FLAG(std::string, token_file, "", "file holding a bearer token, sent as 'authorization: Bearer <token>'");
ABSL_FLAG(bool, json, false, "print one JSON object instead of text");

// The episode (run, load).
ABSL_FLAG(std::string, instruction, "pick up the red block", "the language instruction");
ABSL_FLAG(std::string, preset, "", "inference preset: baseline, pi0 or blurr; empty: the server's");
ABSL_FLAG(int, steps, 0, "Euler steps; 0: the preset's");
ABSL_FLAG(std::string, precision, "", "fp32 or bf16; empty: the preset's");
ABSL_FLAG(std::string, prefix_reuse, "", "none or per_act; empty: the preset's");
ABSL_FLAG(std::string, attention, "", "naive or fused; empty: the preset's");
ABSL_FLAG(std::string, graphs, "", "off or on; empty: the preset's");
ABSL_FLAG(std::string, instruction_cache, "", "off or on; empty: the preset's");

// run
ABSL_FLAG(int, acts, 5, "run: Acts in the episode");
ABSL_FLAG(std::string, episode_id, "", "run: the episode ID; empty: a fresh random one");
ABSL_FLAG(uint64_t, noise_seed, 0, "run: seed of the episode's noise RNG");
ABSL_FLAG(std::vector<std::string>, image, {},
          "run: camera=path of a PNG or PPM file, repeatable as a comma list (base_0_rgb=a.png,left_wrist_0_rgb=b.ppm)");
ABSL_FLAG(std::vector<std::string>, generate, {},
          "run: cameras to fill with a generated test image; empty: the first camera when no --image is given");
ABSL_FLAG(std::string, state, "", "run: comma-separated raw robot state (default: zeros)");
ABSL_FLAG(bool, stream, false, "run: send the Acts over one StreamAct stream instead of unary Act calls");
ABSL_FLAG(bool, chunks, true, "run: print every chunk (text output)");

// run and load: generated images.
ABSL_FLAG(std::string, image_size, "224x224", "WxH of generated images");

// load
ABSL_FLAG(int, robots, 1, "load: concurrent robots (threads, each with its own connection and episode)");
ABSL_FLAG(double, seconds, 10.0, "load: recorded duration in seconds");
ABSL_FLAG(int, warmup, 3, "load: Acts per robot before recording");
ABSL_FLAG(bool, lockstep, false,
          "load: step all robots together, one BatchAct of all of them per step from one thread (a lock-step "
          "evaluator's N envs), instead of one thread and connection per robot");
ABSL_FLAG(int, cameras, 1, "load: how many of the model's cameras get an image");
ABSL_FLAG(int64_t, max_acts, 1000000, "load: at most this many Acts per robot");

namespace blurr {
namespace {

constexpr char kUsage[] =
    "blurr-cli: a client of the BLURR policy server.\n"
    "usage: blurr-cli info [--server HOST:PORT] [--json]\n"
    "       blurr-cli run  [--acts N] [--instruction TEXT] [--image CAM=FILE,...] [--state v,...] [--stream] [--json]\n"
    "       blurr-cli load --robots N --seconds T [--lockstep] [--image_size WxH] [--cameras N] [--json]";

int BadArgument(const absl::Status& status) {
  std::fprintf(stderr, "blurr-cli: %s\n", std::string(status.message()).c_str());
  return 2;
}

int RpcFailed(absl::string_view what, const absl::Status& status) {
  std::fprintf(stderr, "blurr-cli: %s failed: %s: %s\n", std::string(what).c_str(),
               StatusCodeName(status.code()).c_str(), std::string(status.message()).c_str());
  return 1;
}

absl::StatusOr<std::pair<int, int>> ParseSize(const std::string& text) {
  std::vector<std::string> wh = absl::StrSplit(text, 'x');
  int w = 0, h = 0;
  if (wh.size() != 2 || !absl::SimpleAtoi(wh[0], &w) || !absl::SimpleAtoi(wh[1], &h) || w < 1 || h < 1 ||
      w > 8192 || h > 8192) {
    return absl::InvalidArgumentError(absl::StrCat("--image_size must be WxH (1..8192 each), got '", text, "'"));
  }
  return std::make_pair(w, h);
}

absl::StatusOr<PolicyClientOptions> ClientOptionsFromFlags() {
  PolicyClientOptions o;
  o.target = absl::GetFlag(FLAGS_server);
  const int timeout_ms = absl::GetFlag(FLAGS_timeout_ms);
  if (timeout_ms < 1) return absl::InvalidArgumentError("--timeout_ms must be positive");
  o.timeout = absl::Milliseconds(timeout_ms);
  o.retry.max_attempts = absl::GetFlag(FLAGS_attempts);
  if (o.retry.max_attempts < 1 || o.retry.max_attempts > 100) {
    return absl::InvalidArgumentError("--attempts must be in 1..100");
  }
  o.tls_root_ca_file = absl::GetFlag(FLAGS_tls_ca);
  o.tls_client_cert_file = absl::GetFlag(FLAGS_tls_cert);
  o.tls_client_key_file = absl::GetFlag(FLAGS_tls_key);
  o.tls_server_name = absl::GetFlag(FLAGS_tls_server_name);
  o.use_tls = absl::GetFlag(FLAGS_tls) || !o.tls_root_ca_file.empty() || !o.tls_client_cert_file.empty();
  if (const std::string path = absl::GetFlag(FLAGS_token_file); !path.empty()) {
    FILE* f = std::fopen(path.c_str(), "rb");
    if (f == nullptr) return absl::NotFoundError(absl::StrCat("cannot read --token_file '", path, "'"));
    char buf[4096];
    const size_t n = std::fread(buf, 1, sizeof(buf), f);
    std::fclose(f);
    std::string token(buf, n);
    while (!token.empty() && (token.back() == '\n' || token.back() == '\r' || token.back() == ' ')) token.pop_back();
    if (token.empty()) return absl::InvalidArgumentError(absl::StrCat("--token_file '", path, "' is empty"));
    o.bearer_token = token;
  }
  return o;
}

template <class Enum>
absl::Status ParseChoice(absl::string_view flag, const std::string& value,
                         std::vector<std::pair<absl::string_view, Enum>> choices, Enum* out) {
  if (value.empty()) return absl::OkStatus();
  std::vector<std::string> names;
  for (const auto& [name, e] : choices) {
    if (value == name) {
      *out = e;
      return absl::OkStatus();
    }
    names.emplace_back(name);
  }
  return absl::InvalidArgumentError(
      absl::StrCat("--", flag, " must be one of ", absl::StrJoin(names, ", "), ", got '", value, "'"));
}

absl::StatusOr<v1::InferenceOptions> InferenceOptionsFromFlags() {
  v1::InferenceOptions o;
  o.set_preset(absl::GetFlag(FLAGS_preset));
  const int steps = absl::GetFlag(FLAGS_steps);
  if (steps < 0 || steps > 50) return absl::InvalidArgumentError("--steps must be in 0..50");
  o.set_num_steps(steps);
  v1::Precision precision = v1::PRECISION_UNSPECIFIED;
  v1::PrefixReuse reuse = v1::PREFIX_REUSE_UNSPECIFIED;
  v1::AttentionImpl attention = v1::ATTENTION_IMPL_UNSPECIFIED;
  v1::Toggle graphs = v1::TOGGLE_UNSPECIFIED, cache = v1::TOGGLE_UNSPECIFIED;
  const std::vector<std::pair<absl::string_view, v1::Toggle>> toggles = {{"off", v1::TOGGLE_OFF},
                                                                          {"on", v1::TOGGLE_ON}};
  absl::Status s = ParseChoice<v1::Precision>("precision", absl::GetFlag(FLAGS_precision),
                                              {{"fp32", v1::PRECISION_FP32}, {"bf16", v1::PRECISION_BF16}},
                                              &precision);
  if (s.ok()) {
    s = ParseChoice<v1::PrefixReuse>("prefix_reuse", absl::GetFlag(FLAGS_prefix_reuse),
                                     {{"none", v1::PREFIX_REUSE_NONE}, {"per_act", v1::PREFIX_REUSE_PER_ACT}},
                                     &reuse);
  }
  if (s.ok()) {
    s = ParseChoice<v1::AttentionImpl>("attention", absl::GetFlag(FLAGS_attention),
                                       {{"naive", v1::ATTENTION_IMPL_NAIVE}, {"fused", v1::ATTENTION_IMPL_FUSED}},
                                       &attention);
  }
  if (s.ok()) s = ParseChoice<v1::Toggle>("graphs", absl::GetFlag(FLAGS_graphs), toggles, &graphs);
  if (s.ok()) {
    s = ParseChoice<v1::Toggle>("instruction_cache", absl::GetFlag(FLAGS_instruction_cache), toggles, &cache);
  }
  if (!s.ok()) return s;
  o.set_precision(precision);
  o.set_prefix_reuse(reuse);
  o.set_attention(attention);
  o.set_cuda_graphs(graphs);
  o.set_instruction_cache(cache);
  return o;
}

std::string ProtoToJson(const google::protobuf::Message& message) {
  std::string out;
  google::protobuf::util::JsonPrintOptions options;
  options.always_print_primitive_fields = true;
  options.preserve_proto_field_names = true;
  if (!google::protobuf::util::MessageToJsonString(message, &out, options).ok()) return "{}";
  return out;
}

// ---- info ----------------------------------------------------------------------------------------

int Info(PolicyClient& client) {
  auto info = client.GetServerInfo();
  if (!info.ok()) return RpcFailed("GetServerInfo", info.status());
  if (absl::GetFlag(FLAGS_json)) {
    std::printf("%s\n", ProtoToJson(*info).c_str());
    return 0;
  }
  const v1::InferenceOptions& d = info->default_options();
  std::printf("server   %s (version %s, %s)\n", client.options().target.c_str(), info->version().c_str(),
              info->serving_status().c_str());
  std::printf("model    %s (%s; %s)\n", info->model().name().c_str(), info->model().family().c_str(),
              info->model().identity().c_str());
  std::printf("device   %s\n", info->device().c_str());
  std::printf("cameras  %s, %dx%d\n", absl::StrJoin(info->cameras(), ", ").c_str(), info->image_width(),
              info->image_height());
  std::printf("state    %d values; chunk %d x %d (model action dim %d)\n", info->state_dim(), info->horizon(),
              info->action_dim(), info->model_action_dim());
  std::printf("defaults preset '%s', %d steps, precision %s, prefix reuse %s, attention %s, graphs %s, "
              "instruction cache %s\n",
              d.preset().c_str(), d.num_steps(), v1::Precision_Name(d.precision()).c_str(),
              v1::PrefixReuse_Name(d.prefix_reuse()).c_str(), v1::AttentionImpl_Name(d.attention()).c_str(),
              v1::Toggle_Name(d.cuda_graphs()).c_str(), v1::Toggle_Name(d.instruction_cache()).c_str());
  std::printf("limits   %d episodes, cache %.1f MB (%.1f MB used by %d active), TTL %.0f s, queue %d, batch %d, "
              "BatchAct %d items, receive %.1f MB\n",
              info->max_episodes(), info->episode_cache_limit_bytes() / 1e6, info->episode_cache_bytes() / 1e6,
              info->episodes_active(), info->episode_ttl_s(), info->max_queue(), std::max(1, info->max_batch()),
              info->max_batch_act_items(), info->max_receive_bytes() / 1e6);
  // Placement: new episodes go to the device with the least queued + running work, then the
  // fewest cache bytes, then the first listed.
  for (int i = 0; i < info->devices_size(); ++i) {
    const v1::DeviceInfo& device = info->devices(i);
    std::printf("%-8s %s: %d episodes, cache %.1f of %.1f MB, queue %d + %d running, memory %.1f MB (peak %.1f MB)\n",
                i == 0 ? "devices" : "", device.name().c_str(), device.episodes_active(),
                device.episode_cache_bytes() / 1e6, device.episode_cache_limit_bytes() / 1e6, device.queue_depth(),
                device.running(), device.memory_used_bytes() / 1e6, device.memory_peak_bytes() / 1e6);
  }
  return 0;
}

// ---- run -----------------------------------------------------------------------------------------

int Run(PolicyClient& client) {
  const int acts = absl::GetFlag(FLAGS_acts);
  if (acts < 1 || acts > 100000) return BadArgument(absl::InvalidArgumentError("--acts must be in 1..100000"));
  auto options = InferenceOptionsFromFlags();
  if (!options.ok()) return BadArgument(options.status());
  std::vector<float> state;
  if (!ParseFloatList(absl::GetFlag(FLAGS_state), &state)) {
    return BadArgument(absl::InvalidArgumentError("--state must be comma-separated finite numbers"));
  }
  auto size = ParseSize(absl::GetFlag(FLAGS_image_size));
  if (!size.ok()) return BadArgument(size.status());
  // Files first, so a bad path fails before anything is sent.
  std::vector<std::pair<std::string, RgbImage>> images;
  for (const std::string& item : absl::GetFlag(FLAGS_image)) {
    std::vector<std::string> parts = absl::StrSplit(item, absl::MaxSplits('=', 1));
    if (parts.size() != 2 || parts[0].empty() || parts[1].empty()) {
      return BadArgument(absl::InvalidArgumentError(absl::StrCat("--image expects CAMERA=FILE, got '", item, "'")));
    }
    auto image = ReadImageFile(parts[1]);
    if (!image.ok()) return BadArgument(image.status());
    images.emplace_back(parts[0], *std::move(image));
  }

  v1::StartEpisodeRequest start;
  start.set_episode_id(absl::GetFlag(FLAGS_episode_id).empty() ? NewEpisodeId() : absl::GetFlag(FLAGS_episode_id));
  start.set_instruction(absl::GetFlag(FLAGS_instruction));
  *start.mutable_options() = *options;
  start.set_noise_seed(absl::GetFlag(FLAGS_noise_seed));
  start.set_has_noise_seed(true);
  auto episode = client.StartEpisode(start);
  if (!episode.ok()) return RpcFailed("StartEpisode", episode.status());

  std::vector<std::string> generate = absl::GetFlag(FLAGS_generate);
  if (generate.empty() && images.empty() && episode->cameras_size() > 0) generate.push_back(episode->cameras(0));
  for (size_t i = 0; i < generate.size(); ++i) {
    images.emplace_back(generate[i], MakeSyntheticImage(size->first, size->second, 1000 + i));
  }
  if (state.empty()) state.assign(episode->state_dim(), 0.0f);

  v1::ActRequest request;
  request.set_episode_id(episode->episode_id());
  for (const auto& [camera, image] : images) {
    AddRgbImage(camera, image.width, image.height, image.pixels, request.mutable_observation());
  }
  for (float v : state) request.mutable_observation()->add_state(v);

  const bool json = absl::GetFlag(FLAGS_json);
  const bool print_chunks = absl::GetFlag(FLAGS_chunks);
  if (!json) {
    std::printf("episode %s: '%s' (%d tokens%s), %s on %s, %zu image(s), state %zu values, chunk %d x %d%s\n",
                episode->episode_id().c_str(), start.instruction().c_str(), episode->instruction_tokens(),
                episode->instruction_truncated() ? ", truncated" : "", episode->model().name().c_str(),
                episode->device().c_str(), images.size(), state.size(), episode->horizon(), episode->action_dim(),
                absl::GetFlag(FLAGS_stream) ? ", over StreamAct" : "");
  }
  std::unique_ptr<ActStream> stream;
  if (absl::GetFlag(FLAGS_stream)) {
    auto opened = client.OpenActStream(episode->episode_id());
    if (!opened.ok()) return RpcFailed("StreamAct", opened.status());
    stream = *std::move(opened);
  }

  nlohmann::json json_acts = nlohmann::json::array();
  int rc = 0;
  for (int i = 0; i < acts; ++i) {
    request.set_capture_timestamp_ns(absl::GetCurrentTimeNanos());
    const absl::Time t0 = absl::Now();
    auto response = stream ? stream->Act(request) : client.Act(request);
    const double client_s = absl::ToDoubleSeconds(absl::Now() - t0);
    if (!response.ok()) {
      rc = RpcFailed(stream ? "StreamAct" : "Act", response.status());
      break;
    }
    const v1::ActTiming& t = response->timing();
    if (json) {
      json_acts.push_back({{"step", response->first_step_index()},
                           {"client_s", client_s},
                           {"engine_s", t.engine_s()},
                           {"server_total_s", t.total_s()},
                           {"overhead_s", client_s - t.engine_s()},
                           {"gflop", t.gflop()},
                           {"horizon", response->horizon()},
                           {"action_dim", response->action_dim()},
                           {"actions", std::vector<float>(response->actions().begin(), response->actions().end())}});
      continue;
    }
    std::printf("act %lld: client %.3f ms, engine %.3f ms, server %.3f ms, overhead %.3f ms, %.3f GFLOP\n",
                static_cast<long long>(response->first_step_index()), 1e3 * client_s, 1e3 * t.engine_s(),
                1e3 * t.total_s(), 1e3 * (client_s - t.engine_s()), t.gflop());
    if (print_chunks) {
      for (int r = 0; r < response->horizon(); ++r) {
        std::string row;
        for (int c = 0; c < response->action_dim(); ++c) {
          const int k = r * response->action_dim() + c;
          if (k < response->actions_size()) absl::StrAppendFormat(&row, " %9.5f", response->actions(k));
        }
        std::printf("  [%2d]%s\n", r, row.c_str());
      }
    }
  }
  if (stream) {
    if (absl::Status s = stream->Finish(); !s.ok() && rc == 0) rc = RpcFailed("StreamAct", s);
  }
  auto ended = client.EndEpisode(episode->episode_id());
  if (!ended.ok() && rc == 0) rc = RpcFailed("EndEpisode", ended.status());
  if (json) {
    nlohmann::json out = {{"episode", nlohmann::json::parse(ProtoToJson(*episode), nullptr, false)},
                          {"acts", json_acts},
                          {"ok", rc == 0}};
    std::printf("%s\n", out.dump().c_str());
  } else if (ended.ok()) {
    std::printf("episode ended after %lld Act(s)\n", static_cast<long long>(ended->acts()));
  }
  return rc;
}

// ---- load ----------------------------------------------------------------------------------------

int Load(const PolicyClientOptions& client_options) {
  LoadOptions o;
  o.robots = absl::GetFlag(FLAGS_robots);
  o.lockstep = absl::GetFlag(FLAGS_lockstep);
  if (o.robots < 1 || o.robots > 1024) return BadArgument(absl::InvalidArgumentError("--robots must be in 1..1024"));
  const double seconds = absl::GetFlag(FLAGS_seconds);
  if (!(seconds > 0 && seconds <= 86400)) {
    return BadArgument(absl::InvalidArgumentError("--seconds must be in (0, 86400]"));
  }
  o.duration = absl::Seconds(seconds);
  o.warmup_acts = absl::GetFlag(FLAGS_warmup);
  if (o.warmup_acts < 0 || o.warmup_acts > 10000) return BadArgument(absl::InvalidArgumentError("--warmup must be in 0..10000"));
  o.max_acts_per_robot = absl::GetFlag(FLAGS_max_acts);
  if (o.max_acts_per_robot < 1) return BadArgument(absl::InvalidArgumentError("--max_acts must be positive"));
  o.cameras = absl::GetFlag(FLAGS_cameras);
  if (o.cameras < 0) return BadArgument(absl::InvalidArgumentError("--cameras must be >= 0"));
  auto size = ParseSize(absl::GetFlag(FLAGS_image_size));
  if (!size.ok()) return BadArgument(size.status());
  o.image_width = size->first;
  o.image_height = size->second;
  o.instruction = absl::GetFlag(FLAGS_instruction);
  auto inference = InferenceOptionsFromFlags();
  if (!inference.ok()) return BadArgument(inference.status());
  o.inference = *inference;

  auto report = RunLoad(client_options, o);
  if (!report.ok()) {
    if (report.status().code() == absl::StatusCode::kInvalidArgument) return BadArgument(report.status());
    return RpcFailed("load", report.status());
  }
  if (absl::GetFlag(FLAGS_json)) {
    std::printf("%s\n", LoadReportToJson(*report).dump().c_str());
  } else {
    std::printf("%s", FormatLoadReport(*report).c_str());
  }
  return report->acts_ok > 0 ? 0 : 1;
}

int Main(int argc, char** argv) {
  if (argc < 2) {
    std::fprintf(stderr, "%s\n(see blurr-cli --help)\n", kUsage);
    return 2;
  }
  const std::string command = argv[1];
  if (command == "--help" || command == "-h" || command == "help") {
    char* help_argv[] = {argv[0], const_cast<char*>("--help")};
    ParseFlagsOrExitCode(2, help_argv, "blurr-cli", kUsage, "client/cpp/");
    return 0;
  }
  if (command != "info" && command != "run" && command != "load") {
    std::fprintf(stderr, "blurr-cli: unknown command '%s' (want info, run or load; see --help)\n", command.c_str());
    return 2;
  }
  // The flags follow the command: parse argv without it.
  std::vector<char*> rest = {argv[0]};
  for (int i = 2; i < argc; ++i) rest.push_back(argv[i]);
  const std::string program = "blurr-cli " + command;
  if (int rc = ParseFlagsOrExitCode(static_cast<int>(rest.size()), rest.data(), program, kUsage, "client/cpp/");
      rc >= 0) {
    return rc;
  }
  auto client_options = ClientOptionsFromFlags();
  if (!client_options.ok()) return BadArgument(client_options.status());
  if (command == "load") return Load(*client_options);
  auto client = PolicyClient::Create(*client_options);
  if (!client.ok()) return BadArgument(client.status());
  if (command == "info") return Info(**client);
  return Run(**client);
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) { return blurr::Main(argc, argv); }
