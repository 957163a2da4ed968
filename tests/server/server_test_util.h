// Helpers for the server tests: a real blurr-server child process on a free port, and real gRPC
// clients talking to it. Every wait is bounded; the child is killed when its handle goes away (and
// by the kernel if the test process dies first). BLURR_SERVER_TEST_WRAPPER="valgrind -q" (say)
// runs the server under a tool.
#pragma once

#include <sys/types.h>

#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "blurr/v1/policy_service.grpc.pb.h"
#include "grpc/health/v1/health.grpc.pb.h"

namespace blurr::testing {

class ServerProcess {
 public:
  // Starts blurr-server with `--synthetic pi0-tiny --listen 127.0.0.1:0 --metrics_listen
  // 127.0.0.1:0` plus `args`, and waits for its "listening on" line. Null (with the reason in
  // `error`) if it exits or prints nothing within `timeout`.
  static std::unique_ptr<ServerProcess> Start(const std::vector<std::string>& args, std::string* error,
                                              absl::Duration timeout = absl::Seconds(60));
  // Runs blurr-server with exactly `args` and returns its exit code (-1 on timeout, then killed).
  static int RunToExit(const std::vector<std::string>& args, absl::Duration timeout = absl::Seconds(30));
  // The same, with everything it wrote to stderr in `stderr_text`.
  static int RunToExit(const std::vector<std::string>& args, std::string* stderr_text,
                       absl::Duration timeout = absl::Seconds(30));
  ~ServerProcess();

  const std::string& address() const { return address_; }
  int port() const { return port_; }
  // "127.0.0.1:NNNN" of /metrics, once printed (it follows the listening line).
  std::string metrics_address(absl::Duration timeout = absl::Seconds(10));
  pid_t pid() const { return pid_; }

  void Signal(int sig);
  // The exit code, or nullopt if still running after `timeout`. A death by signal is 128 + signal.
  std::optional<int> WaitExit(absl::Duration timeout);

 private:
  ServerProcess() = default;
  void ReadLoop(int fd);
  // The first stdout line starting with `prefix`, waiting up to `timeout`.
  std::optional<std::string> WaitLine(const std::string& prefix, absl::Duration timeout);

  pid_t pid_ = -1;
  std::optional<int> exit_code_;
  std::string address_;
  int port_ = 0;
  std::thread reader_;
  absl::Mutex mu_;
  std::vector<std::string> lines_ ABSL_GUARDED_BY(mu_);
  bool eof_ ABSL_GUARDED_BY(mu_) = false;
};

// An insecure channel to `address` (or with `credentials` and channel `args`).
std::shared_ptr<grpc::Channel> Connect(const std::string& address,
                                       std::shared_ptr<grpc::ChannelCredentials> credentials = nullptr,
                                       const grpc::ChannelArguments* args = nullptr);
std::unique_ptr<v1::PolicyService::Stub> PolicyStub(const std::shared_ptr<grpc::Channel>& channel);

// A client context with a deadline (every test call has one).
std::unique_ptr<grpc::ClientContext> Context(absl::Duration deadline = absl::Seconds(20));

// What observations must look like, from GetServerInfo.
struct ModelShape {
  std::vector<std::string> cameras;
  int image_size = 0;
  int state_dim = 0;
  int horizon = 0;
  int action_dim = 0;
  int model_action_dim = 0;
};
ModelShape ShapeOf(const v1::GetServerInfoResponse& info);

// A valid observation: a RAW_RGB8 image of `width` x `height` on the first camera (pixels and
// state drawn from `seed`).
v1::Observation MakeObservation(const ModelShape& shape, uint32_t seed, int width = 40, int height = 30);
v1::ActRequest MakeActRequest(const std::string& episode_id, const ModelShape& shape, uint32_t seed);

// Plain HTTP GET of http://address/path; the body, or "" on failure.
std::string HttpGet(const std::string& address, const std::string& path);
// The value of the sample `series` (exact text before the value, e.g.
// `blurr_requests_total{code="OK",rpc="Act"}`), or nullopt.
std::optional<double> MetricValue(const std::string& exposition, const std::string& series);

// grpc.health.v1 Check of `service` ("" = the server); UNKNOWN on a failed call.
grpc::health::v1::HealthCheckResponse::ServingStatus HealthStatus(const std::shared_ptr<grpc::Channel>& channel,
                                                                  const std::string& service);

// A server started with `args` (ServerProcess::Start), a channel to it once it reports SERVING
// (bounded wait, 30 s) and the model's shape from GetServerInfo: what a suite-wide fixture holds.
struct ServingServer {
  std::unique_ptr<ServerProcess> process;
  std::shared_ptr<grpc::Channel> channel;
  ModelShape shape;
};
// nullopt with *error set when the server did not start or GetServerInfo failed.
std::optional<ServingServer> StartServing(const std::vector<std::string>& args, std::string* error);

// Runs `cmd` with /bin/sh; true when it exits 0.
bool Shell(const std::string& cmd);

}  // namespace blurr::testing
