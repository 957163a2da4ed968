// blurr-server with --max_batch 4: Acts of different episodes queued together run as one model
// pass (Engine::ActBatch). Each robot still gets its own chunk (its solo chunk up to the order of
// sums in the stacked GEMMs), the responses say how many ran together, a bad item fails alone, and
// the batch-size histogram sees the batches.
#include <cmath>
#include <map>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "tests/server/shared_server_fixture.h"

namespace blurr::testing {
namespace {

using ::testing::HasSubstr;

double RelL2(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size() || a.empty()) return INFINITY;
  double num = 0, den = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    num += (double(a[i]) - b[i]) * (double(a[i]) - b[i]);
    den += double(b[i]) * b[i];
  }
  return std::sqrt(num / std::max(den, 1e-300));
}

std::vector<float> Chunk(const v1::ActResponse& r) { return {r.actions().begin(), r.actions().end()}; }

class BatchingServerTest : public SharedServerTest<BatchingServerTest> {
 public:
  static std::vector<std::string> ServerArgs() { return {"--seed", "9", "--warmup_acts", "1", "--max_batch", "4", "--max_queue", "6"};
  }

 protected:

  static v1::StartEpisodeRequest StartRequest(const std::string& id, int e) {
    v1::StartEpisodeRequest req;
    req.set_episode_id(id);
    req.set_instruction(absl::StrCat("robot ", e, ": put the cube ", e % 2 ? "in the bowl" : "on the plate"));
    req.set_noise_seed(300 + e);
    req.set_has_noise_seed(true);
    req.mutable_options()->set_num_steps(3);
    return req;
  }

  std::string Start(const std::string& id, int e) {
    v1::StartEpisodeResponse resp;
    auto ctx = Context();
    const grpc::Status s = stub_->StartEpisode(ctx.get(), StartRequest(id, e), &resp);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return resp.episode_id();
  }
};

TEST_F(BatchingServerTest, ServerInfoReportsTheBatchLimit) {
  v1::GetServerInfoResponse info;
  auto ctx = Context();
  ASSERT_TRUE(stub_->GetServerInfo(ctx.get(), {}, &info).ok());
  EXPECT_EQ(info.max_batch(), 4);
}

// Six robots driven concurrently, then one BatchAct over all six: every chunk is the robot's solo
// chunk (same seeds, same observations), the robots' chunks differ, and the BatchAct's items ran
// in passes of up to 4.
TEST_F(BatchingServerTest, BatchedRobotsGetTheirSoloChunks) {
  constexpr int kRobots = 6;
  constexpr int kActs = 3;
  auto run = [&](const std::string& prefix, int e, std::vector<std::vector<float>>* out) {
    RunEpisodeActs(*channel_, *shape_, StartRequest(absl::StrCat(prefix, e), e), kActs, 500 * e, out);
  };
  std::vector<std::vector<std::vector<float>>> solo(kRobots), together(kRobots);
  for (int e = 0; e < kRobots; ++e) run("solo-", e, &solo[e]);
  std::vector<std::thread> threads;
  for (int e = 0; e < kRobots; ++e) threads.emplace_back([&, e] { run("together-", e, &together[e]); });
  for (auto& t : threads) t.join();
  for (int e = 0; e < kRobots; ++e) {
    ASSERT_EQ(together[e].size(), static_cast<size_t>(kActs));
    for (int i = 0; i < kActs; ++i) {
      EXPECT_LT(RelL2(together[e][i], solo[e][i]), 1e-5) << "robot " << e << " act " << i;
    }
    if (e > 0) {
      EXPECT_GT(RelL2(solo[e][0], solo[0][0]), 1e-2) << "robots must differ to prove isolation";
    }
  }

  std::vector<std::vector<float>> solo_next;
  for (int e = 0; e < kRobots; ++e) {
    v1::ActResponse resp;
    auto ctx = Context();
    ASSERT_TRUE(stub_->Act(ctx.get(), MakeActRequest(absl::StrCat("solo-", e), *shape_, 500 * e + kActs), &resp).ok());
    EXPECT_EQ(resp.timing().batch_size(), 1);
    solo_next.push_back(Chunk(resp));
  }
  v1::BatchActRequest batch;
  for (int e = 0; e < kRobots; ++e) {
    *batch.add_requests() = MakeActRequest(absl::StrCat("together-", e), *shape_, 500 * e + kActs);
  }
  v1::BatchActResponse batched;
  auto ctx = Context();
  ASSERT_TRUE(stub_->BatchAct(ctx.get(), batch, &batched).ok());
  ASSERT_EQ(batched.items_size(), kRobots);
  int largest = 0;
  for (int e = 0; e < kRobots; ++e) {
    ASSERT_EQ(batched.items(e).code(), 0) << batched.items(e).message();
    const v1::ActResponse& r = batched.items(e).response();
    EXPECT_EQ(r.first_step_index(), kActs);
    EXPECT_LT(RelL2(Chunk(r), solo_next[e]), 1e-5) << "robot " << e;
    EXPECT_GE(r.timing().batch_size(), 1);
    EXPECT_LE(r.timing().batch_size(), 4);
    largest = std::max(largest, r.timing().batch_size());
  }
  EXPECT_GT(largest, 1) << "the six items of one BatchAct are queued together: some ran in one pass";

  const std::string metrics = HttpGet(server_->metrics_address(), "/metrics");
  const std::optional<double> batches = MetricValue(metrics, R"(blurr_batch_size_count{device="cpu:0"})");
  const std::optional<double> acts = MetricValue(metrics, R"(blurr_batch_size_sum{device="cpu:0"})");
  ASSERT_TRUE(batches.has_value() && acts.has_value()) << metrics.substr(0, 2000);
  EXPECT_LT(*batches, *acts) << "fewer batches than Acts: some ran together";
}

// A BatchAct of more items than the queue holds (a lock-step evaluator's step with many envs) is
// admitted whole: every item runs, in passes of max_batch, none refused by the queue limit.
TEST_F(BatchingServerTest, ABatchActLargerThanTheQueueRunsWhole) {
  constexpr int kItems = 14;  // --max_queue 6, --max_batch 4
  v1::BatchActRequest batch;
  for (int e = 0; e < kItems; ++e) {
    const std::string id = Start(absl::StrCat("wide-", e), e);
    *batch.add_requests() = MakeActRequest(id, *shape_, e);
  }
  v1::BatchActResponse resp;
  auto ctx = Context();
  ASSERT_TRUE(stub_->BatchAct(ctx.get(), batch, &resp).ok());
  ASSERT_EQ(resp.items_size(), kItems);
  std::map<int, int> items_by_batch_size;
  for (int e = 0; e < kItems; ++e) {
    ASSERT_EQ(resp.items(e).code(), grpc::StatusCode::OK) << e << ": " << resp.items(e).message();
    EXPECT_EQ(resp.items(e).response().first_step_index(), 0);
    ++items_by_batch_size[resp.items(e).response().timing().batch_size()];
  }
  // Queued side by side while the worker was idle: passes of 4, 4, 4 and 2.
  EXPECT_EQ(items_by_batch_size, (std::map<int, int>{{2, 2}, {4, 12}}));
}

// A bad item among good ones of other episodes fails alone; the others still run together.
TEST_F(BatchingServerTest, ABadItemFailsAloneInABatch) {
  std::vector<std::string> ids;
  for (int e = 0; e < 3; ++e) ids.push_back(Start(absl::StrCat("mixed-", e), 10 + e));
  v1::BatchActRequest batch;
  *batch.add_requests() = MakeActRequest(ids[0], *shape_, 1);
  v1::ActRequest bad = MakeActRequest(ids[1], *shape_, 2);
  bad.mutable_observation()->mutable_state()->RemoveLast();
  *batch.add_requests() = bad;
  *batch.add_requests() = MakeActRequest(ids[2], *shape_, 3);
  v1::BatchActResponse resp;
  auto ctx = Context();
  ASSERT_TRUE(stub_->BatchAct(ctx.get(), batch, &resp).ok());
  ASSERT_EQ(resp.items_size(), 3);
  EXPECT_EQ(resp.items(0).code(), grpc::StatusCode::OK) << resp.items(0).message();
  EXPECT_EQ(resp.items(1).code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(resp.items(1).message(), HasSubstr("state"));
  EXPECT_EQ(resp.items(2).code(), grpc::StatusCode::OK) << resp.items(2).message();
  // The rejected episode is unharmed: its next Act is its first.
  v1::ActResponse next;
  auto actx = Context();
  ASSERT_TRUE(stub_->Act(actx.get(), MakeActRequest(ids[1], *shape_, 4), &next).ok());
  EXPECT_EQ(next.first_step_index(), 0);
}

}  // namespace
}  // namespace blurr::testing
