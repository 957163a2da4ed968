// Scheduler: all engine work of one device runs on one worker thread (design.md section 6).
//
//   * Acts and tasks (StartEpisode, releasing episodes, warm-up) share one bounded FIFO queue:
//     Submit* fails with RESOURCE_EXHAUSTED when `max_queue` items are waiting, and with
//     UNAVAILABLE after Shutdown(). SubmitActs admits a group (one BatchAct's Acts) as one item
//     would be: all of it, side by side in the queue, or none of it, so a lock-step evaluator's
//     step is never cut in two by the limit (the queue may then hold up to max_queue − 1 items
//     plus the group). Reserve / SubmitReserved split that admission in two, so that a group
//     spread over several devices is admitted on all of them or none (DeviceSet::SubmitActs).
//   * Before launch every item is checked: a passed deadline drops it with DEADLINE_EXCEEDED, a
//     raised cancellation flag with CANCELLED. Its callback still runs exactly once.
//   * The worker collects Acts into a batch: the head Act's batch key (its option signature)
//     picks the batch; queued Acts with the same key and a different episode join it, up to
//     `max_batch` (two Acts of one episode never share a batch, so an episode's Acts run in
//     submission order). The batch function runs the batch: RunActsBatched as one model pass
//     (Engine::ActBatch), RunActsOneByOne as single Acts.
//   * Completion callbacks are invoked from the worker thread; they must not block.
//   * load() reads what is waiting and what the worker runs now, together: the work placement
//     weighs when it picks a device for a new episode (device_set.h).
//
// Lifecycle: Create() starts the worker and runs `init` on it (the engine is built on the thread
// that will use it: device contexts are thread-affine), then returns. Shutdown() refuses new work,
// finishes everything queued, and joins the worker; the destructor calls it.
#pragma once

#include <atomic>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "absl/types/span.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/episode_store.h"

namespace blurr {

// Set by whoever owns the request (an RPC's cancellation); read by the worker before launch.
using CancelFlag = std::shared_ptr<std::atomic<bool>>;
inline CancelFlag MakeCancelFlag() { return std::make_shared<std::atomic<bool>>(false); }

struct ActJobResult {
  absl::StatusOr<ActOutput> output;
  double queue_s = 0;  // from Submit to launch
  int batch_size = 0;  // Acts launched together with this one (0: dropped before launch)
};

// One Act waiting for the worker.
struct ActJob {
  EpisodeLease episode;  // keeps the episode alive and marked busy until the Act has run
  Observation observation;  // image pointers must stay valid until `done` has run
  std::string batch_key;    // Acts run in one batch only with equal keys (the options' signature)
  absl::Time deadline = absl::InfiniteFuture();
  CancelFlag cancelled;  // may be null
  std::function<void(ActJobResult)> done;

  absl::Time enqueued;  // set by Submit
};

// Any other engine work, run on the worker in queue order. `run` receives OK, or the reason it
// was dropped before launch (DEADLINE_EXCEEDED, CANCELLED); it runs exactly once either way.
struct EngineTask {
  std::function<void(absl::Status)> run;
  absl::Time deadline = absl::InfiniteFuture();
  CancelFlag cancelled;
};

// Runs a batch (Acts with one batch key, distinct episodes); returns one result per Act, in order.
using ActBatchFn = std::function<std::vector<absl::StatusOr<ActOutput>>(absl::Span<ActJob* const> batch)>;

// Each Act alone, under its episode's mutex. `engine` must outlive the scheduler.
ActBatchFn RunActsOneByOne(Engine* engine);
// The batch as one Engine::ActBatch, under all its episodes' mutexes (the engine's arenas must hold
// max_batch Acts: Engine::ReserveBatch). `engine` must outlive the scheduler.
ActBatchFn RunActsBatched(Engine* engine);

struct SchedulerBatchInfo {
  int size = 0;
  absl::Duration run_time;
};

// What a scheduler has to do before it can start something new.
struct SchedulerLoad {
  int queued = 0;   // items waiting in the queue
  int running = 0;  // items the worker is running now (a task, or the Acts of one batch)
  int work() const { return queued + running; }
};

struct SchedulerOptions {
  int max_queue = 64;  // waiting items (Acts + tasks) beyond which Submit refuses
  int max_batch = 1;   // Acts per batch
  // The device's name ("cuda:1") in messages, when the server has several; "" names none.
  std::string name;
  // Observers, called from the worker (on_queue_depth also from Submit); they must not block.
  std::function<void(const SchedulerBatchInfo&)> on_batch;
  std::function<void(int depth)> on_queue_depth;
};

// Whether a task may be refused when the queue is full.
enum class QueueLimit : uint8_t {
  kEnforce,  // RESOURCE_EXHAUSTED when full (client work)
  kBypass,   // always queued (releasing episodes, internal work that must not be lost)
};

class Scheduler {
 public:
  // Starts the worker and runs `init` on it; `init` returns the batch function (it may build
  // the engine). Fails with init's error (the worker is then stopped).
  static absl::StatusOr<std::unique_ptr<Scheduler>> Create(SchedulerOptions options,
                                                           std::function<absl::StatusOr<ActBatchFn>()> init);
  ~Scheduler();
  Scheduler(const Scheduler&) = delete;
  Scheduler& operator=(const Scheduler&) = delete;

  // Queues an Act. On error the job is not queued and `done` is never called.
  absl::Status SubmitAct(ActJob job);
  // Queues the Acts together (admitted as one item: see the header comment). On success they are
  // moved from; on error none is queued, none of their `done` is called, and they are left as
  // they were (the caller answers them).
  absl::Status SubmitActs(std::vector<ActJob>& jobs);
  // SubmitActs in two steps, for a caller that admits one group across several schedulers all or
  // none (DeviceSet): Reserve checks the queue limit as SubmitActs does and, when the group may
  // come in, holds its place (it counts as one waiting item until SubmitReserved or Unreserve);
  // SubmitReserved then queues the group, always (a stopping worker waits for the reservations
  // it has granted), and Unreserve gives the place back. Each granted Reserve is followed by
  // exactly one of the two, without waiting on anything in between.
  absl::Status Reserve();
  void SubmitReserved(std::vector<ActJob>& jobs);
  void Unreserve();
  // Queues a task. On error `run` is never called.
  absl::Status SubmitTask(EngineTask task, QueueLimit limit = QueueLimit::kEnforce);
  // Runs `fn` on the worker and waits for it (startup and tests; never from the worker itself).
  absl::Status RunOnWorker(std::function<void()> fn);

  // Refuses new work, runs everything queued, joins the worker. Idempotent.
  void Shutdown();

  // Items waiting in the queue.
  int queue_depth() const;
  // Waiting and running items, read together.
  SchedulerLoad load() const;
  const SchedulerOptions& options() const { return options_; }

 private:
  struct Item {
    std::optional<ActJob> act;
    std::optional<EngineTask> task;
    absl::Time enqueued;
  };

  explicit Scheduler(SchedulerOptions options) : options_(std::move(options)) {}
  absl::Status Enqueue(Item item, QueueLimit limit);
  // Why nothing may be queued now (shutting down; full, under kEnforce), or OK.
  absl::Status RefusalLocked(QueueLimit limit) const ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  void WorkerLoop(std::function<absl::StatusOr<ActBatchFn>()> init);
  // Takes the next thing to run off the queue: one task, or a batch of Acts.
  void TakeNextLocked(std::optional<EngineTask>* task, std::vector<ActJob>* batch) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  void RunBatch(std::vector<ActJob>& batch);

  const SchedulerOptions options_;
  mutable absl::Mutex mu_;
  std::deque<Item> queue_ ABSL_GUARDED_BY(mu_);
  int running_ ABSL_GUARDED_BY(mu_) = 0;  // items taken off the queue and not yet finished
  int reserved_ ABSL_GUARDED_BY(mu_) = 0;  // places held by Reserve for groups not yet queued
  bool stopping_ ABSL_GUARDED_BY(mu_) = false;
  bool init_done_ ABSL_GUARDED_BY(mu_) = false;
  absl::Status init_status_ ABSL_GUARDED_BY(mu_);
  ActBatchFn batch_fn_;  // set by the worker before init_done_, read only by the worker
  std::thread worker_;
};

}  // namespace blurr
