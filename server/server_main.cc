// blurr-server: the BLURR policy service (design.md sections 5-9).
//
//   blurr-server --synthetic pi0-tiny --seed 7
//   blurr-server --checkpoint /models/pi0 --device cuda:0 --listen 0.0.0.0:50051
//       --tls_cert server.pem --tls_key server.key --auth_token_file token.txt
//
// Startup: listen first (grpc.health.v1 answers NOT_SERVING, RPCs UNAVAILABLE), print
// "listening on HOST:PORT" (and "metrics on HOST:PORT") on stdout, load the model on the engine's
// worker thread, run --warmup_acts Acts, then SERVING.
// SIGTERM / SIGINT: NOT_SERVING, new calls UNAVAILABLE, calls in flight finish (up to
// --drain_timeout), new calls are still refused for --drain_grace, then the listener closes and
// the process exits 0. A second signal exits at once with code 1.
// Bad flags: a message on stderr and exit code 2; a failure to listen or load: exit code 1.
#include <signal.h>
#include <unistd.h>

#include <cerrno>

#include <cstdio>
#include <fstream>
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
#include "absl/synchronization/notification.h"
#include "absl/time/time.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/episode_store.h"
#include "engine/runtime/scheduler.h"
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
ABSL_FLAG(std::string, device, "cpu", "cpu, cuda or cuda:N");
ABSL_FLAG(std::string, preset, "pi0", "default inference preset of episodes: baseline, pi0 or blurr");
ABSL_FLAG(std::vector<std::string>, precisions, {},
          "GPU: weight precisions to load, one model each (fp32,bf16); empty: the default preset's. The CPU runs fp32");
ABSL_FLAG(int, max_episodes, 1024, "episodes kept at once (least recently used are evicted beyond)");
ABSL_FLAG(int64_t, episode_cache_limit_bytes, int64_t{4} << 30,
          "byte budget of all episodes' caches (least recently used are evicted beyond)");
ABSL_FLAG(absl::Duration, episode_ttl, absl::Minutes(10), "evict an episode idle this long (inf: never)");
ABSL_FLAG(int64_t, max_receive_bytes, int64_t{16} << 20, "largest request message accepted, bytes");
ABSL_FLAG(int, max_queue, 64, "requests waiting for the engine beyond which RESOURCE_EXHAUSTED is returned");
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
    "usage: blurr-server (--checkpoint DIR | --synthetic PRESET [--seed N]) [--device cpu|cuda:N]\n"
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

// The warm-up observation: a gradient image on the first camera, a zero state.
struct WarmupInput {
  std::vector<uint8_t> pixels;
  Observation observation;
};
WarmupInput MakeWarmupInput(const Engine& engine) {
  WarmupInput w;
  const int size = engine.config().vision.image_size;
  w.pixels.resize(static_cast<size_t>(size) * size * 3);
  for (size_t i = 0; i < w.pixels.size(); ++i) w.pixels[i] = static_cast<uint8_t>((i * 7) % 251);
  w.observation.images.push_back(NamedImage{engine.config().camera_names[0], size, size, w.pixels.data()});
  w.observation.state.assign(engine.robot_state_dim(), 0.0f);
  return w;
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
  absl::StatusOr<Device> device = ParseDevice(absl::GetFlag(FLAGS_device));
  if (!device.ok()) return BadFlag(absl::StrCat("--device: ", device.status().message()));
  eo.device = *device;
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
  if (max_episodes < 1) return BadFlag("--max_episodes must be at least 1");
  if (cache_limit < 1) return BadFlag("--episode_cache_limit_bytes must be positive");
  if (ttl <= absl::ZeroDuration()) return BadFlag("--episode_ttl must be positive (or inf)");
  if (max_receive < 1024 || max_receive > INT32_MAX) return BadFlag("--max_receive_bytes must be in 1024..2147483647");
  if (max_queue < 1) return BadFlag("--max_queue must be at least 1");
  if (warmup_acts < 0) return BadFlag("--warmup_acts must not be negative");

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
      Metrics::Create({absl::GetFlag(FLAGS_metrics_listen), BLURR_VERSION, BLURR_GIT_REVISION});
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

  // ---- load the engine on its worker thread ----
  EpisodeStoreOptions sto;
  sto.max_episodes = max_episodes;
  sto.cache_limit_bytes = static_cast<size_t>(cache_limit);
  sto.idle_ttl = ttl;
  Metrics* m = metrics->get();
  sto.on_removal = [m](EpisodeRemoval reason) { m->RecordEpisodeRemoval(reason); };
  EpisodeStore store(sto);

  std::unique_ptr<Engine> engine;
  SchedulerOptions sco;
  sco.max_queue = max_queue;
  sco.on_queue_depth = [m](int depth) { m->SetQueueDepth(depth); };
  sco.on_batch = [m, &engine](const SchedulerBatchInfo& batch) {
    m->RecordBatch(batch.size);
    m->SetDeviceMemory(engine->backend().MemoryStats());
  };
  const absl::Time load_start = absl::Now();
  absl::StatusOr<std::unique_ptr<Scheduler>> scheduler =
      Scheduler::Create(sco, [&]() -> absl::StatusOr<ActBatchFn> {
        BLURR_ASSIGN_OR_RETURN(engine, Engine::Create(eo));
        return RunActsOneByOne(engine.get());
      });
  if (!scheduler.ok()) {
    std::fprintf(stderr, "blurr-server: cannot load the model: %s\n",
                 std::string(scheduler.status().message()).c_str());
    server->Shutdown(std::chrono::system_clock::now());
    return 1;
  }
  BLURR_LOG(INFO) << "model loaded in " << absl::FormatDuration(absl::Now() - load_start);
  service.Attach(engine.get(), &store, scheduler->get());

  // ---- warm up ----
  if (warmup_acts > 0 && !shutdown.HasBeenNotified()) {
    const absl::Time warm_start = absl::Now();
    WarmupInput input = MakeWarmupInput(*engine);
    absl::StatusOr<std::unique_ptr<Episode>> episode = absl::UnknownError("unset");
    absl::Status warm = (*scheduler)->RunOnWorker([&] {
      episode = engine->StartEpisode("warm up", InferenceOptionsFromPreset(preset).value(), 0);
    });
    if (warm.ok()) warm = episode.status();
    for (int i = 0; warm.ok() && i < warmup_acts && !shutdown.HasBeenNotified(); ++i) {
      absl::Status act;
      warm = (*scheduler)->RunOnWorker([&] { act = engine->Act(**episode, input.observation).status(); });
      if (warm.ok()) warm = act;
    }
    if (!warm.ok()) {
      std::fprintf(stderr, "blurr-server: warm-up failed: %s\n", std::string(warm.message()).c_str());
      server->Shutdown(std::chrono::system_clock::now());
      return 1;
    }
    (void)(*scheduler)->RunOnWorker([&] { episode = absl::UnknownError("released"); });
    BLURR_LOG(INFO) << "warm-up: " << warmup_acts << " Acts in " << absl::FormatDuration(absl::Now() - warm_start);
  }

  // ---- serve ----
  if (!shutdown.HasBeenNotified()) {
    service.SetServing();
    health->SetServingStatus("", true);
    health->SetServingStatus(kServiceName, true);
    BLURR_LOG(INFO) << "serving " << engine->model_identity() << " on " << engine->backend().Name();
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
  (void)(*scheduler)->RunOnWorker([&] {
    store.Clear();
    engine.reset();
  });
  (*scheduler)->Shutdown();
  BLURR_LOG(INFO) << "drained; exiting";
  return 0;
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) {
  if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-server", blurr::kUsage, "server/"); rc >= 0) return rc;
  return blurr::Run();
}
