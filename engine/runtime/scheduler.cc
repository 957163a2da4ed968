#include "engine/runtime/scheduler.h"

#include <algorithm>
#include <functional>

#include "absl/container/flat_hash_set.h"
#include "absl/strings/str_cat.h"
#include "absl/synchronization/notification.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

// Why an item may not launch, or OK.
absl::Status Admission(absl::Time deadline, const CancelFlag& cancelled, absl::Time enqueued, absl::Time now) {
  if (cancelled && cancelled->load(std::memory_order_relaxed)) {
    return absl::CancelledError("the client cancelled the request before it ran");
  }
  if (now >= deadline) {
    return absl::DeadlineExceededError(absl::StrCat(
        "the deadline passed after ", absl::FormatDuration(absl::Trunc(now - enqueued, absl::Microseconds(100))),
        " in the server's queue, before the request ran; allow a longer deadline or send fewer concurrent "
        "requests"));
  }
  return absl::OkStatus();
}

}  // namespace

ActBatchFn RunActsOneByOne(Engine* engine) {
  return [engine](absl::Span<ActJob* const> batch) {
    std::vector<absl::StatusOr<ActOutput>> results;
    results.reserve(batch.size());
    for (ActJob* job : batch) {
      StoredEpisode* ep = job->episode.get();
      absl::MutexLock lock(&ep->mu);
      results.push_back(engine->Act(*ep->episode, job->observation));
    }
    return results;
  };
}

ActBatchFn RunActsBatched(Engine* engine) {
  return [engine](absl::Span<ActJob* const> batch) {
    // The episodes of one batch are distinct (the scheduler's rule). Their mutexes are taken in
    // address order, one order for every batch, so no two batches can wait on each other (and
    // absl's deadlock detector sees no cycle).
    std::vector<absl::Mutex*> mutexes;
    std::vector<Episode*> episodes;
    std::vector<const Observation*> observations;
    for (ActJob* job : batch) {
      StoredEpisode* ep = job->episode.get();
      mutexes.push_back(&ep->mu);
      episodes.push_back(ep->episode.get());
      observations.push_back(&job->observation);
    }
    std::sort(mutexes.begin(), mutexes.end(), std::less<absl::Mutex*>());
    std::vector<std::unique_ptr<absl::MutexLock>> locks;
    locks.reserve(mutexes.size());
    for (absl::Mutex* mu : mutexes) locks.push_back(std::make_unique<absl::MutexLock>(mu));
    return engine->ActBatch(episodes, observations);
  };
}

absl::StatusOr<std::unique_ptr<Scheduler>> Scheduler::Create(SchedulerOptions options,
                                                            std::function<absl::StatusOr<ActBatchFn>()> init) {
  if (options.max_queue < 1) return absl::InvalidArgumentError("max_queue must be at least 1");
  if (options.max_batch < 1) return absl::InvalidArgumentError("max_batch must be at least 1");
  std::unique_ptr<Scheduler> s(new Scheduler(std::move(options)));
  s->worker_ = std::thread([raw = s.get(), init = std::move(init)]() mutable { raw->WorkerLoop(std::move(init)); });
  absl::Status status;
  {
    absl::MutexLock lock(&s->mu_);
    s->mu_.Await(absl::Condition(&s->init_done_));
    status = s->init_status_;
  }
  if (!status.ok()) {
    s->worker_.join();
    {
      absl::MutexLock lock(&s->mu_);
      s->stopping_ = true;
    }
    return status;
  }
  return s;
}

Scheduler::~Scheduler() { Shutdown(); }

void Scheduler::Shutdown() {
  {
    absl::MutexLock lock(&mu_);
    stopping_ = true;
  }
  if (worker_.joinable() && worker_.get_id() != std::this_thread::get_id()) worker_.join();
}

int Scheduler::queue_depth() const {
  absl::MutexLock lock(&mu_);
  return static_cast<int>(queue_.size());
}

SchedulerLoad Scheduler::load() const {
  absl::MutexLock lock(&mu_);
  return SchedulerLoad{static_cast<int>(queue_.size()), running_};
}

absl::Status Scheduler::SubmitAct(ActJob job) {
  Item item;
  item.act.emplace(std::move(job));
  return Enqueue(std::move(item), QueueLimit::kEnforce);
}

absl::Status Scheduler::SubmitTask(EngineTask task, QueueLimit limit) {
  Item item;
  item.task.emplace(std::move(task));
  return Enqueue(std::move(item), limit);
}

absl::Status Scheduler::RunOnWorker(std::function<void()> fn) {
  absl::Notification done;
  absl::Status result;
  EngineTask task;
  task.run = [&](absl::Status admission) {
    result = admission;
    if (admission.ok()) fn();
    done.Notify();
  };
  absl::Status s = SubmitTask(std::move(task), QueueLimit::kBypass);
  if (!s.ok()) return s;
  done.WaitForNotification();
  return result;
}

absl::Status Scheduler::SubmitActs(std::vector<ActJob>& jobs) {
  if (jobs.empty()) return absl::OkStatus();
  BLURR_RETURN_IF_ERROR(Reserve());
  SubmitReserved(jobs);
  return absl::OkStatus();
}

absl::Status Scheduler::Reserve() {
  absl::MutexLock lock(&mu_);
  BLURR_RETURN_IF_ERROR(RefusalLocked(QueueLimit::kEnforce));
  ++reserved_;
  return absl::OkStatus();
}

void Scheduler::SubmitReserved(std::vector<ActJob>& jobs) {
  absl::MutexLock lock(&mu_);
  BLURR_CHECK(reserved_ > 0) << "SubmitReserved without a reservation";
  --reserved_;
  const absl::Time now = absl::Now();
  for (ActJob& job : jobs) {
    Item item;
    item.enqueued = now;
    job.enqueued = now;
    item.act.emplace(std::move(job));
    queue_.push_back(std::move(item));
  }
  if (options_.on_queue_depth) options_.on_queue_depth(static_cast<int>(queue_.size()));
}

void Scheduler::Unreserve() {
  absl::MutexLock lock(&mu_);
  BLURR_CHECK(reserved_ > 0) << "Unreserve without a reservation";
  --reserved_;
}

absl::Status Scheduler::RefusalLocked(QueueLimit limit) const {
  if (stopping_) return absl::UnavailableError("the server is shutting down; retry on another replica");
  const size_t waiting = queue_.size() + static_cast<size_t>(reserved_);  // a reserved place counts as waiting
  if (limit == QueueLimit::kEnforce && waiting >= static_cast<size_t>(options_.max_queue)) {
    return absl::ResourceExhaustedError(absl::StrCat("the request queue is full",
                                                     options_.name.empty() ? "" : absl::StrCat(" on ", options_.name),
                                                     " (", options_.max_queue,
                                                     " requests waiting); retry with backoff or send fewer "
                                                     "concurrent requests"));
  }
  return absl::OkStatus();
}

absl::Status Scheduler::Enqueue(Item item, QueueLimit limit) {
  absl::MutexLock lock(&mu_);
  BLURR_RETURN_IF_ERROR(RefusalLocked(limit));
  item.enqueued = absl::Now();
  if (item.act) item.act->enqueued = item.enqueued;
  queue_.push_back(std::move(item));
  if (options_.on_queue_depth) options_.on_queue_depth(static_cast<int>(queue_.size()));
  return absl::OkStatus();
}

void Scheduler::WorkerLoop(std::function<absl::StatusOr<ActBatchFn>()> init) {
  absl::StatusOr<ActBatchFn> fn = init();
  {
    absl::MutexLock lock(&mu_);
    init_status_ = fn.status();
    if (fn.ok()) batch_fn_ = *std::move(fn);
    init_done_ = true;
    if (!init_status_.ok()) return;
  }
  // A stopping worker still waits for the groups it granted a place (they are queued next).
  auto ready = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    return !queue_.empty() || (stopping_ && reserved_ == 0);
  };
  while (true) {
    std::optional<EngineTask> task;
    std::vector<ActJob> batch;
    std::vector<Item> dropped;
    {
      absl::MutexLock lock(&mu_);
      mu_.Await(absl::Condition(&ready));
      if (queue_.empty()) return;  // stopping, everything queued has run and nothing is reserved
      const absl::Time now = absl::Now();
      // Drop what may not launch at the head, then take one task or one batch.
      while (!queue_.empty()) {
        Item& head = queue_.front();
        const absl::Status admission =
            head.act ? Admission(head.act->deadline, head.act->cancelled, head.act->enqueued, now)
                     : Admission(head.task->deadline, head.task->cancelled, head.enqueued, now);
        if (admission.ok()) break;
        dropped.push_back(std::move(head));
        queue_.pop_front();
      }
      if (!queue_.empty()) TakeNextLocked(&task, &batch);
      running_ = task ? 1 : static_cast<int>(batch.size());
      if (options_.on_queue_depth) options_.on_queue_depth(static_cast<int>(queue_.size()));
    }
    const absl::Time now = absl::Now();
    for (Item& item : dropped) {
      if (item.act) {
        ActJob& job = *item.act;
        absl::Status why = Admission(job.deadline, job.cancelled, job.enqueued, now);
        if (why.ok()) why = absl::DeadlineExceededError("the deadline passed before the request ran");
        job.done(ActJobResult{why, absl::ToDoubleSeconds(now - job.enqueued), 0});
      } else {
        absl::Status why = Admission(item.task->deadline, item.task->cancelled, item.enqueued, now);
        if (why.ok()) why = absl::DeadlineExceededError("the deadline passed before the request ran");
        item.task->run(why);
      }
    }
    if (task) {
      task->run(absl::OkStatus());
    } else if (!batch.empty()) {
      RunBatch(batch);
    }
    absl::MutexLock lock(&mu_);
    running_ = 0;
  }
}

void Scheduler::TakeNextLocked(std::optional<EngineTask>* task, std::vector<ActJob>* batch) {
  Item& head = queue_.front();
  if (head.task) {
    task->emplace(std::move(*head.task));
    queue_.pop_front();
    return;
  }
  batch->push_back(std::move(*head.act));
  queue_.pop_front();
  if (options_.max_batch <= 1) return;
  // Join compatible Acts. An episode seen and not taken blocks its later Acts (they must not
  // overtake it); a task is a barrier (later Acts may depend on it).
  const absl::Time now = absl::Now();
  absl::flat_hash_set<const StoredEpisode*> in_batch = {batch->front().episode.get()};
  absl::flat_hash_set<const StoredEpisode*> blocked;
  for (auto it = queue_.begin(); it != queue_.end() && static_cast<int>(batch->size()) < options_.max_batch;) {
    if (it->task) break;
    ActJob& job = *it->act;
    const StoredEpisode* ep = job.episode.get();
    const bool compatible = job.batch_key == batch->front().batch_key && !in_batch.contains(ep) &&
                            !blocked.contains(ep) && Admission(job.deadline, job.cancelled, job.enqueued, now).ok();
    if (!compatible) {
      blocked.insert(ep);
      ++it;
      continue;
    }
    in_batch.insert(ep);
    batch->push_back(std::move(job));
    it = queue_.erase(it);
  }
}

void Scheduler::RunBatch(std::vector<ActJob>& batch) {
  const absl::Time launch = absl::Now();
  std::vector<ActJob*> ptrs;
  ptrs.reserve(batch.size());
  for (ActJob& job : batch) ptrs.push_back(&job);
  std::vector<absl::StatusOr<ActOutput>> results = batch_fn_(ptrs);
  const absl::Duration run_time = absl::Now() - launch;
  BLURR_CHECK(results.size() == batch.size()) << "the batch function returned " << results.size()
                                              << " results for " << batch.size() << " Acts";
  if (options_.on_batch) options_.on_batch(SchedulerBatchInfo{static_cast<int>(batch.size()), run_time});
  const int size = static_cast<int>(batch.size());
  for (size_t i = 0; i < batch.size(); ++i) {
    ActJob& job = batch[i];
    job.done(ActJobResult{std::move(results[i]), absl::ToDoubleSeconds(launch - job.enqueued), size});
    job.episode = EpisodeLease();  // the episode may be freed here, on the worker
  }
}

}  // namespace blurr
