// The closed-loop load generator behind `blurr-cli load`: N robot threads, each with its own client
// (its own connection) and its own episode, send Act after Act for a fixed time and record every
// latency; or, lock-step, one thread steps N episodes with one BatchAct per step (an evaluator).
// It reports client-observed latency, the engine time the server reports
// (ActResponse.timing.engine_s), their difference (the serving overhead: gRPC, serialization,
// server queueing and copies) and the server's receipt-to-reply time (timing.total_s).
//
// Everything is bounded: the run stops at `duration` (an Act in flight finishes within its
// deadline), each robot stops after max_acts_per_robot, and every thread is joined before RunLoad
// returns.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "client/cpp/policy_client.h"
#include "nlohmann/json.hpp"

namespace blurr {

struct LoadOptions {
  int robots = 1;
  absl::Duration duration = absl::Seconds(10);
  int warmup_acts = 3;                  // per robot, run before the clock starts and not recorded
  int64_t max_acts_per_robot = 1000000;  // a bound on top of the duration
  std::string instruction = "pick up the red block";
  v1::InferenceOptions inference;       // per-episode options (unset fields: the server's defaults)
  int image_width = 224;                // each robot's generated test image
  int image_height = 224;
  int cameras = 1;                      // how many of the server's cameras get an image (first N)
  CallOptions call;                     // deadline of each call
  // Lock-step: the robots are the envs of one evaluator (ManiSkill3's N GPU envs), stepped
  // together by one thread with one BatchAct of all of them per step, instead of N threads each
  // sending its own Acts. Each item's client latency is its step's call latency. More robots than
  // the server takes in one BatchAct go as several calls per step.
  bool lockstep = false;
};

// Percentiles by nearest rank over the samples, in seconds.
struct LatencySummary {
  int64_t count = 0;
  double mean = 0, min = 0, p50 = 0, p90 = 0, p99 = 0, max = 0;
};
LatencySummary Summarize(std::vector<double> samples);

struct LoadReport {
  std::string target;
  std::string server_device;
  std::string model;
  int robots = 0;
  bool lockstep = false;
  int64_t steps_ok = 0;  // lock-step: steps whose BatchAct returned (their items may still have failed)
  LatencySummary step;   // lock-step: latency of each step's BatchAct
  // Lock-step: the calls one step takes, 1 unless the robots are more than the server's
  // max_batch_act_items (the client then sends them in parts, one call after another).
  int batch_act_calls_per_step = 0;
  int max_batch_act_items = 0;  // the server's GetServerInfo limit (0: none)
  int image_width = 0, image_height = 0, cameras = 0;
  int horizon = 0, action_dim = 0;
  double seconds = 0;          // measured wall time of the recorded phase
  int64_t acts_ok = 0;
  double acts_per_second = 0;  // successful Acts over `seconds`, all robots together
  // Acts per engine pass each successful Act ran in (timing.batch_size; above 1 when the server
  // batches robots, blurr-server --max_batch): mean and largest.
  double mean_batch_size = 0;
  int max_batch_size = 0;
  std::map<std::string, int64_t> errors;  // by canonical code name, all calls of the run
  LatencySummary client;    // client-observed Act latency
  LatencySummary engine;    // timing.engine_s
  LatencySummary server;    // timing.total_s (server receipt to reply)
  LatencySummary overhead;  // client − engine, per Act
};

// Runs the load. Fails only when the run cannot start (bad options, no server info); errors during
// the run are counted in the report.
absl::StatusOr<LoadReport> RunLoad(const PolicyClientOptions& client_options, const LoadOptions& options);

nlohmann::json LoadReportToJson(const LoadReport& report);
std::string FormatLoadReport(const LoadReport& report);

}  // namespace blurr
