#include "tests/client/subprocess.h"

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstring>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"
#include "absl/time/clock.h"

namespace blurr::testing {
namespace {

// fork + exec with stdout (and optionally stderr) on pipes; the child gets no other inherited fd.
absl::StatusOr<pid_t> Spawn(const std::vector<std::string>& argv, int* out_fd, int* err_fd) {
  if (argv.empty()) return absl::InvalidArgumentError("empty command");
  int out[2], err[2] = {-1, -1};
  if (pipe2(out, O_CLOEXEC) != 0) return absl::InternalError(absl::StrCat("pipe: ", std::strerror(errno)));
  if (err_fd != nullptr && pipe2(err, O_CLOEXEC) != 0) {
    close(out[0]);
    close(out[1]);
    return absl::InternalError(absl::StrCat("pipe: ", std::strerror(errno)));
  }
  std::vector<char*> cargv;
  for (const std::string& a : argv) cargv.push_back(const_cast<char*>(a.c_str()));
  cargv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid < 0) return absl::InternalError(absl::StrCat("fork: ", std::strerror(errno)));
  if (pid == 0) {
    dup2(out[1], STDOUT_FILENO);
    if (err_fd != nullptr) dup2(err[1], STDERR_FILENO);
    execv(cargv[0], cargv.data());
    _exit(127);
  }
  close(out[1]);
  *out_fd = out[0];
  if (err_fd != nullptr) {
    close(err[1]);
    *err_fd = err[0];
  }
  return pid;
}

// Waits for `pid` up to `timeout`; true when it was reaped (status in *status).
bool WaitFor(pid_t pid, absl::Duration timeout, int* status) {
  const absl::Time deadline = absl::Now() + timeout;
  while (true) {
    const pid_t r = waitpid(pid, status, WNOHANG);
    if (r == pid) return true;
    if (r < 0 && errno != EINTR) return true;  // not our child any more: nothing to reap
    if (absl::Now() >= deadline) return false;
    absl::SleepFor(absl::Milliseconds(10));
  }
}

void KillAndReap(pid_t pid) {
  int status = 0;
  kill(pid, SIGTERM);
  if (!WaitFor(pid, absl::Seconds(10), &status)) {
    kill(pid, SIGKILL);
    WaitFor(pid, absl::Seconds(10), &status);
  }
}

}  // namespace

absl::StatusOr<std::unique_ptr<ServerProcess>> ServerProcess::Start(const std::string& binary,
                                                                    const std::vector<std::string>& args,
                                                                    absl::Duration startup_timeout) {
  if (access(binary.c_str(), X_OK) != 0) return absl::NotFoundError(absl::StrCat(binary, " is not built"));
  std::vector<std::string> argv = {binary};
  argv.insert(argv.end(), args.begin(), args.end());
  std::unique_ptr<ServerProcess> p(new ServerProcess());
  auto pid = Spawn(argv, &p->stdout_fd_, nullptr);
  if (!pid.ok()) return pid.status();
  p->pid_ = *pid;

  const absl::Time deadline = absl::Now() + startup_timeout;
  std::string seen;
  size_t scanned = 0;
  while (p->address_.empty()) {
    const int64_t left_ms = absl::ToInt64Milliseconds(deadline - absl::Now());
    if (left_ms <= 0) break;
    pollfd fd = {p->stdout_fd_, POLLIN, 0};
    if (poll(&fd, 1, static_cast<int>(std::min<int64_t>(left_ms, 200))) <= 0) continue;
    char buf[4096];
    const ssize_t n = read(p->stdout_fd_, buf, sizeof(buf));
    if (n <= 0) break;  // the server exited (or closed stdout) before listening
    seen.append(buf, static_cast<size_t>(n));
    // Complete lines only: the address may arrive in two reads.
    for (size_t end; p->address_.empty() && (end = seen.find('\n', scanned)) != std::string::npos;) {
      absl::string_view line(seen.data() + scanned, end - scanned);
      scanned = end + 1;
      if (absl::ConsumePrefix(&line, "listening on ")) p->address_ = std::string(absl::StripSuffix(line, "\r"));
    }
  }
  if (p->address_.empty()) {
    // The destructor kills and reaps the child.
    return absl::DeadlineExceededError(
        absl::StrCat(binary, " did not print 'listening on HOST:PORT' in time; its stdout was: ", seen));
  }
  const int fd = p->stdout_fd_;
  p->drain_ = std::thread([fd] {
    char buf[4096];
    while (read(fd, buf, sizeof(buf)) > 0) {
    }
  });
  return p;
}

ServerProcess::~ServerProcess() {
  if (pid_ > 0) KillAndReap(pid_);
  if (drain_.joinable()) drain_.join();  // EOF once the server is gone
  if (stdout_fd_ >= 0) close(stdout_fd_);
}

absl::StatusOr<CommandResult> RunCommand(const std::vector<std::string>& argv, absl::Duration timeout) {
  int out_fd = -1, err_fd = -1;
  auto pid = Spawn(argv, &out_fd, &err_fd);
  if (!pid.ok()) return pid.status();
  CommandResult result;
  const absl::Time deadline = absl::Now() + timeout;
  bool out_open = true, err_open = true, timed_out = false;
  while (out_open || err_open) {
    const int64_t left_ms = absl::ToInt64Milliseconds(deadline - absl::Now());
    if (left_ms <= 0) {
      timed_out = true;
      break;
    }
    pollfd fds[2] = {{out_open ? out_fd : -1, POLLIN, 0}, {err_open ? err_fd : -1, POLLIN, 0}};
    if (poll(fds, 2, static_cast<int>(std::min<int64_t>(left_ms, 200))) <= 0) continue;
    char buf[4096];
    for (int i = 0; i < 2; ++i) {
      if (fds[i].fd < 0 || (fds[i].revents & (POLLIN | POLLHUP | POLLERR)) == 0) continue;
      const ssize_t n = read(fds[i].fd, buf, sizeof(buf));
      if (n <= 0) {
        (i == 0 ? out_open : err_open) = false;
      } else {
        (i == 0 ? result.out : result.err).append(buf, static_cast<size_t>(n));
      }
    }
  }
  int status = 0;
  if (timed_out) {
    kill(*pid, SIGKILL);
    WaitFor(*pid, absl::Seconds(10), &status);
    result.exit_code = -1;
  } else if (!WaitFor(*pid, absl::Seconds(10), &status)) {
    kill(*pid, SIGKILL);
    WaitFor(*pid, absl::Seconds(10), &status);
    result.exit_code = -1;
  } else {
    result.exit_code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  }
  close(out_fd);
  close(err_fd);
  return result;
}

}  // namespace blurr::testing
