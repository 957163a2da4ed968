#include "engine/runtime/scheduler.h"

#include <cmath>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/synchronization/notification.h"
#include "engine/core/status.h"
#include "runtime_test_util.h"

namespace blurr {
namespace {

using ::testing::ElementsAre;
using testing_util::BlockWorker;
using ::testing::HasSubstr;

std::shared_ptr<StoredEpisode> MakeStored(const std::string& id) {
  return std::make_shared<StoredEpisode>(id, std::make_unique<Episode>(), 0, absl::Now());
}

// A batch function that records what ran, in which batch, on which thread.
struct Recorder {
  absl::Mutex mu;
  std::vector<std::vector<std::string>> batches;  // the tag of each Act
  std::thread::id thread;
  ActBatchFn fn() {
    return [this](absl::Span<ActJob* const> batch) {
      std::vector<absl::StatusOr<ActOutput>> out;
      std::vector<std::string> tags;
      for (ActJob* job : batch) {
        tags.push_back(job->batch_key + ":" + job->episode->id);
        ActOutput o;
        o.step_index = static_cast<int64_t>(tags.size());
        out.push_back(o);
      }
      absl::MutexLock lock(&mu);
      batches.push_back(tags);
      thread = std::this_thread::get_id();
      return out;
    };
  }
};

std::unique_ptr<Scheduler> MakeScheduler(Recorder* recorder, SchedulerOptions options = {}) {
  auto s = Scheduler::Create(std::move(options), [recorder]() -> absl::StatusOr<ActBatchFn> { return recorder->fn(); });
  EXPECT_TRUE(s.ok()) << s.status();
  return *std::move(s);
}

struct Collected {
  absl::Mutex mu;
  std::vector<std::pair<std::string, ActJobResult>> results;
  std::thread::id thread;
  int count() {
    absl::MutexLock lock(&mu);
    return static_cast<int>(results.size());
  }
  void WaitFor(int n) {
    absl::MutexLock lock(&mu);
    auto done = [this, n]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu) { return static_cast<int>(results.size()) >= n; };
    ASSERT_TRUE(mu.AwaitWithTimeout(absl::Condition(&done), absl::Seconds(30)));
  }
};

ActJob Job(std::shared_ptr<StoredEpisode> ep, const std::string& key, const std::string& tag, Collected* out) {
  ActJob job;
  job.episode = EpisodeLease(std::move(ep));
  job.batch_key = key;
  job.done = [out, tag](ActJobResult r) {
    absl::MutexLock lock(&out->mu);
    out->thread = std::this_thread::get_id();
    out->results.emplace_back(tag, std::move(r));
  };
  return job;
}

TEST(SchedulerTest, InitAndActsRunOnTheWorkerThread) {
  std::thread::id init_thread;
  Recorder rec;
  auto s = Scheduler::Create({}, [&]() -> absl::StatusOr<ActBatchFn> {
    init_thread = std::this_thread::get_id();
    return rec.fn();
  });
  ASSERT_TRUE(s.ok());
  Collected out;
  auto ep = MakeStored("a");
  ASSERT_TRUE((*s)->SubmitAct(Job(ep, "k", "a1", &out)).ok());
  out.WaitFor(1);
  EXPECT_NE(init_thread, std::this_thread::get_id());
  EXPECT_EQ(rec.thread, init_thread);
  EXPECT_EQ(out.thread, init_thread);  // completion callbacks come from the worker
  EXPECT_TRUE(out.results[0].second.output.ok());
  EXPECT_EQ(out.results[0].second.batch_size, 1);
  (*s)->Shutdown();
  EXPECT_EQ(ep->in_use.load(), 0);  // the lease was released after the Act
}

TEST(SchedulerTest, InitFailureFailsCreate) {
  auto s = Scheduler::Create({}, []() -> absl::StatusOr<ActBatchFn> {
    return absl::FailedPreconditionError("no such checkpoint");
  });
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_THAT(s.status().message(), HasSubstr("no such checkpoint"));
}

TEST(SchedulerTest, FullQueueIsResourceExhausted) {
  Recorder rec;
  SchedulerOptions o;
  o.max_queue = 3;
  auto s = MakeScheduler(&rec, o);
  auto release = BlockWorker(*s);
  Collected out;
  auto ep = MakeStored("a");
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(s->SubmitAct(Job(ep, "k", "ok", &out)).ok());
  EXPECT_EQ(s->queue_depth(), 3);
  EXPECT_EQ(ep->in_use.load(), 3);  // queued Acts hold their episode
  const absl::Status full = s->SubmitAct(Job(ep, "k", "refused", &out));
  EXPECT_EQ(full.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(full.message(), HasSubstr("queue is full"));
  EngineTask task;
  task.run = [](absl::Status) {};
  EXPECT_EQ(s->SubmitTask(task).code(), absl::StatusCode::kResourceExhausted);
  EXPECT_TRUE(s->SubmitTask(task, QueueLimit::kBypass).ok());
  release->Notify();
  out.WaitFor(3);
  for (auto& [tag, r] : out.results) EXPECT_EQ(tag, "ok");
}

TEST(SchedulerTest, AGroupOfActsIsAdmittedWholeOrRefusedWhole) {
  Recorder rec;
  SchedulerOptions o;
  o.max_queue = 3;
  o.max_batch = 8;
  auto s = MakeScheduler(&rec, o);
  auto release = BlockWorker(*s);
  Collected out;
  ASSERT_TRUE(s->SubmitAct(Job(MakeStored("first"), "k", "first", &out)).ok());
  // Six Acts against a limit of three, one already waiting: all of them go in, side by side.
  std::vector<ActJob> group;
  for (int i = 0; i < 6; ++i) group.push_back(Job(MakeStored("g" + std::to_string(i)), "k", "group", &out));
  ASSERT_TRUE(s->SubmitActs(group).ok());
  EXPECT_EQ(s->queue_depth(), 7);
  // Now the queue is full: a single Act and a whole group are refused, the group left untouched.
  EXPECT_EQ(s->SubmitAct(Job(MakeStored("late"), "k", "late", &out)).code(), absl::StatusCode::kResourceExhausted);
  std::vector<ActJob> refused;
  auto kept = MakeStored("kept");
  for (int i = 0; i < 2; ++i) refused.push_back(Job(i == 0 ? kept : MakeStored("r"), "k", "refused", &out));
  const absl::Status full = s->SubmitActs(refused);
  EXPECT_EQ(full.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(full.message(), HasSubstr("queue is full"));
  ASSERT_EQ(refused.size(), 2u);
  EXPECT_EQ(refused[0].episode.get(), kept.get());
  ASSERT_TRUE(refused[0].done);
  EXPECT_EQ(s->queue_depth(), 7);
  std::vector<ActJob> none;
  EXPECT_TRUE(s->SubmitActs(none).ok());  // an empty group is admitted even when full
  release->Notify();
  out.WaitFor(7);
  s->Shutdown();
  // The group ran in one batch with the Act before it (distinct episodes, one key, max_batch 8).
  ASSERT_EQ(rec.batches.size(), 1u);
  EXPECT_EQ(rec.batches[0].size(), 7u);
  for (auto& [tag, r] : out.results) EXPECT_TRUE(tag == "first" || tag == "group") << tag;
  EXPECT_EQ(out.count(), 7);
  // After shutdown a group is refused as UNAVAILABLE.
  std::vector<ActJob> after;
  after.push_back(Job(MakeStored("after"), "k", "after", &out));
  EXPECT_EQ(s->SubmitActs(after).code(), absl::StatusCode::kUnavailable);
}

TEST(SchedulerTest, AReservationHoldsOnePlaceAndAStoppingWorkerWaitsForIt) {
  Recorder rec;
  SchedulerOptions o;
  o.max_queue = 2;
  o.max_batch = 8;
  auto s = MakeScheduler(&rec, o);
  auto release = BlockWorker(*s);
  Collected out;
  ASSERT_TRUE(s->SubmitAct(Job(MakeStored("first"), "k", "first", &out)).ok());
  // One item waiting and one place reserved: the queue counts as full.
  ASSERT_TRUE(s->Reserve().ok());
  EXPECT_EQ(s->Reserve().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_EQ(s->SubmitAct(Job(MakeStored("late"), "k", "late", &out)).code(), absl::StatusCode::kResourceExhausted);
  s->Unreserve();  // given back: room for one more again
  ASSERT_TRUE(s->Reserve().ok());
  // Shutdown while the reservation is held: the worker runs what is queued, then waits for the
  // reserved group instead of exiting past it.
  release->Notify();
  std::thread stopper([&] { s->Shutdown(); });
  out.WaitFor(1);
  // Once the stopper is in, no new place is granted (until then one may be: it is given back).
  absl::Status late = s->Reserve();
  for (int tries = 0; late.ok() && tries < 3000; ++tries) {
    s->Unreserve();
    absl::SleepFor(absl::Milliseconds(10));
    late = s->Reserve();
  }
  EXPECT_EQ(late.code(), absl::StatusCode::kUnavailable);
  std::vector<ActJob> group;
  for (int i = 0; i < 3; ++i) group.push_back(Job(MakeStored("g" + std::to_string(i)), "k", "group", &out));
  s->SubmitReserved(group);
  stopper.join();
  EXPECT_EQ(out.count(), 4);
  for (auto& [tag, r] : out.results) EXPECT_TRUE(tag == "first" || tag == "group") << tag;
}

TEST(SchedulerTest, ExpiredAndCancelledRequestsAreDroppedBeforeLaunch) {
  Recorder rec;
  auto s = MakeScheduler(&rec);
  auto release = BlockWorker(*s);
  Collected out;
  auto ep = MakeStored("a");
  ActJob expired = Job(ep, "k", "expired", &out);
  expired.deadline = absl::Now() + absl::Milliseconds(20);
  ActJob cancelled = Job(ep, "k", "cancelled", &out);
  cancelled.cancelled = MakeCancelFlag();
  auto flag = cancelled.cancelled;
  ASSERT_TRUE(s->SubmitAct(std::move(expired)).ok());
  ASSERT_TRUE(s->SubmitAct(std::move(cancelled)).ok());
  ASSERT_TRUE(s->SubmitAct(Job(ep, "k", "ok", &out)).ok());
  absl::Status task_status;
  EngineTask task;
  task.deadline = absl::Now() + absl::Milliseconds(20);
  task.run = [&](absl::Status st) { task_status = st; };
  ASSERT_TRUE(s->SubmitTask(std::move(task)).ok());
  flag->store(true);
  absl::SleepFor(absl::Milliseconds(40));
  release->Notify();
  out.WaitFor(3);
  s->Shutdown();
  ASSERT_EQ(out.results.size(), 3u);
  EXPECT_EQ(out.results[0].first, "expired");
  EXPECT_EQ(out.results[0].second.output.status().code(), absl::StatusCode::kDeadlineExceeded);
  EXPECT_THAT(out.results[0].second.output.status().message(), HasSubstr("in the server's queue"));
  EXPECT_EQ(out.results[0].second.batch_size, 0);
  EXPECT_GT(out.results[0].second.queue_s, 0.02);
  EXPECT_EQ(out.results[1].first, "cancelled");
  EXPECT_EQ(out.results[1].second.output.status().code(), absl::StatusCode::kCancelled);
  EXPECT_EQ(out.results[2].first, "ok");
  EXPECT_TRUE(out.results[2].second.output.ok());
  EXPECT_GT(out.results[2].second.queue_s, 0.02);  // it waited behind the blocked worker
  EXPECT_EQ(task_status.code(), absl::StatusCode::kDeadlineExceeded);
  // Only the live Act reached the batch function.
  EXPECT_EQ(rec.batches.size(), 1u);
}

TEST(SchedulerTest, BatchesGroupByKeyWithOneActPerEpisodeInOrder) {
  Recorder rec;
  SchedulerOptions o;
  o.max_batch = 4;
  std::vector<int> batch_sizes;
  o.on_batch = [&](const SchedulerBatchInfo& b) { batch_sizes.push_back(b.size); };
  auto s = MakeScheduler(&rec, o);
  auto release = BlockWorker(*s);
  Collected out;
  auto a = MakeStored("a"), b = MakeStored("b"), c = MakeStored("c"), d = MakeStored("d");
  ASSERT_TRUE(s->SubmitAct(Job(a, "k1", "a1", &out)).ok());
  ASSERT_TRUE(s->SubmitAct(Job(b, "k1", "b1", &out)).ok());
  ASSERT_TRUE(s->SubmitAct(Job(a, "k1", "a2", &out)).ok());  // same episode: next batch
  ASSERT_TRUE(s->SubmitAct(Job(c, "k2", "c1", &out)).ok());  // other options: own batch
  ASSERT_TRUE(s->SubmitAct(Job(d, "k1", "d1", &out)).ok());
  release->Notify();
  out.WaitFor(5);
  s->Shutdown();
  EXPECT_THAT(rec.batches, ElementsAre(ElementsAre("k1:a", "k1:b", "k1:d"), ElementsAre("k1:a"), ElementsAre("k2:c")));
  EXPECT_THAT(batch_sizes, ElementsAre(3, 1, 1));
  std::vector<std::string> order;
  for (auto& [tag, r] : out.results) order.push_back(tag + "/" + std::to_string(r.batch_size));
  EXPECT_THAT(order, ElementsAre("a1/3", "b1/3", "d1/3", "a2/1", "c1/1"));
}

TEST(SchedulerTest, TasksAreBarriersForBatching) {
  Recorder rec;
  SchedulerOptions o;
  o.max_batch = 8;
  auto s = MakeScheduler(&rec, o);
  auto release = BlockWorker(*s);
  Collected out;
  auto a = MakeStored("a"), b = MakeStored("b");
  std::vector<std::string> trace;
  ASSERT_TRUE(s->SubmitAct(Job(a, "k", "a1", &out)).ok());
  EngineTask task;
  task.run = [&](absl::Status) {
    absl::MutexLock lock(&out.mu);
    trace.push_back("task after " + std::to_string(out.results.size()));
  };
  ASSERT_TRUE(s->SubmitTask(std::move(task)).ok());
  ASSERT_TRUE(s->SubmitAct(Job(b, "k", "b1", &out)).ok());
  release->Notify();
  out.WaitFor(2);
  s->Shutdown();
  EXPECT_THAT(rec.batches, ElementsAre(ElementsAre("k:a"), ElementsAre("k:b")));
  EXPECT_THAT(trace, ElementsAre("task after 1"));
}

TEST(SchedulerTest, ShutdownFinishesQueuedWorkThenRefuses) {
  Recorder rec;
  auto s = MakeScheduler(&rec);
  auto release = BlockWorker(*s);
  Collected out;
  auto ep = MakeStored("a");
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(s->SubmitAct(Job(ep, "k", "x", &out)).ok());
  std::thread stopper([&] { s->Shutdown(); });
  // Probe with tasks until one is refused: then Shutdown has begun, however slowly the thread started.
  std::atomic<int> probes_run{0};
  int probes_accepted = 0;
  for (;;) {
    EngineTask probe;
    probe.run = [&](absl::Status st) {
      if (st.ok()) ++probes_run;
    };
    const absl::Status st = s->SubmitTask(std::move(probe), QueueLimit::kBypass);
    if (!st.ok()) {
      EXPECT_EQ(st.code(), absl::StatusCode::kUnavailable) << st;
      break;
    }
    ++probes_accepted;
    absl::SleepFor(absl::Milliseconds(1));
  }
  const absl::Status refused = s->SubmitAct(Job(ep, "k", "late", &out));
  EXPECT_EQ(refused.code(), absl::StatusCode::kUnavailable);
  release->Notify();
  stopper.join();
  EXPECT_EQ(out.count(), 5);
  EXPECT_EQ(probes_run.load(), probes_accepted);  // accepted before the shutdown: finished, not dropped
  EXPECT_EQ(ep->in_use.load(), 0);
}

TEST(SchedulerTest, QueueDepthIsReported) {
  Recorder rec;
  SchedulerOptions o;
  std::atomic<int> last_depth{-1};
  std::atomic<int> max_depth{0};
  o.on_queue_depth = [&](int d) {
    last_depth = d;
    if (d > max_depth) max_depth = d;
  };
  auto s = MakeScheduler(&rec, o);
  auto release = BlockWorker(*s);
  Collected out;
  auto ep = MakeStored("a");
  for (int i = 0; i < 4; ++i) ASSERT_TRUE(s->SubmitAct(Job(ep, "k", "x", &out)).ok());
  EXPECT_EQ(last_depth.load(), 4);
  release->Notify();
  out.WaitFor(4);
  s->Shutdown();
  EXPECT_EQ(max_depth.load(), 4);
  EXPECT_EQ(last_depth.load(), 0);
}

TEST(SchedulerTest, LoadCountsQueuedAndRunningItems) {
  Recorder rec;
  SchedulerOptions o;
  o.max_queue = 2;
  o.name = "cuda:3";
  auto s = MakeScheduler(&rec, o);
  EXPECT_EQ(s->load().work(), 0);
  auto release = BlockWorker(*s);  // one task running
  SchedulerLoad load = s->load();
  EXPECT_EQ(load.queued, 0);
  EXPECT_EQ(load.running, 1);
  Collected out;
  auto ep = MakeStored("a");
  ASSERT_TRUE(s->SubmitAct(Job(ep, "k", "x", &out)).ok());
  ASSERT_TRUE(s->SubmitAct(Job(ep, "k", "x", &out)).ok());
  load = s->load();
  EXPECT_EQ(load.queued, 2);
  EXPECT_EQ(load.running, 1);
  EXPECT_EQ(load.work(), 3);
  // A named scheduler says whose queue is full.
  const absl::Status full = s->SubmitAct(Job(ep, "k", "refused", &out));
  EXPECT_THAT(full.message(), HasSubstr("the request queue is full on cuda:3 (2 requests waiting)"));
  release->Notify();
  out.WaitFor(2);
  s->Shutdown();
  EXPECT_EQ(s->load().work(), 0);
}

// The engine path: RunActsOneByOne gives the same chunks as calling the engine directly.
TEST(SchedulerTest, RunsRealEngineActsLikeTheEngineItself) {
  std::unique_ptr<Engine> engine;
  auto s = Scheduler::Create({}, [&]() -> absl::StatusOr<ActBatchFn> {
    EngineOptions eo;
    eo.synthetic_preset = "pi0-tiny";
    eo.synthetic_seed = 3;
    auto e = Engine::Create(eo);
    if (!e.ok()) return e.status();
    engine = *std::move(e);
    return RunActsOneByOne(engine.get());
  });
  ASSERT_TRUE(s.ok()) << s.status();
  InferenceOptions options = InferenceOptionsFromPreset("pi0").value();
  options.num_steps = 3;
  const int size = engine->config().vision.image_size;
  std::vector<uint8_t> pixels(static_cast<size_t>(size) * size * 3);
  for (size_t i = 0; i < pixels.size(); ++i) pixels[i] = static_cast<uint8_t>(i * 13 + 5);
  Observation obs;
  obs.images.push_back(NamedImage{engine->config().camera_names[0], size, size, pixels.data()});
  obs.state.assign(engine->robot_state_dim(), 0.5f);

  std::unique_ptr<Episode> direct_ep, sched_ep;
  ASSERT_TRUE((*s)->RunOnWorker([&] {
                    direct_ep = engine->StartEpisode("stack the blocks", options, 11).value();
                    sched_ep = engine->StartEpisode("stack the blocks", options, 11).value();
                  })
                  .ok());
  std::vector<std::vector<float>> direct;
  ASSERT_TRUE((*s)->RunOnWorker([&] {
                    for (int i = 0; i < 3; ++i) direct.push_back(engine->Act(*direct_ep, obs).value().actions);
                  })
                  .ok());
  auto stored = std::make_shared<StoredEpisode>("e", std::move(sched_ep), 0, absl::Now());
  Collected out;
  for (int i = 0; i < 3; ++i) {
    ActJob job = Job(stored, stored->signature, "act", &out);
    job.observation = obs;
    ASSERT_TRUE((*s)->SubmitAct(std::move(job)).ok());
  }
  out.WaitFor(3);
  for (int i = 0; i < 3; ++i) {
    ASSERT_TRUE(out.results[i].second.output.ok()) << out.results[i].second.output.status();
    EXPECT_EQ(out.results[i].second.output->step_index, i);
    EXPECT_EQ(out.results[i].second.output->actions, direct[i]) << "act " << i;
  }
  EXPECT_NE(direct[0], direct[1]);  // fresh noise each Act
  ASSERT_TRUE((*s)->RunOnWorker([&] {
                    stored.reset();
                    direct_ep.reset();
                    engine.reset();
                  })
                  .ok());
  (*s)->Shutdown();
}

// RunActsBatched: Acts of several episodes queued together run as one batch (the batch size is
// reported to each) and give the chunks of the engine's own Acts.
TEST(SchedulerTest, RunsQueuedActsOfSeveralEpisodesAsOneEngineBatch) {
  std::unique_ptr<Engine> engine;
  SchedulerOptions so;
  so.max_batch = 3;
  auto s = Scheduler::Create(so, [&]() -> absl::StatusOr<ActBatchFn> {
    EngineOptions eo;
    eo.synthetic_preset = "pi0-tiny";
    eo.synthetic_seed = 5;
    auto e = Engine::Create(eo);
    if (!e.ok()) return e.status();
    engine = *std::move(e);
    BLURR_RETURN_IF_ERROR(engine->ReserveBatch(3));
    return RunActsBatched(engine.get());
  });
  ASSERT_TRUE(s.ok()) << s.status();
  InferenceOptions options = InferenceOptionsFromPreset("pi0").value();
  options.num_steps = 2;
  const int size = engine->config().vision.image_size;
  std::vector<uint8_t> pixels(static_cast<size_t>(size) * size * 3);
  for (size_t i = 0; i < pixels.size(); ++i) pixels[i] = static_cast<uint8_t>(i * 7 + 1);
  Observation obs;
  obs.images.push_back(NamedImage{engine->config().camera_names[0], size, size, pixels.data()});
  obs.state.assign(engine->robot_state_dim(), -0.25f);
  const std::vector<std::string> instructions = {"pick up the can", "close the drawer", "move the sponge left"};
  std::vector<std::unique_ptr<Episode>> direct_eps, sched_eps;
  ASSERT_TRUE((*s)->RunOnWorker([&] {
                    for (int i = 0; i < 3; ++i) {
                      direct_eps.push_back(engine->StartEpisode(instructions[i], options, 70 + i).value());
                      sched_eps.push_back(engine->StartEpisode(instructions[i], options, 70 + i).value());
                    }
                  })
                  .ok());
  std::vector<std::vector<float>> direct;
  ASSERT_TRUE((*s)->RunOnWorker([&] {
                    for (int i = 0; i < 3; ++i) direct.push_back(engine->Act(*direct_eps[i], obs).value().actions);
                  })
                  .ok());
  std::vector<std::shared_ptr<StoredEpisode>> stored;
  for (int i = 0; i < 3; ++i) {
    stored.push_back(std::make_shared<StoredEpisode>("e" + std::to_string(i), std::move(sched_eps[i]), 0, absl::Now()));
  }
  Collected out;
  auto release = BlockWorker(**s);
  for (int i = 0; i < 3; ++i) {
    ActJob job = Job(stored[i], stored[i]->signature, std::to_string(i), &out);
    job.observation = obs;
    ASSERT_TRUE((*s)->SubmitAct(std::move(job)).ok());
  }
  release->Notify();
  out.WaitFor(3);
  for (const auto& [tag, result] : out.results) {
    const int i = std::stoi(tag);
    ASSERT_TRUE(result.output.ok()) << result.output.status();
    EXPECT_EQ(result.batch_size, 3);
    double num = 0, den = 0;
    for (size_t j = 0; j < direct[i].size(); ++j) {
      num += (result.output->actions[j] - direct[i][j]) * (result.output->actions[j] - direct[i][j]);
      den += direct[i][j] * direct[i][j];
    }
    EXPECT_LT(std::sqrt(num / den), 2e-6) << "episode " << i;
  }
  ASSERT_TRUE((*s)->RunOnWorker([&] {
                    stored.clear();
                    direct_eps.clear();
                    engine.reset();
                  })
                  .ok());
  (*s)->Shutdown();
}

}  // namespace
}  // namespace blurr
