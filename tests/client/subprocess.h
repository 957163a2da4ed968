// Child processes for the client's end-to-end tests: the real blurr-server on a free port, and
// one-shot commands (blurr-cli) with their output. Every child is killed and reaped by the time its
// owner is destroyed; every wait is bounded.
#pragma once

#include <sys/types.h>

#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"

namespace blurr::testing {

// A running `blurr-server ... --listen 127.0.0.1:0`, started once it printed
// `listening on 127.0.0.1:PORT` on stdout.
class ServerProcess {
 public:
  static absl::StatusOr<std::unique_ptr<ServerProcess>> Start(const std::string& binary,
                                                              const std::vector<std::string>& args,
                                                              absl::Duration startup_timeout);
  ~ServerProcess();  // SIGTERM, up to 10 s to exit, then SIGKILL; always reaped
  ServerProcess(const ServerProcess&) = delete;
  ServerProcess& operator=(const ServerProcess&) = delete;

  const std::string& address() const { return address_; }  // "127.0.0.1:PORT"
  pid_t pid() const { return pid_; }

 private:
  ServerProcess() = default;
  pid_t pid_ = -1;
  int stdout_fd_ = -1;
  std::string address_;
  std::thread drain_;  // keeps reading stdout so the server never blocks on a full pipe
};

struct CommandResult {
  int exit_code = -1;  // -1: killed (timeout or signal)
  std::string out;     // stdout
  std::string err;     // stderr
};

// Runs argv[0] with argv; kills it at `timeout`.
absl::StatusOr<CommandResult> RunCommand(const std::vector<std::string>& argv, absl::Duration timeout);

}  // namespace blurr::testing
