// blurr-server: the BLURR policy service (design.md sections 5-9).
//
//   blurr-server --synthetic pi0-tiny --seed 7
//   blurr-server --checkpoint /models/pi0 --device cuda:0 --listen 0.0.0.0:50051
//       --tls_cert server.pem --tls_key server.key --auth_token_file token.txt
//   blurr-server --checkpoint /models/pi0 --device cuda:all      # one engine per GPU
//
// Startup: listen first (grpc.health.v1 answers NOT_SERVING, RPCs UNAVAILABLE), print
// "listening on HOST:PORT" (and "metrics on HOST:PORT") on stdout, load the model source once (the
// mapped checkpoint or the synthetic weights), build one engine per --device on its device's
// worker thread (all devices at once), warm each up (WarmUpDevice, engine/runtime/warmup.h: the
// --warmup_acts Acts, every camera count, a long instruction, each batch size), then SERVING.
// SIGTERM / SIGINT: NOT_SERVING, new calls UNAVAILABLE, calls in flight finish (up to
// --drain_timeout), new calls are still refused for --drain_grace, then the listener closes and
// the process exits 0. A second signal exits at once with code 1.
// Bad flags: a message on stderr and exit code 2; a failure to listen or load: exit code 1.
#include <signal.h>
#include <unistd.h>

#include <cerrno>

#include <cstdio>
#include <fstream>
#include <functional>
#include <memory>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/security/server_credentials.h>

#include "absl/flags/flag.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/synchronization/notification.h"
#include "absl/time/time.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"
#include "engine/runtime/device_set.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/episode_store.h"
#include "engine/runtime/scheduler.h"
#include "engine/runtime/warmup.h"
#include "server/metrics.h"
#include "server/policy_service.h"
#include "tools/cli_flags.h"

#ifndef BLURR_VERSION
#define BLURR_VERSION "unknown"
#endif
#ifndef BLURR_GIT_REVISION
#define BLURR_GIT_REVISION "unknown"
#endif

ABSL_FLAG(std::string, listen, "127.0.0.1:50051", "gRPC address HOST:PORT (port 0 picks a free port)");
ABSL_FLAG(std::string, metrics_listen, "127.0.0.1:9464",
          "Prometheus /metrics address HOST:PORT (port 0 picks a free port; empty: no metrics endpoint)");
ABSL_FLAG(std::string, checkpoint, "", "checkpoint directory (LeRobot / openpi layout)");
ABSL_FLAG(std::string, synthetic, "", "synthetic model preset instead of a checkpoint: pi0 or pi0-tiny");
ABSL_FLAG(uint64_t, seed, 0, "seed of the synthetic weights");
ABSL_FLAG(std::string, norm_stats_asset_id, "",
          "which assets/<id>/norm_stats.json to use when a checkpoint has several");
ABSL_FLAG(std::string, device, "cpu",
          "where engines run, one per device: cpu, cuda, cuda:N, a list (cuda:0,cuda:1; cpu:0,cpu:1 for several "
          "CPU engines) or cuda:all; new episodes go to the least-loaded device");
ABSL_FLAG(std::string, preset, "pi0", "default inference preset of episodes: baseline, pi0 or blurr");
ABSL_FLAG(std::vector<std::string>, precisions, {},
          "GPU: weight precisions to load, one model each (fp32,bf16); empty: the default preset's. The CPU runs fp32");
ABSL_FLAG(int, max_episodes, 1024, "episodes kept at once (least recently used are evicted beyond)");
ABSL_FLAG(int64_t, episode_cache_limit_bytes, int64_t{4} << 30,
          "byte budget of each device's episode caches (least recently used are evicted beyond)");
ABSL_FLAG(absl::Duration, episode_ttl, absl::Minutes(10), "evict an episode idle this long (inf: never)");
ABSL_FLAG(int64_t, max_receive_bytes, int64_t{16} << 20, "largest request message accepted, bytes");
ABSL_FLAG(int, max_queue, 64,
          "requests waiting for a device's engine beyond which RESOURCE_EXHAUSTED is returned (per device)");
ABSL_FLAG(int, max_batch, 0,
          "Acts of different episodes (same options) run as one model pass, at most this many (per device); each "
          "device's activation arena grows about linearly with it (pi0 bf16: +2.2 GB at 16). 1: one Act at a time; "
          "0: 16 on CUDA devices, 1 on CPU engines");
ABSL_FLAG(int, warmup_acts, 3, "Acts run before reporting SERVING");
ABSL_FLAG(absl::Duration, drain_timeout, absl::Seconds(30), "how long a SIGTERM drain waits for calls in flight");
ABSL_FLAG(absl::Duration, drain_grace, absl::Milliseconds(500),
          "after the calls in flight finished, how long a drain keeps refusing new calls before closing");
ABSL_FLAG(std::string, tls_cert, "", "PEM certificate chain of the server (enables TLS; needs --tls_key)");
ABSL_FLAG(std::string, tls_key, "", "PEM private key of the server");
ABSL_FLAG(std::string, tls_client_ca, "", "PEM CA bundle: require client certificates signed by it (mTLS)");
ABSL_FLAG(std::string, auth_token_file, "",
          "file holding a bearer token; calls must then send 'authorization: Bearer <token>' (health is exempt)");

namespace blurr {
namespace {

constexpr char kUsage[] =
    "blurr-server: the BLURR policy service (gRPC blurr.v1.PolicyService).\n"
    "usage: blurr-server (--checkpoint DIR | --synthetic PRESET [--seed N])\n"
    "                    [--device cpu|cuda:N[,cuda:M,...]|cuda:all|cpu:0,cpu:1,...]\n"
    "                    [--listen HOST:PORT] [--metrics_listen HOST:PORT] [--preset baseline|pi0|blurr]\n"
    "                    [--tls_cert F --tls_key F [--tls_client_ca F]] [--auth_token_file F]";
constexpr char kServiceName[] = "blurr.v1.PolicyService";

int g_signal_pipe[2] = {-1, -1};

void OnSignal(int sig) {
  const unsigned char byte = static_cast<unsigned char>(sig);
  const int saved = errno;
  (void)!write(g_signal_pipe[1], &byte, 1);
  errno = saved;
}

int BadFlag(const std::string& message) {
  std::fprintf(stderr, "blurr-server: %s\n", message.c_str());
  return 2;
}

absl::StatusOr<std::string> ReadFile(const std::string& path, absl::string_view flag) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::InvalidArgumentError(absl::StrCat("--", flag, ": cannot read '", path, "'"));
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// "HOST:PORT" with the port replaced by the bound one.
std::string BoundAddress(const std::string& listen, int port) {
  const size_t colon = listen.rfind(':');
  return absl::StrCat(colon == std::string::npos ? listen : listen.substr(0, colon), ":", port);
}

bool IsLoopback(absl::string_view address) {
  return absl::StartsWith(address, "127.") || absl::StartsWith(address, "localhost:") ||
         absl::StartsWith(address, "[::1]:");
}

// Runs fn(0) .. fn(n - 1) on n threads at once (engine work of different devices) and waits for all.
void OnEveryDevice(int n, const std::function<void(int device)>& fn) {
  if (n == 1) return fn(0);
  std::vector<std::thread> threads;
  threads.reserve(n);
  for (int d = 0; d < n; ++d) threads.emplace_back(fn, d);
  for (std::thread& t : threads) t.join();
}

int Run() {
  // ---- flags ----
  EngineOptions eo;
  eo.checkpoint_dir = absl::GetFlag(FLAGS_checkpoint);
  eo.synthetic_preset = absl::GetFlag(FLAGS_synthetic);
  eo.synthetic_seed = absl::GetFlag(FLAGS_seed);
  eo.load.norm_stats_asset_id = absl::GetFlag(FLAGS_norm_stats_asset_id);
  if (eo.checkpoint_dir.empty() == eo.synthetic_preset.empty()) {
    return BadFlag("give exactly one of --checkpoint DIR or --synthetic PRESET");
  }
  absl::StatusOr<std::vector<DeviceSpec>> devices = ParseDeviceList(absl::GetFlag(FLAGS_device), CudaDeviceCount);
  if (!devices.ok()) {
    if (devices.status().code() == absl::StatusCode::kInvalidArgument) {
      return BadFlag(absl::StrCat("--device: ", devices.status().message()));
    }
    std::fprintf(stderr, "blurr-server: --device: %s\n", std::string(devices.status().message()).c_str());
    return 1;
  }
  const int num_devices = static_cast<int>(devices->size());
  std::vector<std::string> device_names;
  for (const DeviceSpec& d : *devices) device_names.push_back(d.name);
  const std::string preset = absl::GetFlag(FLAGS_preset);
  if (!InferenceOptionsFromPreset(preset).ok()) {
    return BadFlag(absl::StrCat("--preset: ", InferenceOptionsFromPreset(preset).status().message()));
  }
  for (const std::string& name : absl::GetFlag(FLAGS_precisions)) {
    absl::StatusOr<Precision> precision = ParsePrecision(name);
    if (!precision.ok()) return BadFlag(absl::StrCat("--precisions: ", precision.status().message()));
    eo.precisions.push_back(*precision);
  }
  if (eo.precisions.empty()) eo.precisions.push_back(InferenceOptionsFromPreset(preset)->precision);
  const int max_episodes = absl::GetFlag(FLAGS_max_episodes);
  const int64_t cache_limit = absl::GetFlag(FLAGS_episode_cache_limit_bytes);
  const absl::Duration ttl = absl::GetFlag(FLAGS_episode_ttl);
  const int64_t max_receive = absl::GetFlag(FLAGS_max_receive_bytes);
  const int max_queue = absl::GetFlag(FLAGS_max_queue);
  const int warmup_acts = absl::GetFlag(FLAGS_warmup_acts);
  // 0: batching on GPUs, where 16 robots in closed loop get 2.6x the Acts/s of one-at-a-time at a
  // third of the latency (H100, benchmarks/RESULTS.md session 15); the CPU reference runs one Act.
  const int max_batch_flag = absl::GetFlag(FLAGS_max_batch);
  const int max_batch = max_batch_flag != 0 ? max_batch_flag : ((*devices)[0].device.is_cpu() ? 1 : 16);
  if (max_episodes < 1) return BadFlag("--max_episodes must be at least 1");
  if (cache_limit < 1) return BadFlag("--episode_cache_limit_bytes must be positive");
  if (ttl <= absl::ZeroDuration()) return BadFlag("--episode_ttl must be positive (or inf)");
  if (max_receive < 1024 || max_receive > INT32_MAX) return BadFlag("--max_receive_bytes must be in 1024..2147483647");
  if (max_queue < 1) return BadFlag("--max_queue must be at least 1");
  if (warmup_acts < 0) return BadFlag("--warmup_acts must not be negative");
  if (max_batch < 1 || max_batch > 256) return BadFlag("--max_batch must be in 1..256 (or 0: the device's default)");

  std::shared_ptr<grpc::ServerCredentials> credentials = grpc::InsecureServerCredentials();
  const std::string tls_cert = absl::GetFlag(FLAGS_tls_cert);
  const std::string tls_key = absl::GetFlag(FLAGS_tls_key);
  const std::string tls_client_ca = absl::GetFlag(FLAGS_tls_client_ca);
  if (tls_cert.empty() != tls_key.empty()) return BadFlag("--tls_cert and --tls_key go together");
  if (!tls_client_ca.empty() && tls_cert.empty()) return BadFlag("--tls_client_ca needs --tls_cert and --tls_key");
  if (!tls_cert.empty()) {
    absl::StatusOr<std::string> cert = ReadFile(tls_cert, "tls_cert");
    absl::StatusOr<std::string> key = ReadFile(tls_key, "tls_key");
    if (!cert.ok()) return BadFlag(std::string(cert.status().message()));
    if (!key.ok()) return BadFlag(std::string(key.status().message()));
    grpc::SslServerCredentialsOptions ssl(tls_client_ca.empty()
                                              ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                                              : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
    if (!tls_client_ca.empty()) {
      absl::StatusOr<std::string> ca = ReadFile(tls_client_ca, "tls_client_ca");
      if (!ca.ok()) return BadFlag(std::string(ca.status().message()));
      ssl.pem_root_certs = *ca;
    }
    ssl.pem_key_cert_pairs.push_back({*key, *cert});
    credentials = grpc::SslServerCredentials(ssl);
  }
  std::string auth_token;
  if (const std::string path = absl::GetFlag(FLAGS_auth_token_file); !path.empty()) {
    absl::StatusOr<std::string> token = ReadFile(path, "auth_token_file");
    if (!token.ok()) return BadFlag(std::string(token.status().message()));
    auth_token = std::string(absl::StripAsciiWhitespace(*token));
    if (auth_token.empty()) return BadFlag(absl::StrCat("--auth_token_file: '", path, "' holds no token"));
  }
  const std::string listen = absl::GetFlag(FLAGS_listen);
  if (!IsLoopback(listen) && tls_cert.empty()) {
    BLURR_LOG(WARNING) << "listening on " << listen << " without TLS: anyone on the network can reach the server";
  }

  // ---- metrics, service, listening ----
  absl::StatusOr<std::unique_ptr<Metrics>> metrics =
      Metrics::Create({absl::GetFlag(FLAGS_metrics_listen), BLURR_VERSION, BLURR_GIT_REVISION, device_names});
  if (!metrics.ok()) {
    std::fprintf(stderr, "blurr-server: %s\n", std::string(metrics.status().message()).c_str());
    return 1;
  }
  PolicyServiceOptions so;
  so.version = BLURR_VERSION;
  so.default_preset = preset;
  so.auth_token = auth_token;
  so.max_receive_bytes = max_receive;
  PolicyService service(so, metrics->get());

  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(listen, credentials, &port);
  builder.RegisterService(&service);
  builder.SetMaxReceiveMessageSize(static_cast<int>(max_receive));
  // A second server on a taken port must fail, not silently share the port's traffic.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (server == nullptr || port == 0) {
    std::fprintf(stderr, "blurr-server: cannot listen on %s (address in use or not valid; see --listen)\n",
                 listen.c_str());
    return 1;
  }
  grpc::HealthCheckServiceInterface* health = server->GetHealthCheckService();
  health->SetServingStatus("", false);
  health->SetServingStatus(kServiceName, false);
  std::printf("listening on %s\n", BoundAddress(listen, port).c_str());
  if ((*metrics)->port() != 0) {
    std::printf("metrics on %s\n", BoundAddress(absl::GetFlag(FLAGS_metrics_listen), (*metrics)->port()).c_str());
  }
  std::fflush(stdout);

  // ---- signals: the first starts the drain, a second exits at once ----
  // A handler, not a signal mask: libraries (OpenBLAS) start threads before main() whose masks
  // we do not control. The handler only writes to a pipe; a thread turns that into the drain.
  absl::Notification& shutdown = *new absl::Notification();  // leaked: the thread is never joined
  if (pipe(g_signal_pipe) != 0) {
    std::fprintf(stderr, "blurr-server: cannot create the signal pipe\n");
    return 1;
  }
  std::thread([&shutdown] {
    for (int count = 0;; ++count) {
      unsigned char sig = 0;
      const ssize_t n = read(g_signal_pipe[0], &sig, 1);
      if (n < 0 && errno == EINTR) {
        --count;
        continue;
      }
      if (n != 1) return;
      if (count > 0) {
        BLURR_LOG(WARNING) << "second signal " << int{sig} << ": exiting without draining";
        std::_Exit(1);
      }
      BLURR_LOG(INFO) << "signal " << int{sig} << ": draining";
      shutdown.Notify();
    }
  }).detach();
  struct sigaction action = {};
  action.sa_handler = OnSignal;
  sigemptyset(&action.sa_mask);
  action.sa_flags = SA_RESTART;
  sigaction(SIGTERM, &action, nullptr);
  sigaction(SIGINT, &action, nullptr);

  // ---- load the model source once, then one engine per device on its worker thread ----
  EpisodeStoreOptions sto;
  sto.max_episodes = max_episodes;
  sto.cache_limit_bytes = static_cast<size_t>(cache_limit);
  sto.idle_ttl = ttl;
  if (num_devices > 1) sto.device_names = device_names;
  Metrics* m = metrics->get();
  sto.on_removal = [m](EpisodeRemoval reason) { m->RecordEpisodeRemoval(reason); };
  EpisodeStore store(sto);

  const absl::Time load_start = absl::Now();
  absl::StatusOr<std::shared_ptr<const ModelSource>> source = ModelSource::Load(eo);
  if (!source.ok()) {
    std::fprintf(stderr, "blurr-server: cannot load the model: %s\n", std::string(source.status().message()).c_str());
    server->Shutdown(std::chrono::system_clock::now());
    return 1;
  }
  std::vector<std::unique_ptr<Engine>> engines(num_devices);
  std::vector<std::unique_ptr<Scheduler>> schedulers(num_devices);
  std::vector<absl::Status> load_status(num_devices);
  OnEveryDevice(num_devices, [&](int d) {
    const DeviceSpec& spec = (*devices)[d];
    SchedulerOptions sco;
    sco.max_queue = max_queue;
    sco.max_batch = max_batch;
    if (num_devices > 1) sco.name = spec.name;
    sco.on_queue_depth = [&service, d](int depth) { service.OnQueueDepth(d, depth); };
    sco.on_batch = [&service, d](const SchedulerBatchInfo& batch) { service.OnBatch(d, batch); };
    EngineDeviceOptions edo = eo;
    edo.device = spec.device;
    absl::StatusOr<std::unique_ptr<Scheduler>> scheduler =
        Scheduler::Create(sco, [&, d, edo]() -> absl::StatusOr<ActBatchFn> {
          BLURR_ASSIGN_OR_RETURN(engines[d], Engine::Create(*source, edo));
          if (max_batch == 1) return RunActsOneByOne(engines[d].get());
          BLURR_RETURN_IF_ERROR(engines[d]->ReserveBatch(max_batch));
          return RunActsBatched(engines[d].get());
        });
    if (scheduler.ok()) {
      schedulers[d] = *std::move(scheduler);
    } else {
      load_status[d] = scheduler.status();
    }
  });
  for (int d = 0; d < num_devices; ++d) {
    if (load_status[d].ok()) continue;
    std::fprintf(stderr, "blurr-server: cannot load the model%s: %s\n",
                 num_devices > 1 ? absl::StrCat(" on ", device_names[d]).c_str() : "",
                 std::string(load_status[d].message()).c_str());
    // The engines that did load are freed on their workers.
    for (int other = 0; other < num_devices; ++other) {
      if (schedulers[other] != nullptr) (void)schedulers[other]->RunOnWorker([&] { engines[other].reset(); });
    }
    server->Shutdown(std::chrono::system_clock::now());
    return 1;
  }
  BLURR_LOG(INFO) << "model loaded in " << absl::FormatDuration(absl::Now() - load_start) << " on " << num_devices
                  << " device(s)";
  std::vector<DeviceSet::Member> members;
  for (int d = 0; d < num_devices; ++d) members.push_back({device_names[d], engines[d].get(), schedulers[d].get()});
  DeviceSet device_set(std::move(members), &store);
  service.Attach(&device_set);

  // ---- warm up every device at once ----
  if (warmup_acts > 0 && !shutdown.HasBeenNotified()) {
    const absl::Time warm_start = absl::Now();
    std::vector<absl::StatusOr<WarmUpReport>> warm_report(num_devices, WarmUpReport{});
    WarmUpOptions warm;
    warm.acts = warmup_acts;
    warm.max_batch = max_batch;
    OnEveryDevice(num_devices, [&](int d) {
      warm_report[d] = WarmUpDevice(*engines[d], *schedulers[d], InferenceOptionsFromPreset(preset).value(), warm,
                                    shutdown);
    });
    for (int d = 0; d < num_devices; ++d) {
      if (warm_report[d].ok()) continue;
      std::fprintf(stderr, "blurr-server: warm-up failed%s: %s\n",
                   num_devices > 1 ? absl::StrCat(" on ", device_names[d]).c_str() : "",
                   std::string(warm_report[d].status().message()).c_str());
      server->Shutdown(std::chrono::system_clock::now());
      return 1;
    }
    const WarmUpReport& r = *warm_report[0];
    if (r.batch_cut) {
      BLURR_LOG(WARNING) << "warm-up covered batch sizes up to " << r.batch_sizes << " of " << max_batch << " in "
                         << absl::FormatDuration(warm.batch_budget)
                         << "; the larger sizes' first passes run slow under load";
    }
    BLURR_LOG(INFO) << "warm-up: " << r.acts << " Acts (1.." << r.cameras << " cameras"
                    << (r.long_prompt_tokens > 0 ? absl::StrCat(", a ", r.long_prompt_tokens, "-token prompt") : "")
                    << ")"
                    << (r.batch_sizes > 1 ? absl::StrCat(" and a pass of each batch size 2..", r.batch_sizes) : "")
                    << (num_devices > 1 ? " per device" : "") << " in "
                    << absl::FormatDuration(absl::Now() - warm_start);
  }

  // ---- serve ----
  if (!shutdown.HasBeenNotified()) {
    service.SetServing();
    health->SetServingStatus("", true);
    health->SetServingStatus(kServiceName, true);
    BLURR_LOG(INFO) << "serving " << engines[0]->model_identity() << " on " << absl::StrJoin(device_names, ", ");
  }
  const absl::Duration sweep_period = std::min(absl::Seconds(1), ttl / 4);
  while (!shutdown.WaitForNotificationWithTimeout(sweep_period)) service.SweepIdleEpisodes();

  // ---- drain ----
  health->SetServingStatus("", false);
  health->SetServingStatus(kServiceName, false);
  service.BeginDrain();
  if (!service.WaitForIdle(absl::GetFlag(FLAGS_drain_timeout))) {
    BLURR_LOG(WARNING) << "drain timeout: cancelling the calls still in flight";
  }
  // Keep answering UNAVAILABLE a little longer, so clients whose last call just finished see a
  // refusal they can retry elsewhere rather than a connection torn down under a new call.
  absl::SleepFor(absl::GetFlag(FLAGS_drain_grace));
  service.WaitForIdle(absl::Seconds(1));
  // Open StreamAct calls (idle between messages) are cancelled after a short grace.
  server->Shutdown(absl::ToChronoTime(absl::Now() + absl::Milliseconds(200)));
  server->Wait();
  // Every episode and engine is freed on its device's worker.
  std::vector<std::vector<std::shared_ptr<StoredEpisode>>> stored(num_devices);
  for (std::shared_ptr<StoredEpisode>& e : store.Clear()) stored[e->device].push_back(std::move(e));
  OnEveryDevice(num_devices, [&](int d) {
    (void)schedulers[d]->RunOnWorker([&] {
      stored[d].clear();
      engines[d].reset();
    });
    schedulers[d]->Shutdown();
  });
  BLURR_LOG(INFO) << "drained; exiting";
  return 0;
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) {
  if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-server", blurr::kUsage, "server/"); rc >= 0) return rc;
  return blurr::Run();
}
