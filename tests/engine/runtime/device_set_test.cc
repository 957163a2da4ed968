// Several devices of one host: the --device list, the placement rule, and routing through a
// DeviceSet of real schedulers (with recording batch functions instead of engines) over a real
// episode store with one pool per device.
#include "engine/runtime/device_set.h"

#include <atomic>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/notification.h"
#include "runtime_test_util.h"

namespace blurr {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

std::vector<std::string> Names(const std::vector<DeviceSpec>& devices) {
  std::vector<std::string> out;
  for (const DeviceSpec& d : devices) out.push_back(d.name);
  return out;
}

absl::StatusOr<int> NoCuda() { return absl::UnavailableError("no CUDA driver in this test"); }

// ---- ParseDeviceList ----------------------------------------------------------------------------

TEST(ParseDeviceListTest, SingleDevicesAndLists) {
  auto cpu = ParseDeviceList("cpu", NoCuda);
  ASSERT_TRUE(cpu.ok()) << cpu.status();
  ASSERT_EQ(cpu->size(), 1u);
  EXPECT_EQ((*cpu)[0].name, "cpu:0");
  EXPECT_TRUE((*cpu)[0].device.is_cpu());

  auto cuda = ParseDeviceList("cuda", NoCuda);
  ASSERT_TRUE(cuda.ok()) << cuda.status();
  EXPECT_THAT(Names(*cuda), ElementsAre("cuda:0"));
  EXPECT_EQ((*cuda)[0].device, Device::Cuda(0));

  auto gpus = ParseDeviceList("cuda:3, cuda:1", NoCuda);  // order kept, spaces allowed
  ASSERT_TRUE(gpus.ok()) << gpus.status();
  EXPECT_THAT(Names(*gpus), ElementsAre("cuda:3", "cuda:1"));
  EXPECT_EQ((*gpus)[0].device, Device::Cuda(3));
  EXPECT_EQ((*gpus)[1].device, Device::Cuda(1));

  auto cpus = ParseDeviceList("cpu:0,cpu:1,cpu:2", NoCuda);
  ASSERT_TRUE(cpus.ok()) << cpus.status();
  EXPECT_THAT(Names(*cpus), ElementsAre("cpu:0", "cpu:1", "cpu:2"));
  for (const DeviceSpec& d : *cpus) EXPECT_EQ(d.device, Device::Cpu());
}

TEST(ParseDeviceListTest, CudaAllAsksTheDriver) {
  auto all = ParseDeviceList("cuda:all", [] { return absl::StatusOr<int>(3); });
  ASSERT_TRUE(all.ok()) << all.status();
  EXPECT_THAT(Names(*all), ElementsAre("cuda:0", "cuda:1", "cuda:2"));
  EXPECT_EQ((*all)[2].device, Device::Cuda(2));

  auto none = ParseDeviceList("cuda:all", [] { return absl::StatusOr<int>(0); });
  EXPECT_EQ(none.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_THAT(none.status().message(), HasSubstr("no CUDA device"));

  auto no_driver = ParseDeviceList("cuda:all", NoCuda);
  EXPECT_EQ(no_driver.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_THAT(no_driver.status().message(), HasSubstr("no CUDA driver in this test"));

  // Without cuda:all the driver is never asked.
  int asked = 0;
  auto counted = [&asked]() -> absl::StatusOr<int> {
    ++asked;
    return 2;
  };
  EXPECT_TRUE(ParseDeviceList("cuda:0,cuda:1", counted).ok());
  EXPECT_EQ(asked, 0);
}

TEST(ParseDeviceListTest, ErrorsNameTheBadElement) {
  struct Case {
    const char* text;
    const char* message;
  };
  const Case cases[] = {
      {"tpu", "'tpu' (element 1) is not a device; expected cpu, cpu:K, cuda, cuda:N or cuda:all"},
      {"cuda:0,cuda:x", "'cuda:x' (element 2) is not a device"},
      {"cuda:0,cuda:-1", "'cuda:-1' (element 2) is not a device"},
      {"cpu:99999", "'cpu:99999' (element 1) is not a device"},
      {"cuda:0,cuda:0", "'cuda:0' (element 2) is already listed as element 1"},
      {"cuda,cuda:0", "'cuda:0' (element 2) is already listed as element 1"},
      {"cpu:0,cpu", "'cpu' (element 2, that is cpu:0) is already listed as element 1"},
      {"cuda:0,cpu:0", "'cpu:0' (element 2) is not of the kind of 'cuda:0' (element 1)"},
      {"cuda:0,,cuda:1", "element 2 of 'cuda:0,,cuda:1' is empty"},
      {"cuda:0,", "element 2 of 'cuda:0,' is empty"},
      {"cuda:1,cuda:all", "'cuda:all' (element 2) means every CUDA device"},
      {"", "no device given"},
      {"  ", "no device given"},
  };
  for (const Case& c : cases) {
    auto r = ParseDeviceList(c.text, [] { return absl::StatusOr<int>(2); });
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << c.text;
    EXPECT_THAT(r.status().message(), HasSubstr(c.message)) << c.text;
  }
}

// ---- LeastLoadedDevice --------------------------------------------------------------------------

TEST(LeastLoadedDeviceTest, LeastWorkThenFewestBytesThenLowestIndex) {
  EXPECT_EQ(LeastLoadedDevice({}), -1);
  EXPECT_EQ(LeastLoadedDevice({{0, 0}}), 0);
  // Queued work decides first, whatever the bytes.
  EXPECT_EQ(LeastLoadedDevice({{2, 0}, {1, 900}, {3, 0}}), 1);
  // Equal work: the fewest pool bytes.
  EXPECT_EQ(LeastLoadedDevice({{1, 500}, {1, 200}, {1, 300}}), 1);
  EXPECT_EQ(LeastLoadedDevice({{0, 500}, {4, 0}, {0, 100}}), 2);
  // Equal work and bytes: the lowest index.
  EXPECT_EQ(LeastLoadedDevice({{1, 100}, {0, 100}, {0, 100}}), 1);
  EXPECT_EQ(LeastLoadedDevice({{0, 0}, {0, 0}, {0, 0}}), 0);
}

// ---- DeviceSet ----------------------------------------------------------------------------------

// One device: a scheduler whose batch function records the episodes it ran.
struct FakeDevice {
  absl::Mutex mu;
  std::vector<std::string> ran;  // episode IDs, in run order
  std::thread::id worker;
  std::unique_ptr<Scheduler> scheduler;

  FakeDevice(const std::string& name, int max_queue) {
    SchedulerOptions o;
    o.max_queue = max_queue;
    o.name = name;
    auto s = Scheduler::Create(o, [this]() -> absl::StatusOr<ActBatchFn> {
      worker = std::this_thread::get_id();
      return [this](absl::Span<ActJob* const> batch) {
        std::vector<absl::StatusOr<ActOutput>> out;
        absl::MutexLock lock(&mu);
        for (ActJob* job : batch) {
          ran.push_back(job->episode->id);
          out.push_back(ActOutput{});
        }
        return out;
      };
    });
    EXPECT_TRUE(s.ok()) << s.status();
    scheduler = *std::move(s);
  }
  std::vector<std::string> Ran() {
    absl::MutexLock lock(&mu);
    return ran;
  }
  // Parks the worker until the returned notification is notified (work piles up in the queue).
  std::shared_ptr<absl::Notification> Block() { return testing_util::BlockWorker(*scheduler); }
};

class DeviceSetTest : public ::testing::Test {
 protected:
  static constexpr int kDevices = 3;

  void SetUp() override {
    EpisodeStoreOptions so;
    so.max_episodes = 64;
    so.cache_limit_bytes = 10000;
    so.device_names = {"cpu:0", "cpu:1", "cpu:2"};
    store_ = std::make_unique<EpisodeStore>(so);
    std::vector<DeviceSet::Member> members;
    for (int d = 0; d < kDevices; ++d) {
      devices_.push_back(std::make_unique<FakeDevice>(so.device_names[d], /*max_queue=*/2));
      members.push_back({so.device_names[d], nullptr, devices_.back()->scheduler.get()});
    }
    set_ = std::make_unique<DeviceSet>(std::move(members), store_.get());
  }
  void TearDown() override {
    for (auto& d : devices_) d->scheduler->Shutdown();
  }

  std::shared_ptr<StoredEpisode> Insert(const std::string& id, size_t bytes, int device) {
    auto r = store_->Insert(id, std::make_unique<Episode>(), bytes, device);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? r->episode : nullptr;
  }

  // An Act on `episode` whose completion is counted in `done`.
  ActJob Job(std::shared_ptr<StoredEpisode> episode, absl::Notification* done = nullptr) {
    ActJob job;
    job.episode = EpisodeLease(std::move(episode));
    job.batch_key = "k";
    job.done = [done](ActJobResult r) {
      EXPECT_TRUE(r.output.ok()) << r.output.status();
      if (done != nullptr) done->Notify();
    };
    return job;
  }

  std::unique_ptr<EpisodeStore> store_;
  std::vector<std::unique_ptr<FakeDevice>> devices_;
  std::unique_ptr<DeviceSet> set_;
};

TEST_F(DeviceSetTest, IdleDevicesFillByPoolBytesThenIndex) {
  EXPECT_EQ(set_->Place("a"), 0);  // all empty: the first
  Insert("a", 300, 0);
  EXPECT_EQ(set_->Place("b"), 1);
  Insert("b", 100, 1);
  EXPECT_EQ(set_->Place("c"), 2);
  Insert("c", 200, 2);
  EXPECT_EQ(set_->Place("d"), 1);  // 300, 100, 200 bytes
  Insert("d", 100, 1);
  EXPECT_EQ(set_->Place("e"), 1);  // 300, 200, 200: the lower index of the two
  const std::vector<DeviceLoad> loads = set_->Loads();
  ASSERT_EQ(loads.size(), 3u);
  EXPECT_EQ(loads[0].episode_bytes, 300u);
  EXPECT_EQ(loads[1].episode_bytes, 200u);
  EXPECT_EQ(loads[2].episode_bytes, 200u);
  for (const DeviceLoad& l : loads) EXPECT_EQ(l.queued_work, 0);
}

TEST_F(DeviceSetTest, QueuedWorkOutweighsPoolBytes) {
  Insert("big", 5000, 1);  // device 1 holds the most bytes
  auto release = devices_[0]->Block();  // device 0: one task running
  auto on_2 = Insert("on-2", 10, 2);
  auto release_2 = devices_[2]->Block();  // device 2: one task running and an Act queued behind it
  ASSERT_TRUE(set_->SubmitAct(Job(on_2)).ok());
  std::vector<DeviceLoad> loads = set_->Loads();
  EXPECT_EQ(loads[0].queued_work, 1);
  EXPECT_EQ(loads[1].queued_work, 0);
  EXPECT_EQ(loads[2].queued_work, 2);
  EXPECT_EQ(set_->Place("new"), 1);  // idle beats empty
  release->Notify();
  release_2->Notify();
}

TEST_F(DeviceSetTest, LiveEpisodesStayOnTheirDevice) {
  auto sticky = Insert("sticky", 9000, 2);
  auto release = devices_[2]->Block();  // and device 2 is busy too
  EXPECT_EQ(set_->Place("sticky"), 2);
  EXPECT_EQ(set_->Place("other"), 0);
  // A replacement inserted elsewhere (a race) replaces it wherever it was.
  auto moved = store_->Insert("sticky", std::make_unique<Episode>(), 10, 0);
  ASSERT_TRUE(moved.ok());
  EXPECT_TRUE(moved->replaced);
  ASSERT_EQ(moved->removed.size(), 1u);
  EXPECT_EQ(moved->removed[0]->device, 2);
  EXPECT_EQ(store_->DeviceStats()[2].episodes, 0);
  EXPECT_EQ(store_->DeviceStats()[0].episodes, 1);
  EXPECT_EQ(set_->Place("sticky"), 0);
  release->Notify();
}

TEST_F(DeviceSetTest, ConcurrentPlacementsSpreadOverTheDevices) {
  // Every worker busy, room for two queued items each: six StartEpisodes placed at once must land
  // two on each device. Placements that read the same loads would stack onto one device and
  // overflow its queue (without the lock in PlaceAndSubmit, this test fails).
  std::vector<std::shared_ptr<absl::Notification>> releases;
  for (auto& d : devices_) releases.push_back(d->Block());
  constexpr int kStarts = 2 * kDevices;
  std::atomic<int> ran{0};
  std::vector<absl::StatusOr<int>> placed(kStarts, absl::UnknownError("not placed"));
  std::vector<std::thread> threads;
  for (int i = 0; i < kStarts; ++i) {
    threads.emplace_back([&, i] {
      placed[i] = set_->PlaceAndSubmit(absl::StrCat("ep-", i), [&](int device) {
        absl::SleepFor(absl::Milliseconds(5));  // widens the gap between placing and queueing
        EngineTask task;
        task.run = [&ran, device](absl::Status st) {
          EXPECT_TRUE(st.ok()) << "device " << device << ": " << st;
          ++ran;
        };
        return task;
      });
    });
  }
  for (std::thread& t : threads) t.join();
  const std::vector<DeviceLoad> loads = set_->Loads();
  for (auto& r : releases) r->Notify();  // before any check can return: the workers must not stay parked
  for (auto& d : devices_) d->scheduler->Shutdown();
  std::vector<int> per_device(kDevices, 0);
  int accepted = 0;
  for (const absl::StatusOr<int>& p : placed) {
    EXPECT_TRUE(p.ok()) << p.status();
    if (p.ok()) ++per_device[*p], ++accepted;
  }
  EXPECT_THAT(per_device, ElementsAre(2, 2, 2));
  for (const DeviceLoad& l : loads) EXPECT_EQ(l.queued_work, 3);  // the blocker and two starts
  EXPECT_EQ(ran.load(), accepted);
}

TEST_F(DeviceSetTest, PlaceAndSubmitKeepsALiveEpisodeOnItsDeviceAndPassesRefusalsOn) {
  Insert("live", 10, 2);
  absl::Notification done;
  absl::StatusOr<int> placed = set_->PlaceAndSubmit("live", [&](int device) {
    EXPECT_EQ(device, 2);
    EngineTask task;
    task.run = [&done](absl::Status) { done.Notify(); };
    return task;
  });
  ASSERT_TRUE(placed.ok()) << placed.status();
  EXPECT_EQ(*placed, 2);
  ASSERT_TRUE(done.WaitForNotificationWithTimeout(absl::Seconds(30)));
  devices_[2]->scheduler->Shutdown();
  placed = set_->PlaceAndSubmit("live", [](int) {
    EngineTask task;
    task.run = [](absl::Status) {};
    return task;
  });
  EXPECT_EQ(placed.status().code(), absl::StatusCode::kUnavailable) << placed.status();
}

TEST_F(DeviceSetTest, ActsRunOnTheirEpisodesDevice) {
  auto a = Insert("a", 10, 0);
  auto b = Insert("b", 10, 1);
  auto c = Insert("c", 10, 2);
  absl::Notification da, db, dc, db2;
  ASSERT_TRUE(set_->SubmitAct(Job(b, &db)).ok());
  ASSERT_TRUE(set_->SubmitAct(Job(c, &dc)).ok());
  ASSERT_TRUE(set_->SubmitAct(Job(a, &da)).ok());
  ASSERT_TRUE(set_->SubmitAct(Job(b, &db2)).ok());
  for (absl::Notification* n : {&da, &db, &dc, &db2}) ASSERT_TRUE(n->WaitForNotificationWithTimeout(absl::Seconds(30)));
  EXPECT_THAT(devices_[0]->Ran(), ElementsAre("a"));
  EXPECT_THAT(devices_[1]->Ran(), ElementsAre("b", "b"));
  EXPECT_THAT(devices_[2]->Ran(), ElementsAre("c"));
}

TEST_F(DeviceSetTest, AFullQueueOnOneDeviceLeavesTheOthersServing) {
  auto on_0 = Insert("on-0", 10, 0);
  auto on_1 = Insert("on-1", 10, 1);
  auto release = devices_[1]->Block();
  ASSERT_TRUE(set_->SubmitAct(Job(on_1)).ok());
  ASSERT_TRUE(set_->SubmitAct(Job(on_1)).ok());  // max_queue 2: device 1 is full
  const absl::Status full = set_->SubmitAct(Job(on_1));
  EXPECT_EQ(full.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(full.message(), HasSubstr("the request queue is full on cpu:1"));
  // Device 0 runs its Act while device 1 is still blocked, and new episodes avoid device 1.
  absl::Notification done;
  ASSERT_TRUE(set_->SubmitAct(Job(on_0, &done)).ok());
  ASSERT_TRUE(done.WaitForNotificationWithTimeout(absl::Seconds(30)));
  EXPECT_THAT(devices_[0]->Ran(), ElementsAre("on-0"));
  EXPECT_TRUE(devices_[1]->Ran().empty());
  EXPECT_NE(set_->Place("new"), 1);
  release->Notify();
}

TEST_F(DeviceSetTest, AGroupOfActsIsAdmittedOnEveryDeviceItTouchesOrRefusedWhole) {
  auto release_0 = devices_[0]->Block();  // device 0: its worker parked, so its queue only fills
  auto release_1 = devices_[1]->Block();
  std::vector<std::shared_ptr<StoredEpisode>> eps;
  for (int i = 0; i < 9; ++i) eps.push_back(Insert("e" + std::to_string(i), 10, i % 3));
  // Device 1 full (max_queue 2), then a group of 9: three per device, in the order e0..e8.
  auto filler = Insert("filler", 10, 1);
  ASSERT_TRUE(set_->SubmitAct(Job(filler)).ok());
  ASSERT_TRUE(set_->SubmitAct(Job(filler)).ok());
  std::vector<absl::Notification> done(9);
  auto make_jobs = [&](bool may_run) {
    std::vector<ActJob> jobs;
    for (int i = 0; i < 9; ++i) {
      ActJob job = Job(eps[i], &done[i]);
      if (!may_run) job.done = [](ActJobResult) { ADD_FAILURE() << "a refused job's done ran"; };
      jobs.push_back(std::move(job));
    }
    return jobs;
  };
  std::vector<ActJob> jobs = make_jobs(/*may_run=*/false);
  // Devices 0 and 2 have room for it; device 1 does not, so none of the step is queued.
  const absl::Status refused = set_->SubmitActs(jobs);
  EXPECT_EQ(refused.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(refused.message(), HasSubstr("the request queue is full on cpu:1"));
  for (int i = 0; i < 9; ++i) {
    EXPECT_EQ(jobs[i].episode.get(), eps[i].get()) << i;  // left to the caller as it was
    EXPECT_TRUE(jobs[i].done) << i;
  }
  EXPECT_EQ(set_->Loads()[0].queued_work, 1);  // the parked worker's task, nothing queued
  EXPECT_EQ(set_->Loads()[2].queued_work, 0);
  // The places held on device 0 and 2 were given back: device 0 still takes max_queue (2) Acts.
  auto lone = Insert("lone", 10, 0);
  ASSERT_TRUE(set_->SubmitAct(Job(lone)).ok());
  ASSERT_TRUE(set_->SubmitAct(Job(lone)).ok());
  EXPECT_EQ(set_->SubmitAct(Job(lone)).code(), absl::StatusCode::kResourceExhausted);
  release_0->Notify();
  release_1->Notify();
  // Once the queues drain, the same step is admitted whole and runs on its three devices.
  for (int d = 0; d < kDevices; ++d) {
    for (int tries = 0; set_->Loads()[d].queued_work > 0 && tries < 3000; ++tries) absl::SleepFor(absl::Milliseconds(10));
  }
  jobs = make_jobs(/*may_run=*/true);
  ASSERT_TRUE(set_->SubmitActs(jobs).ok());
  for (int i = 0; i < 9; ++i) ASSERT_TRUE(done[i].WaitForNotificationWithTimeout(absl::Seconds(30))) << i;
  EXPECT_THAT(devices_[0]->Ran(), ElementsAre("lone", "lone", "e0", "e3", "e6"));
  EXPECT_THAT(devices_[1]->Ran(), ElementsAre("filler", "filler", "e1", "e4", "e7"));
  EXPECT_THAT(devices_[2]->Ran(), ElementsAre("e2", "e5", "e8"));
}

TEST_F(DeviceSetTest, EndRunsOnTheEpisodesDeviceAfterItsQueuedActs) {
  auto ep = Insert("ending", 10, 2);
  auto release = devices_[2]->Block();
  ASSERT_TRUE(set_->SubmitAct(Job(ep)).ok());
  ep.reset();
  absl::Notification ended;
  std::thread::id ran_on;
  std::vector<std::string> ran_before;
  ASSERT_TRUE(set_->End("ending", [&](std::shared_ptr<StoredEpisode> e) {
                     EXPECT_EQ(e->id, "ending");
                     ran_on = std::this_thread::get_id();
                     ran_before = devices_[2]->Ran();
                     ended.Notify();
                   })
                  .ok());
  // Gone from the store at once; freed on its worker after the queued Act.
  EXPECT_EQ(store_->Find("ending").status().code(), absl::StatusCode::kNotFound);
  EXPECT_FALSE(ended.HasBeenNotified());
  release->Notify();
  ASSERT_TRUE(ended.WaitForNotificationWithTimeout(absl::Seconds(30)));
  EXPECT_EQ(ran_on, devices_[2]->worker);
  EXPECT_THAT(ran_before, ElementsAre("ending"));
}

TEST_F(DeviceSetTest, UnknownAndEndedEpisodesAreNotFound) {
  bool called = false;
  const absl::Status unknown = set_->End("nobody", [&](std::shared_ptr<StoredEpisode>) { called = true; });
  EXPECT_EQ(unknown.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(unknown.message(), HasSubstr("unknown episode 'nobody'"));
  Insert("once", 10, 1);
  absl::Notification ended;
  ASSERT_TRUE(set_->End("once", [&](std::shared_ptr<StoredEpisode>) { ended.Notify(); }).ok());
  ASSERT_TRUE(ended.WaitForNotificationWithTimeout(absl::Seconds(30)));
  const absl::Status again = set_->End("once", [&](std::shared_ptr<StoredEpisode>) { called = true; });
  EXPECT_EQ(again.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(again.message(), HasSubstr("episode 'once' ended"));
  EXPECT_FALSE(called);
  EXPECT_EQ(store_->Find("once").status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(set_->Place("once"), 0);  // no longer sticky
}

TEST_F(DeviceSetTest, ReleaseDropsEpisodesOnTheirDevices) {
  std::vector<std::shared_ptr<StoredEpisode>> removed = {Insert("r0", 10, 0), Insert("r2a", 10, 2),
                                                         Insert("r2b", 10, 2)};
  for (const auto& e : removed) ASSERT_NE(e, nullptr);
  removed = store_->Clear();
  std::weak_ptr<StoredEpisode> watch = removed[0];
  absl::Mutex mu;
  std::vector<std::pair<int, std::thread::id>> after;
  absl::Notification both;
  set_->Release(std::move(removed), [&](int device) {
    absl::MutexLock lock(&mu);
    after.emplace_back(device, std::this_thread::get_id());
    if (after.size() == 2) both.Notify();
  });
  ASSERT_TRUE(both.WaitForNotificationWithTimeout(absl::Seconds(30)));
  absl::MutexLock lock(&mu);
  ASSERT_EQ(after.size(), 2u);  // devices 0 and 2, once each
  std::sort(after.begin(), after.end());
  EXPECT_EQ(after[0].first, 0);
  EXPECT_EQ(after[0].second, devices_[0]->worker);
  EXPECT_EQ(after[1].first, 2);
  EXPECT_EQ(after[1].second, devices_[2]->worker);
  EXPECT_TRUE(watch.expired());
}

}  // namespace
}  // namespace blurr
