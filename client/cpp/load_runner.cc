#include "client/cpp/load_runner.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <numeric>
#include <thread>
#include <utility>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/synchronization/mutex.h"
#include "tools/image_io.h"

namespace blurr {
namespace {

using Clock = std::chrono::steady_clock;

double SecondsSince(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

struct RobotResult {
  std::vector<double> client, engine, server, overhead;
  Clock::time_point last_done{};  // when its last recorded Act returned
  int64_t acts_ok = 0;
  int64_t batch_size_sum = 0;
  int max_batch_size = 0;
  std::map<std::string, int64_t> errors;
  void CountError(const absl::Status& s) { ++errors[StatusCodeName(s.code())]; }
  // A recorded Act that returned `response` after `client_s` seconds at the client.
  void Record(double client_s, const v1::ActResponse& response) {
    ++acts_ok;
    client.push_back(client_s);
    engine.push_back(response.timing().engine_s());
    server.push_back(response.timing().total_s());
    overhead.push_back(client_s - response.timing().engine_s());
    batch_size_sum += response.timing().batch_size();
    max_batch_size = std::max(max_batch_size, response.timing().batch_size());
  }
};

// Shared start line: every robot starts its episode and warms up, then all record together.
class StartLine {
 public:
  explicit StartLine(int robots) : waiting_(robots) {}
  // Called once by each robot; returns when all robots arrived, with the end of the recorded phase.
  Clock::time_point ArriveAndWait(absl::Duration duration) {
    absl::MutexLock lock(&mu_);
    if (--waiting_ == 0) {
      end_ = Clock::now() + absl::ToChronoNanoseconds(duration);
      start_ = Clock::now();
    }
    mu_.Await(absl::Condition(+[](int* waiting) { return *waiting == 0; }, &waiting_));
    return end_;
  }
  Clock::time_point start() {
    absl::MutexLock lock(&mu_);
    return start_;
  }

 private:
  absl::Mutex mu_;
  int waiting_ ABSL_GUARDED_BY(mu_);
  Clock::time_point start_ ABSL_GUARDED_BY(mu_);
  Clock::time_point end_ ABSL_GUARDED_BY(mu_);
};

// The observation of robot (or env) `index`, built once: the load measures serving, not image
// generation.
v1::ActRequest MakeRobotRequest(const std::string& episode_id, int index, const LoadOptions& options,
                                const std::vector<std::string>& cameras, int state_dim) {
  v1::ActRequest request;
  request.set_episode_id(episode_id);
  for (int c = 0; c < options.cameras && c < static_cast<int>(cameras.size()); ++c) {
    RgbImage image = MakeSyntheticImage(options.image_width, options.image_height, 100 * index + c);
    AddRgbImage(cameras[c], image.width, image.height, image.pixels, request.mutable_observation());
  }
  for (int i = 0; i < state_dim; ++i) {
    request.mutable_observation()->add_state(std::sin(0.7f * static_cast<float>(i + index)));
  }
  return request;
}

v1::StartEpisodeRequest MakeStartRequest(const std::string& episode_id, int index, const LoadOptions& options) {
  v1::StartEpisodeRequest start;
  start.set_episode_id(episode_id);
  start.set_instruction(options.instruction);
  *start.mutable_options() = options.inference;
  start.set_noise_seed(1000 + index);
  start.set_has_noise_seed(true);
  return start;
}

void RunRobot(int index, const PolicyClientOptions& client_options, const LoadOptions& options,
              const std::vector<std::string>& cameras, int state_dim, StartLine* start_line, RobotResult* out) {
  // Every path through here arrives exactly once, or the other robots would wait for ever.
  auto arrive = [&]() { return start_line->ArriveAndWait(options.duration); };
  auto client = PolicyClient::Create(client_options);
  if (!client.ok()) {
    out->CountError(client.status());
    arrive();
    return;
  }
  const v1::StartEpisodeRequest start = MakeStartRequest(absl::StrCat(NewEpisodeId(), "-robot", index), index, options);
  auto episode = (*client)->StartEpisode(start, options.call);
  if (!episode.ok()) {
    out->CountError(episode.status());
    arrive();
    return;
  }

  v1::ActRequest request = MakeRobotRequest(episode->episode_id(), index, options, cameras, state_dim);

  for (int i = 0; i < options.warmup_acts; ++i) {
    if (auto r = (*client)->Act(request, options.call); !r.ok()) out->CountError(r.status());
  }
  const Clock::time_point end = arrive();

  for (int64_t n = 0; n < options.max_acts_per_robot && Clock::now() < end; ++n) {
    const Clock::time_point t0 = Clock::now();
    request.set_capture_timestamp_ns(absl::GetCurrentTimeNanos());
    auto response = (*client)->Act(request, options.call);
    const double client_s = SecondsSince(t0);
    if (!response.ok()) {
      out->CountError(response.status());
      if (response.status().code() == absl::StatusCode::kNotFound) {
        // Evicted or expired: start the episode again and go on.
        if (auto again = (*client)->StartEpisode(start, options.call); !again.ok()) out->CountError(again.status());
      }
      continue;
    }
    out->last_done = Clock::now();
    out->Record(client_s, *response);
  }
  if (auto r = (*client)->EndEpisode(episode->episode_id(), options.call); !r.ok()) out->CountError(r.status());
}

// Lock-step: one client, options.robots episodes, one BatchAct of all of them per step. Items are
// recorded as RunRobot records Acts; `steps` gets each call's latency.
void RunLockstep(const PolicyClientOptions& client_options, const LoadOptions& options,
                 const std::vector<std::string>& cameras, int state_dim, RobotResult* out, std::vector<double>* steps,
                 Clock::time_point* start_time) {
  *start_time = Clock::now();
  auto client = PolicyClient::Create(client_options);
  if (!client.ok()) {
    out->CountError(client.status());
    return;
  }
  const std::string prefix = NewEpisodeId();
  std::vector<v1::StartEpisodeRequest> starts;
  v1::BatchActRequest batch;
  // Item i of every step is env i's Act, under the ID chosen here: an env whose start failed keeps
  // its item, which fails NOT_FOUND, and is started again then.
  for (int i = 0; i < options.robots; ++i) {
    starts.push_back(MakeStartRequest(absl::StrCat(prefix, "-env", i), i, options));
    if (auto episode = (*client)->StartEpisode(starts.back(), options.call); !episode.ok()) {
      out->CountError(episode.status());
    }
    *batch.add_requests() = MakeRobotRequest(starts.back().episode_id(), i, options, cameras, state_dim);
  }
  auto step = [&](bool record) {
    for (v1::ActRequest& r : *batch.mutable_requests()) r.set_capture_timestamp_ns(absl::GetCurrentTimeNanos());
    const Clock::time_point t0 = Clock::now();
    auto items = (*client)->BatchAct(batch, options.call);
    const double call_s = SecondsSince(t0);
    if (!items.ok()) {
      out->CountError(items.status());
      return;
    }
    if (record) {
      steps->push_back(call_s);
      out->last_done = Clock::now();
    }
    for (size_t i = 0; i < items->size(); ++i) {
      const absl::StatusOr<v1::ActResponse>& item = (*items)[i];
      if (!item.ok()) {
        out->CountError(item.status());
        if (item.status().code() == absl::StatusCode::kNotFound) {
          if (auto again = (*client)->StartEpisode(starts[i], options.call); !again.ok()) {
            out->CountError(again.status());
          }
        }
        continue;
      }
      if (record) out->Record(call_s, *item);
    }
  };
  for (int i = 0; i < options.warmup_acts; ++i) step(false);
  *start_time = Clock::now();
  const Clock::time_point end = *start_time + absl::ToChronoNanoseconds(options.duration);
  for (int64_t n = 0; n < options.max_acts_per_robot && Clock::now() < end; ++n) step(true);
  for (const v1::ActRequest& r : batch.requests()) {
    if (auto e = (*client)->EndEpisode(r.episode_id(), options.call); !e.ok()) out->CountError(e.status());
  }
}

nlohmann::json SummaryToJson(const LatencySummary& s) {
  return {{"count", s.count}, {"mean_s", s.mean}, {"min_s", s.min}, {"p50_s", s.p50},
          {"p90_s", s.p90},   {"p99_s", s.p99},   {"max_s", s.max}};
}

std::string SummaryLine(absl::string_view name, const LatencySummary& s) {
  return absl::StrFormat("  %-34s p50 %8.3f  p90 %8.3f  p99 %8.3f  mean %8.3f  max %8.3f ms\n", name, 1e3 * s.p50,
                         1e3 * s.p90, 1e3 * s.p99, 1e3 * s.mean, 1e3 * s.max);
}

}  // namespace

LatencySummary Summarize(std::vector<double> samples) {
  LatencySummary s;
  if (samples.empty()) return s;
  std::sort(samples.begin(), samples.end());
  const size_t n = samples.size();
  auto rank = [&](double p) {
    size_t k = static_cast<size_t>(std::ceil(p / 100.0 * static_cast<double>(n)));
    return samples[std::clamp<size_t>(k, 1, n) - 1];
  };
  s.count = static_cast<int64_t>(n);
  s.mean = std::accumulate(samples.begin(), samples.end(), 0.0) / static_cast<double>(n);
  s.min = samples.front();
  s.max = samples.back();
  s.p50 = rank(50);
  s.p90 = rank(90);
  s.p99 = rank(99);
  return s;
}

absl::StatusOr<LoadReport> RunLoad(const PolicyClientOptions& client_options, const LoadOptions& options) {
  if (options.robots < 1 || options.robots > 1024) return absl::InvalidArgumentError("robots must be in 1..1024");
  if (options.duration <= absl::ZeroDuration() || options.duration > absl::Hours(24)) {
    return absl::InvalidArgumentError("the duration must be positive and at most 24 h");
  }
  if (options.warmup_acts < 0 || options.max_acts_per_robot < 1) {
    return absl::InvalidArgumentError("warmup_acts must be >= 0 and max_acts_per_robot >= 1");
  }
  if (options.image_width < 1 || options.image_height < 1 || options.image_width > kImageMaxSide ||
      options.image_height > kImageMaxSide) {
    return absl::InvalidArgumentError("the image size must be in 1..16384 on each side");
  }
  if (options.cameras < 0) return absl::InvalidArgumentError("cameras must be >= 0");

  auto info_client = PolicyClient::Create(client_options);
  if (!info_client.ok()) return info_client.status();
  auto info = (*info_client)->GetServerInfo(options.call);
  if (!info.ok()) return info.status();
  const std::vector<std::string> cameras(info->cameras().begin(), info->cameras().end());
  if (options.cameras > static_cast<int>(cameras.size())) {
    return absl::InvalidArgumentError(
        absl::StrCat("the server's model has ", cameras.size(), " cameras, not ", options.cameras));
  }

  LoadReport report;
  if (options.lockstep) {
    // A step of more robots than the server takes in one call goes as several calls, one after
    // another (PolicyClient::BatchAct splits it); the step's latency is theirs together.
    const int limit = info->max_batch_act_items();
    report.max_batch_act_items = limit;
    report.batch_act_calls_per_step = limit > 0 ? (options.robots + limit - 1) / limit : 1;
  }
  std::vector<RobotResult> results(options.lockstep ? 1 : options.robots);
  Clock::time_point start_time;
  if (options.lockstep) {
    std::vector<double> steps;
    RunLockstep(client_options, options, cameras, info->state_dim(), &results[0], &steps, &start_time);
    report.steps_ok = static_cast<int64_t>(steps.size());
    report.step = Summarize(std::move(steps));
  } else {
    StartLine start_line(options.robots);
    std::vector<std::thread> threads;
    threads.reserve(options.robots);
    for (int i = 0; i < options.robots; ++i) {
      threads.emplace_back(RunRobot, i, std::cref(client_options), std::cref(options), std::cref(cameras),
                           info->state_dim(), &start_line, &results[i]);
    }
    for (std::thread& t : threads) t.join();
    start_time = start_line.start();
  }
  // The recorded phase: from the common start to the last recorded Act (an Act in flight at the
  // end of `duration` still counts; EndEpisode does not).
  Clock::time_point last_done = start_time;
  for (const RobotResult& r : results) last_done = std::max(last_done, r.last_done);
  const double seconds = std::chrono::duration<double>(last_done - start_time).count();

  report.target = client_options.target;
  report.server_device = info->device();
  report.model = absl::StrCat(info->model().name(), " — ", info->model().identity());
  report.robots = options.robots;
  report.lockstep = options.lockstep;
  report.image_width = options.image_width;
  report.image_height = options.image_height;
  report.cameras = options.cameras;
  report.horizon = info->horizon();
  report.action_dim = info->action_dim();
  report.seconds = seconds;
  std::vector<double> client, engine, server, overhead;
  int64_t batch_size_sum = 0;
  for (RobotResult& r : results) {
    report.acts_ok += r.acts_ok;
    batch_size_sum += r.batch_size_sum;
    report.max_batch_size = std::max(report.max_batch_size, r.max_batch_size);
    for (const auto& [code, n] : r.errors) report.errors[code] += n;
    client.insert(client.end(), r.client.begin(), r.client.end());
    engine.insert(engine.end(), r.engine.begin(), r.engine.end());
    server.insert(server.end(), r.server.begin(), r.server.end());
    overhead.insert(overhead.end(), r.overhead.begin(), r.overhead.end());
  }
  report.acts_per_second = seconds > 0 ? static_cast<double>(report.acts_ok) / seconds : 0.0;
  report.mean_batch_size =
      report.acts_ok > 0 ? static_cast<double>(batch_size_sum) / static_cast<double>(report.acts_ok) : 0.0;
  report.client = Summarize(std::move(client));
  report.engine = Summarize(std::move(engine));
  report.server = Summarize(std::move(server));
  report.overhead = Summarize(std::move(overhead));
  return report;
}

nlohmann::json LoadReportToJson(const LoadReport& r) {
  nlohmann::json errors = nlohmann::json::object();
  int64_t error_total = 0;
  for (const auto& [code, n] : r.errors) {
    errors[code] = n;
    error_total += n;
  }
  return {{"target", r.target},
          {"server_device", r.server_device},
          {"model", r.model},
          {"robots", r.robots},
          {"lockstep", r.lockstep},
          {"batch_act_calls_per_step", r.batch_act_calls_per_step},
          {"steps_ok", r.steps_ok},
          {"step", SummaryToJson(r.step)},
          {"image", {{"width", r.image_width}, {"height", r.image_height}, {"cameras", r.cameras}}},
          {"chunk", {{"horizon", r.horizon}, {"action_dim", r.action_dim}}},
          {"seconds", r.seconds},
          {"acts_ok", r.acts_ok},
          {"acts_per_second", r.acts_per_second},
          {"batch_size", {{"mean", r.mean_batch_size}, {"max", r.max_batch_size}}},
          {"errors", errors},
          {"errors_total", error_total},
          {"latency", SummaryToJson(r.client)},
          {"engine", SummaryToJson(r.engine)},
          {"server_total", SummaryToJson(r.server)},
          {"overhead", SummaryToJson(r.overhead)}};
}

std::string FormatLoadReport(const LoadReport& r) {
  std::string mode;
  if (r.lockstep) {
    mode = r.batch_act_calls_per_step > 1
               ? absl::StrFormat(" in lock-step (%d BatchAct calls per step: the server takes at most %d per call)",
                                 r.batch_act_calls_per_step, r.max_batch_act_items)
               : " in lock-step (one BatchAct of all per step)";
  }
  std::string out = absl::StrFormat(
      "load: %d robot(s)%s against %s for %.2f s (%s on %s; %d camera(s) of %dx%d; chunk %dx%d)\n", r.robots, mode,
      r.target, r.seconds, r.model, r.server_device, r.cameras, r.image_width, r.image_height, r.horizon, r.action_dim);
  absl::StrAppendFormat(&out, "  acts ok %d, %.1f Act/s; engine batches of %.2f Acts on average (at most %d)\n",
                        r.acts_ok, r.acts_per_second, r.mean_batch_size, r.max_batch_size);
  if (r.lockstep) {
    absl::StrAppendFormat(&out, "  steps %d, %.1f steps/s\n", r.steps_ok,
                          r.seconds > 0 ? static_cast<double>(r.steps_ok) / r.seconds : 0.0);
    out += SummaryLine(r.batch_act_calls_per_step > 1
                           ? absl::StrFormat("step (%d BatchAct calls)", r.batch_act_calls_per_step)
                           : std::string("step (one BatchAct call)"),
                       r.step);
  }
  out += SummaryLine("latency (client-observed)", r.client);
  out += SummaryLine("engine (timing.engine_s)", r.engine);
  out += SummaryLine("server total (timing.total_s)", r.server);
  out += SummaryLine("overhead (client - engine)", r.overhead);
  if (r.errors.empty()) {
    out += "  errors: none\n";
  } else {
    out += "  errors:";
    for (const auto& [code, n] : r.errors) absl::StrAppend(&out, " ", code, "=", n);
    out += "\n";
  }
  return out;
}

}  // namespace blurr
