// Warming a device up before it serves: the Acts whose first run is slow (cuBLASLt plans timed
// for each new row count, graphs recorded, kernels' modules loaded) run before SERVING instead of
// under the first robots' load.
#pragma once

#include <string>

#include "absl/status/statusor.h"
#include "absl/synchronization/notification.h"
#include "absl/time/time.h"
#include "engine/model/inference_options.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/scheduler.h"
#include "engine/tokenizer/tokenizer.h"

namespace blurr {

struct WarmUpOptions {
  int acts = 3;       // single Acts of one camera and a short instruction (0: no warm-up at all)
  int max_batch = 1;  // the scheduler's; > 1 also runs one pass of each batch size 2..max_batch
  absl::Duration batch_budget = absl::Seconds(30);  // the batch passes stop after this much time
};

struct WarmUpReport {
  int acts = 0;                 // Acts run, the passes' not counted
  int cameras = 0;              // camera counts covered, 1..cameras
  int long_prompt_tokens = 0;   // the long instruction's prompt tokens (0: not run)
  int batch_sizes = 1;          // batch sizes covered, 1..batch_sizes
  bool batch_cut = false;       // the batch passes stopped at batch_budget before max_batch
};

// An instruction whose π0 prompt fills the model's max_len tokens as far as whole words allow
// without being truncated (repeated words of a robot instruction).
absl::StatusOr<std::string> WarmUpInstruction(const Tokenizer& tokenizer, int max_len);

// Runs on `scheduler`'s worker, in order: `acts` Acts of one camera and a short instruction; one
// Act for each further camera count up to the model's cameras (each count is new rows for the
// vision and prefix GEMMs); one Act with an instruction of about max_len tokens (WarmUpInstruction:
// a long instruction puts the prefix in another M bucket of the GEMM timing than a short one, at
// least on CUDA); then, with max_batch > 1, one pass of each batch size 2..max_batch until
// batch_budget. A batch's graph is recorded on its key's second use, so warm-up keys that traffic
// never matches take no graph slot. Stops early, OK, when `shutdown` is notified. The episodes
// are released on the worker before it returns.
absl::StatusOr<WarmUpReport> WarmUpDevice(Engine& engine, Scheduler& scheduler, const InferenceOptions& options,
                                          const WarmUpOptions& warm, const absl::Notification& shutdown);

}  // namespace blurr
