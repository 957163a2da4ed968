#include "engine/runtime/episode_store.h"

#include <atomic>
#include <random>
#include <set>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

namespace blurr {
namespace {

using ::testing::HasSubstr;

// A clock the test moves by hand.
struct FakeClock {
  absl::Time now = absl::FromUnixSeconds(1700000000);
  std::function<absl::Time()> fn() {
    return [this] { return now; };
  }
};

std::unique_ptr<Episode> MakeEpisode(const std::string& instruction = "pick up the cup") {
  auto e = std::make_unique<Episode>();
  e->instruction = instruction;
  return e;
}

EpisodeStoreOptions Options(FakeClock* clock) {
  EpisodeStoreOptions o;
  o.max_episodes = 8;
  o.cache_limit_bytes = 1000;
  o.idle_ttl = absl::Seconds(60);
  o.tombstone_ttl = absl::Seconds(600);
  o.now = clock->fn();
  return o;
}

TEST(EpisodeStoreTest, ValidatesIds) {
  EXPECT_TRUE(EpisodeStore::ValidateId("robot-7 / run 3").ok());
  EXPECT_TRUE(EpisodeStore::ValidateId(std::string(128, 'x')).ok());
  const absl::Status empty = EpisodeStore::ValidateId("");
  EXPECT_EQ(empty.code(), absl::StatusCode::kInvalidArgument);
  const absl::Status too_long = EpisodeStore::ValidateId(std::string(129, 'x'));
  EXPECT_EQ(too_long.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(too_long.message(), HasSubstr("129 characters"));
  EXPECT_THAT(too_long.message(), HasSubstr("at most 128"));
  const absl::Status tab = EpisodeStore::ValidateId("a\tb");
  EXPECT_EQ(tab.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(tab.message(), HasSubstr("0x09 at position 1"));
  EXPECT_EQ(EpisodeStore::ValidateId("caf\xc3\xa9").code(), absl::StatusCode::kInvalidArgument);
}

TEST(EpisodeStoreTest, GeneratedIdsAreValidAndDistinct) {
  FakeClock clock;
  EpisodeStore store(Options(&clock));
  std::set<std::string> ids;
  for (int i = 0; i < 200; ++i) {
    const std::string id = store.GenerateId();
    EXPECT_TRUE(EpisodeStore::ValidateId(id).ok()) << id;
    ids.insert(id);
  }
  EXPECT_EQ(ids.size(), 200u);
}

TEST(EpisodeStoreTest, InsertFindEndAndTheThreeNotFoundMessages) {
  FakeClock clock;
  EpisodeStore store(Options(&clock));
  auto inserted = store.Insert("a", MakeEpisode("wipe the table"), 100);
  ASSERT_TRUE(inserted.ok()) << inserted.status();
  EXPECT_FALSE(inserted->replaced);
  auto found = store.Find("a");
  ASSERT_TRUE(found.ok());
  EXPECT_EQ(found->get(), inserted->episode.get());
  EXPECT_EQ((*found)->id, "a");
  EXPECT_EQ(store.stats().episodes, 1);
  EXPECT_EQ(store.stats().cache_bytes, 100u);

  const absl::Status unknown = store.Find("b").status();
  EXPECT_EQ(unknown.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(unknown.message(), HasSubstr("unknown episode 'b'"));

  auto ended = store.End("a");
  ASSERT_TRUE(ended.ok());
  EXPECT_EQ(ended->get(), inserted->episode.get());  // the handle outlives the removal
  {
    absl::MutexLock lock(&(*ended)->mu);
    EXPECT_EQ((*ended)->episode->instruction, "wipe the table");
  }
  const absl::Status after_end = store.Find("a").status();
  EXPECT_EQ(after_end.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(after_end.message(), HasSubstr("episode 'a' ended"));
  EXPECT_EQ(store.End("a").status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(store.stats().episodes, 0);
  EXPECT_EQ(store.stats().cache_bytes, 0u);
}

TEST(EpisodeStoreTest, StartingAnExistingIdReplacesIt) {
  FakeClock clock;
  std::vector<EpisodeRemoval> removals;
  EpisodeStoreOptions o = Options(&clock);
  o.on_removal = [&](EpisodeRemoval r) { removals.push_back(r); };
  EpisodeStore store(o);
  auto first = store.Insert("robot", MakeEpisode("open the drawer"), 300);
  ASSERT_TRUE(first.ok());
  auto second = store.Insert("robot", MakeEpisode("close the drawer"), 200);
  ASSERT_TRUE(second.ok());
  EXPECT_TRUE(second->replaced);
  ASSERT_EQ(second->removed.size(), 1u);
  EXPECT_EQ(second->removed[0].get(), first->episode.get());
  EXPECT_EQ(removals, std::vector<EpisodeRemoval>{EpisodeRemoval::kReplaced});
  auto found = store.Find("robot");
  ASSERT_TRUE(found.ok());
  absl::MutexLock lock(&(*found)->mu);
  EXPECT_EQ((*found)->episode->instruction, "close the drawer");
  EXPECT_EQ(store.stats().episodes, 1);
  EXPECT_EQ(store.stats().cache_bytes, 200u);
}

TEST(EpisodeStoreTest, EvictsLeastRecentlyUsedBeyondMaxEpisodes) {
  FakeClock clock;
  std::vector<EpisodeRemoval> removals;
  EpisodeStoreOptions o = Options(&clock);
  o.max_episodes = 2;
  o.on_removal = [&](EpisodeRemoval r) { removals.push_back(r); };
  EpisodeStore store(o);
  ASSERT_TRUE(store.Insert("a", MakeEpisode(), 10).ok());
  clock.now += absl::Seconds(1);
  ASSERT_TRUE(store.Insert("b", MakeEpisode(), 10).ok());
  clock.now += absl::Seconds(1);
  ASSERT_TRUE(store.Find("a").ok());  // now b is the least recently used
  clock.now += absl::Seconds(1);
  auto c = store.Insert("c", MakeEpisode(), 10);
  ASSERT_TRUE(c.ok());
  ASSERT_EQ(c->removed.size(), 1u);
  EXPECT_EQ(c->removed[0]->id, "b");
  EXPECT_EQ(removals, std::vector<EpisodeRemoval>{EpisodeRemoval::kLru});
  EXPECT_TRUE(store.Find("a").ok());
  EXPECT_TRUE(store.Find("c").ok());
  const absl::Status evicted = store.Find("b").status();
  EXPECT_EQ(evicted.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(evicted.message(), HasSubstr("episode 'b' was evicted (least recently used"));
  EXPECT_THAT(evicted.message(), HasSubstr("StartEpisode"));
}

TEST(EpisodeStoreTest, EvictsToStayUnderTheByteBudget) {
  FakeClock clock;
  EpisodeStore store(Options(&clock));  // 1000 bytes
  ASSERT_TRUE(store.Insert("a", MakeEpisode(), 400).ok());
  ASSERT_TRUE(store.Insert("b", MakeEpisode(), 400).ok());
  auto c = store.Insert("c", MakeEpisode(), 400);
  ASSERT_TRUE(c.ok());
  ASSERT_EQ(c->removed.size(), 1u);
  EXPECT_EQ(c->removed[0]->id, "a");
  EXPECT_EQ(store.stats().cache_bytes, 800u);
  // Replacing b with a bigger episode makes room by evicting c, never b's own new self.
  auto b2 = store.Insert("b", MakeEpisode(), 900);
  ASSERT_TRUE(b2.ok());
  EXPECT_TRUE(b2->replaced);
  EXPECT_EQ(store.stats().episodes, 1);
  EXPECT_EQ(store.stats().cache_bytes, 900u);

  const absl::Status huge = store.Insert("d", MakeEpisode(), 1001).status();
  EXPECT_EQ(huge.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(huge.message(), HasSubstr("1001 bytes"));
  EXPECT_TRUE(store.Find("b").ok());  // a refused insert evicts nothing
}

// One pool per device: the byte budget is each device's, the episode count the store's.
EpisodeStoreOptions TwoDevices(FakeClock* clock) {
  EpisodeStoreOptions o = Options(clock);  // 8 episodes, 1000 bytes per pool
  o.device_names = {"cuda:0", "cuda:1"};
  return o;
}

TEST(EpisodeStoreTest, EachDeviceHasItsOwnBytePool) {
  FakeClock clock;
  EpisodeStore store(TwoDevices(&clock));
  EXPECT_EQ(store.devices(), 2);
  ASSERT_TRUE(store.Insert("a0", MakeEpisode(), 600, 0).ok());
  ASSERT_TRUE(store.Insert("b1", MakeEpisode(), 700, 1).ok());  // 1300 in all: each pool still fits
  auto found = store.Find("b1");
  ASSERT_TRUE(found.ok());
  EXPECT_EQ((*found)->device, 1);
  EXPECT_EQ(store.DeviceOf("a0"), 0);
  EXPECT_EQ(store.DeviceOf("b1"), 1);
  EXPECT_EQ(store.DeviceOf("nobody"), std::nullopt);
  std::vector<EpisodeStoreStats> pools = store.DeviceStats();
  ASSERT_EQ(pools.size(), 2u);
  EXPECT_EQ(pools[0].episodes, 1);
  EXPECT_EQ(pools[0].cache_bytes, 600u);
  EXPECT_EQ(pools[1].cache_bytes, 700u);
  EXPECT_EQ(store.stats().cache_bytes, 1300u);

  // Device 0 full: its own least recently used episode goes, never device 1's (older though it is).
  clock.now += absl::Seconds(1);
  ASSERT_TRUE(store.Find("a0").ok());
  ASSERT_TRUE(store.Insert("c0", MakeEpisode(), 300, 0).ok());  // 900 on device 0
  auto d0 = store.Insert("d0", MakeEpisode(), 500, 0);
  ASSERT_TRUE(d0.ok());
  ASSERT_EQ(d0->removed.size(), 1u);
  EXPECT_EQ(d0->removed[0]->id, "a0");
  EXPECT_EQ(d0->removed[0]->device, 0);
  EXPECT_TRUE(store.Find("b1").ok());
  pools = store.DeviceStats();
  EXPECT_EQ(pools[0].cache_bytes, 800u);
  EXPECT_EQ(pools[0].episodes, 2);
  EXPECT_EQ(pools[1].cache_bytes, 700u);

  // Too big for one pool, though the pools together could hold it.
  const absl::Status huge = store.Insert("e1", MakeEpisode(), 1500, 1).status();
  EXPECT_EQ(huge.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(huge.message(), HasSubstr("1000 bytes on cuda:1"));
  EXPECT_EQ(store.Insert("f", MakeEpisode(), 10, 2).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(store.Insert("f", MakeEpisode(), 10, -1).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(EpisodeStoreTest, TheEpisodeCountIsTheWholeStores) {
  FakeClock clock;
  EpisodeStoreOptions o = TwoDevices(&clock);
  o.max_episodes = 2;
  EpisodeStore store(o);
  ASSERT_TRUE(store.Insert("old1", MakeEpisode(), 10, 1).ok());
  clock.now += absl::Seconds(1);
  ASSERT_TRUE(store.Insert("new0", MakeEpisode(), 10, 0).ok());
  // A third episode on device 0 evicts the least recently used of the store, on device 1.
  auto third = store.Insert("third0", MakeEpisode(), 10, 0);
  ASSERT_TRUE(third.ok());
  ASSERT_EQ(third->removed.size(), 1u);
  EXPECT_EQ(third->removed[0]->id, "old1");
  EXPECT_EQ(third->removed[0]->device, 1);
  const std::vector<EpisodeStoreStats> pools = store.DeviceStats();
  EXPECT_EQ(pools[0].episodes, 2);
  EXPECT_EQ(pools[1].episodes, 0);
  EXPECT_EQ(pools[1].cache_bytes, 0u);
  const absl::Status evicted = store.Find("old1").status();
  EXPECT_THAT(evicted.message(), HasSubstr("at most 2 episodes and 1000 bytes of episode caches per device"));
  // Replacing an ID moves it to the device it is inserted on; the old one is handed back.
  auto moved = store.Insert("new0", MakeEpisode(), 10, 1);
  ASSERT_TRUE(moved.ok());
  EXPECT_TRUE(moved->replaced);
  EXPECT_EQ(store.DeviceOf("new0"), 1);
  EXPECT_EQ(store.DeviceStats()[0].episodes, 1);
  EXPECT_EQ(store.Clear().size(), 2u);
  EXPECT_EQ(store.DeviceStats()[1].cache_bytes, 0u);
}

TEST(EpisodeStoreTest, BusyEpisodesAreNeverEvicted) {
  FakeClock clock;
  EpisodeStoreOptions o = Options(&clock);
  o.max_episodes = 2;
  EpisodeStore store(o);
  ASSERT_TRUE(store.Insert("a", MakeEpisode(), 10).ok());
  ASSERT_TRUE(store.Insert("b", MakeEpisode(), 10).ok());
  EpisodeLease busy_a(store.Find("a").value());
  ASSERT_TRUE(store.Find("b").ok());  // b most recent; a is LRU but busy
  auto c = store.Insert("c", MakeEpisode(), 10);
  ASSERT_TRUE(c.ok());
  ASSERT_EQ(c->removed.size(), 1u);
  EXPECT_EQ(c->removed[0]->id, "b");
  EpisodeLease busy_c(c->episode);
  const absl::Status full = store.Insert("d", MakeEpisode(), 10).status();
  EXPECT_EQ(full.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_THAT(full.message(), HasSubstr("every episode is in use"));
  busy_a = EpisodeLease();
  EXPECT_EQ(busy_c->in_use.load(), 1);
  auto d = store.Insert("d", MakeEpisode(), 10);
  ASSERT_TRUE(d.ok());
  ASSERT_EQ(d->removed.size(), 1u);
  EXPECT_EQ(d->removed[0]->id, "a");
}

TEST(EpisodeStoreTest, IdleTtlEvictsIdleEpisodesOnly) {
  FakeClock clock;
  std::vector<EpisodeRemoval> removals;
  EpisodeStoreOptions o = Options(&clock);
  o.on_removal = [&](EpisodeRemoval r) { removals.push_back(r); };
  EpisodeStore store(o);
  ASSERT_TRUE(store.Insert("idle", MakeEpisode(), 10).ok());
  ASSERT_TRUE(store.Insert("busy", MakeEpisode(), 10).ok());
  ASSERT_TRUE(store.Insert("active", MakeEpisode(), 10).ok());
  EpisodeLease lease(store.Find("busy").value());
  clock.now += absl::Seconds(50);
  EXPECT_TRUE(store.EvictIdle().empty());
  store.Touch(*store.Find("active").value());
  clock.now += absl::Seconds(20);  // idle and busy: 70 s; active: 20 s
  auto evicted = store.EvictIdle();
  ASSERT_EQ(evicted.size(), 1u);
  EXPECT_EQ(evicted[0]->id, "idle");
  EXPECT_EQ(removals, std::vector<EpisodeRemoval>{EpisodeRemoval::kIdleTtl});
  const absl::Status s = store.Find("idle").status();
  EXPECT_EQ(s.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(s.message(), HasSubstr("was evicted (idle for longer than the episode TTL of 1m"));
  EXPECT_TRUE(store.Find("active").ok());
  EXPECT_TRUE(store.Find("busy").ok());
}

TEST(EpisodeStoreTest, RemovedIdsAreForgottenAfterTheTombstoneTtl) {
  FakeClock clock;
  EpisodeStore store(Options(&clock));
  ASSERT_TRUE(store.Insert("a", MakeEpisode(), 10).ok());
  ASSERT_TRUE(store.End("a").ok());
  EXPECT_THAT(store.Find("a").status().message(), HasSubstr("ended"));
  clock.now += absl::Seconds(601);
  store.EvictIdle();
  EXPECT_THAT(store.Find("a").status().message(), HasSubstr("unknown episode 'a'"));
  // A restarted ID is live again and not reported as ended.
  ASSERT_TRUE(store.Insert("a", MakeEpisode(), 10).ok());
  EXPECT_TRUE(store.Find("a").ok());
}

TEST(EpisodeStoreTest, TombstonesAreBounded) {
  FakeClock clock;
  EpisodeStoreOptions o = Options(&clock);
  o.max_tombstones = 4;
  EpisodeStore store(o);
  for (int i = 0; i < 10; ++i) {
    const std::string id = "e" + std::to_string(i);
    ASSERT_TRUE(store.Insert(id, MakeEpisode(), 10).ok());
    ASSERT_TRUE(store.End(id).ok());
  }
  EXPECT_THAT(store.Find("e0").status().message(), HasSubstr("unknown"));
  EXPECT_THAT(store.Find("e9").status().message(), HasSubstr("ended"));
}

TEST(EpisodeStoreTest, FootprintCountsDeviceAndHostBytes) {
  Episode e;
  e.instruction = std::string(100, 'x');
  const size_t without_chunk = EpisodeFootprintBytes(e, 0);
  EXPECT_GE(without_chunk, sizeof(Episode) + 100);
  EXPECT_EQ(EpisodeFootprintBytes(e, 50 * 7), without_chunk + 50 * 7 * sizeof(float));
}

TEST(EpisodeStoreTest, ConcurrentUseKeepsTheBooksStraight) {
  EpisodeStoreOptions o;
  o.max_episodes = 16;
  o.cache_limit_bytes = 16 * 100;
  EpisodeStore store(o);
  constexpr int kThreads = 4;
  constexpr int kOps = 2000;
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&store, t] {
      std::mt19937 rng(t);
      for (int i = 0; i < kOps; ++i) {
        const std::string id = "ep" + std::to_string(rng() % 24);
        switch (rng() % 4) {
          case 0: (void)store.Insert(id, MakeEpisode(), 50 + rng() % 50); break;
          case 1: (void)store.End(id); break;
          case 2: {
            auto found = store.Find(id);
            if (found.ok()) {
              EpisodeLease lease(*found);
              absl::MutexLock lock(&lease->mu);
              lease->episode->acts++;
              store.Touch(*lease.get());
            }
            break;
          }
          default: (void)store.EvictIdle(); break;
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  const EpisodeStoreStats stats = store.stats();
  EXPECT_LE(stats.episodes, 16);
  EXPECT_LE(stats.cache_bytes, 1600u);
  size_t bytes = 0;
  int count = 0;
  for (const auto& e : store.Clear()) {
    bytes += e->bytes;
    ++count;
    EXPECT_EQ(e->in_use.load(), 0);
  }
  EXPECT_EQ(count, stats.episodes);
  EXPECT_EQ(bytes, stats.cache_bytes);
  EXPECT_EQ(store.stats().episodes, 0);
}

}  // namespace
}  // namespace blurr
