#include "tests/server/server_test_util.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <random>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"

#ifndef BLURR_SERVER_BINARY
#error "BLURR_SERVER_BINARY must name the blurr-server executable"
#endif

namespace blurr::testing {
namespace {

// fork + exec with stdout (and, given `stderr_fd`, stderr) on a pipe; the child dies with the
// parent. Returns the pid, or -1.
pid_t Spawn(const std::vector<std::string>& args, int* stdout_fd, int* stderr_fd = nullptr) {
  // BLURR_SERVER_TEST_WRAPPER runs the server under a tool, e.g. "valgrind --error-exitcode=99".
  std::vector<std::string> argv_storage;
  if (const char* wrapper = std::getenv("BLURR_SERVER_TEST_WRAPPER"); wrapper != nullptr) {
    for (absl::string_view w : absl::StrSplit(wrapper, ' ', absl::SkipEmpty())) argv_storage.emplace_back(w);
  }
  argv_storage.push_back(BLURR_SERVER_BINARY);
  argv_storage.insert(argv_storage.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (std::string& a : argv_storage) argv.push_back(a.data());
  argv.push_back(nullptr);
  int fds[2];
  int err_fds[2] = {-1, -1};
  if (pipe2(fds, O_CLOEXEC) != 0) return -1;
  if (stderr_fd != nullptr && pipe2(err_fds, O_CLOEXEC) != 0) {
    close(fds[0]);
    close(fds[1]);
    return -1;
  }
  const pid_t parent = getpid();
  const pid_t pid = fork();
  if (pid == 0) {
    // Only async-signal-safe calls from here to exec.
    prctl(PR_SET_PDEATHSIG, SIGKILL);
    if (getppid() != parent) _exit(127);
    dup2(fds[1], STDOUT_FILENO);
    if (err_fds[1] >= 0) dup2(err_fds[1], STDERR_FILENO);
    execvp(argv[0], argv.data());
    _exit(127);
  }
  close(fds[1]);
  if (err_fds[1] >= 0) close(err_fds[1]);
  if (pid < 0) {
    close(fds[0]);
    if (err_fds[0] >= 0) close(err_fds[0]);
    return -1;
  }
  *stdout_fd = fds[0];
  if (stderr_fd != nullptr) *stderr_fd = err_fds[0];
  return pid;
}

std::optional<int> DecodeWait(int status) {
  if (WIFEXITED(status)) return WEXITSTATUS(status);
  if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
  return std::nullopt;
}

}  // namespace

std::unique_ptr<ServerProcess> ServerProcess::Start(const std::vector<std::string>& args, std::string* error,
                                                    absl::Duration timeout) {
  std::vector<std::string> full = {"--synthetic", "pi0-tiny", "--listen", "127.0.0.1:0", "--metrics_listen",
                                   "127.0.0.1:0"};
  full.insert(full.end(), args.begin(), args.end());
  std::unique_ptr<ServerProcess> p(new ServerProcess());
  int fd = -1;
  p->pid_ = Spawn(full, &fd);
  if (p->pid_ < 0) {
    *error = "fork failed";
    return nullptr;
  }
  p->reader_ = std::thread([raw = p.get(), fd] { raw->ReadLoop(fd); });
  std::optional<std::string> line = p->WaitLine("listening on ", timeout);
  if (!line.has_value()) {
    *error = "blurr-server printed no 'listening on' line";
    return nullptr;  // the destructor kills it
  }
  p->address_ = std::string(absl::StripPrefix(*line, "listening on "));
  const size_t colon = p->address_.rfind(':');
  if (colon == std::string::npos || !absl::SimpleAtoi(p->address_.substr(colon + 1), &p->port_) || p->port_ <= 0) {
    *error = "cannot parse '" + *line + "'";
    return nullptr;
  }
  return p;
}

int ServerProcess::RunToExit(const std::vector<std::string>& args, absl::Duration timeout) {
  std::unique_ptr<ServerProcess> p(new ServerProcess());
  int fd = -1;
  p->pid_ = Spawn(args, &fd);
  if (p->pid_ < 0) return -1;
  p->reader_ = std::thread([raw = p.get(), fd] { raw->ReadLoop(fd); });
  const std::optional<int> code = p->WaitExit(timeout);
  return code.value_or(-1);
}

int ServerProcess::RunToExit(const std::vector<std::string>& args, std::string* stderr_text,
                             absl::Duration timeout) {
  std::unique_ptr<ServerProcess> p(new ServerProcess());
  int fd = -1;
  int err_fd = -1;
  p->pid_ = Spawn(args, &fd, &err_fd);
  if (p->pid_ < 0) return -1;
  p->reader_ = std::thread([raw = p.get(), fd] { raw->ReadLoop(fd); });
  std::thread err_reader([err_fd, stderr_text] {
    char buf[4096];
    while (true) {
      const ssize_t n = read(err_fd, buf, sizeof(buf));
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) break;
      stderr_text->append(buf, static_cast<size_t>(n));
    }
    close(err_fd);
  });
  const std::optional<int> code = p->WaitExit(timeout);
  err_reader.join();  // the pipe closes when the child is gone
  return code.value_or(-1);
}

ServerProcess::~ServerProcess() {
  if (pid_ > 0 && !exit_code_.has_value()) {
    kill(pid_, SIGKILL);
    int status = 0;
    waitpid(pid_, &status, 0);
  }
  if (reader_.joinable()) reader_.join();
}

void ServerProcess::ReadLoop(int fd) {
  std::string partial;
  char buf[4096];
  while (true) {
    const ssize_t n = read(fd, buf, sizeof(buf));
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) break;
    partial.append(buf, static_cast<size_t>(n));
    size_t nl;
    while ((nl = partial.find('\n')) != std::string::npos) {
      std::string line = partial.substr(0, nl);
      partial.erase(0, nl + 1);
      std::fprintf(stderr, "[blurr-server stdout] %s\n", line.c_str());
      absl::MutexLock lock(&mu_);
      lines_.push_back(std::move(line));
    }
  }
  close(fd);
  absl::MutexLock lock(&mu_);
  eof_ = true;
}

std::optional<std::string> ServerProcess::WaitLine(const std::string& prefix, absl::Duration timeout) {
  absl::MutexLock lock(&mu_);
  std::optional<std::string> found;
  auto ready = [&]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    for (const std::string& l : lines_) {
      if (absl::StartsWith(l, prefix)) {
        found = l;
        return true;
      }
    }
    return eof_;
  };
  mu_.AwaitWithTimeout(absl::Condition(&ready), timeout);
  ready();
  return found;
}

std::string ServerProcess::metrics_address(absl::Duration timeout) {
  std::optional<std::string> line = WaitLine("metrics on ", timeout);
  return line.has_value() ? std::string(absl::StripPrefix(*line, "metrics on ")) : "";
}

void ServerProcess::Signal(int sig) {
  if (pid_ > 0 && !exit_code_.has_value()) kill(pid_, sig);
}

std::optional<int> ServerProcess::WaitExit(absl::Duration timeout) {
  if (exit_code_.has_value()) return exit_code_;
  const absl::Time end = absl::Now() + timeout;
  while (true) {
    int status = 0;
    const pid_t r = waitpid(pid_, &status, WNOHANG);
    if (r == pid_) {
      exit_code_ = DecodeWait(status);
      if (!exit_code_.has_value()) exit_code_ = -1;
      return exit_code_;
    }
    if (absl::Now() >= end) {
      kill(pid_, SIGKILL);
      waitpid(pid_, &status, 0);
      exit_code_ = -1;
      return std::nullopt;
    }
    absl::SleepFor(absl::Milliseconds(10));
  }
}

std::shared_ptr<grpc::Channel> Connect(const std::string& address,
                                       std::shared_ptr<grpc::ChannelCredentials> credentials,
                                       const grpc::ChannelArguments* args) {
  if (credentials == nullptr) credentials = grpc::InsecureChannelCredentials();
  grpc::ChannelArguments channel_args;
  if (args != nullptr) channel_args = *args;
  channel_args.SetMaxReceiveMessageSize(64 << 20);
  return grpc::CreateCustomChannel(address, credentials, channel_args);
}

std::unique_ptr<v1::PolicyService::Stub> PolicyStub(const std::shared_ptr<grpc::Channel>& channel) {
  return v1::PolicyService::NewStub(channel);
}

std::unique_ptr<grpc::ClientContext> Context(absl::Duration deadline) {
  auto ctx = std::make_unique<grpc::ClientContext>();
  ctx->set_deadline(absl::ToChronoTime(absl::Now() + deadline));
  return ctx;
}

std::optional<ServingServer> StartServing(const std::vector<std::string>& args, std::string* error) {
  ServingServer s;
  s.process = ServerProcess::Start(args, error);
  if (s.process == nullptr) return std::nullopt;
  s.channel = Connect(s.process->address());
  // Wait for SERVING (warm-up runs first), bounded.
  for (int i = 0; i < 600 && HealthStatus(s.channel, "") != grpc::health::v1::HealthCheckResponse::SERVING; ++i) {
    absl::SleepFor(absl::Milliseconds(50));
  }
  v1::GetServerInfoResponse info;
  auto ctx = Context();
  if (const grpc::Status st = PolicyStub(s.channel)->GetServerInfo(ctx.get(), {}, &info); !st.ok()) {
    *error = absl::StrCat("GetServerInfo: ", st.error_message());
    return std::nullopt;
  }
  s.shape = ShapeOf(info);
  return s;
}

ModelShape ShapeOf(const v1::GetServerInfoResponse& info) {
  ModelShape s;
  s.cameras.assign(info.cameras().begin(), info.cameras().end());
  s.image_size = info.image_width();
  s.state_dim = info.state_dim();
  s.horizon = info.horizon();
  s.action_dim = info.action_dim();
  s.model_action_dim = info.model_action_dim();
  return s;
}

v1::Observation MakeObservation(const ModelShape& shape, uint32_t seed, int width, int height) {
  std::mt19937 rng(seed);
  v1::Observation obs;
  v1::Image* image = obs.add_images();
  image->set_camera(shape.cameras.at(0));
  image->set_width(width);
  image->set_height(height);
  image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  std::string data(static_cast<size_t>(width) * height * 3, '\0');
  for (char& c : data) c = static_cast<char>(rng() & 0xFF);
  image->set_data(std::move(data));
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  for (int i = 0; i < shape.state_dim; ++i) obs.add_state(u(rng));
  return obs;
}

v1::ActRequest MakeActRequest(const std::string& episode_id, const ModelShape& shape, uint32_t seed) {
  v1::ActRequest req;
  req.set_episode_id(episode_id);
  *req.mutable_observation() = MakeObservation(shape, seed);
  return req;
}

std::string HttpGet(const std::string& address, const std::string& path) {
  const size_t colon = address.rfind(':');
  int port = 0;
  if (colon == std::string::npos || !absl::SimpleAtoi(address.substr(colon + 1), &port)) return "";
  const int fd = socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
  if (fd < 0) return "";
  timeval tv{5, 0};
  setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv));
  setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof(tv));
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  inet_pton(AF_INET, address.substr(0, colon).c_str(), &addr.sin_addr);
  std::string response;
  if (connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0) {
    const std::string request = absl::StrCat("GET ", path, " HTTP/1.0\r\nHost: ", address, "\r\n\r\n");
    if (send(fd, request.data(), request.size(), 0) == static_cast<ssize_t>(request.size())) {
      char buf[8192];
      ssize_t n;
      while ((n = recv(fd, buf, sizeof(buf), 0)) > 0) response.append(buf, static_cast<size_t>(n));
    }
  }
  close(fd);
  const size_t body = response.find("\r\n\r\n");
  return body == std::string::npos ? "" : response.substr(body + 4);
}

std::optional<double> MetricValue(const std::string& exposition, const std::string& series) {
  for (absl::string_view line : absl::StrSplit(exposition, '\n')) {
    if (!absl::ConsumePrefix(&line, series) || !absl::ConsumePrefix(&line, " ")) continue;
    double v = 0;
    if (absl::SimpleAtod(line, &v)) return v;
  }
  return std::nullopt;
}

grpc::health::v1::HealthCheckResponse::ServingStatus HealthStatus(const std::shared_ptr<grpc::Channel>& channel,
                                                                  const std::string& service) {
  auto stub = grpc::health::v1::Health::NewStub(channel);
  grpc::health::v1::HealthCheckRequest req;
  req.set_service(service);
  grpc::health::v1::HealthCheckResponse resp;
  auto ctx = Context(absl::Seconds(5));
  const grpc::Status s = stub->Check(ctx.get(), req, &resp);
  return s.ok() ? resp.status() : grpc::health::v1::HealthCheckResponse::UNKNOWN;
}

bool Shell(const std::string& cmd) { return std::system(cmd.c_str()) == 0; }

}  // namespace blurr::testing
