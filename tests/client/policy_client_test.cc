// blurr::PolicyClient and the load runner against an in-process fake PolicyService on a free
// loopback port: retries, deadlines, metadata, status codes, BatchAct items, StreamAct, load
// statistics. (The real server is exercised in end_to_end_test.cc.)
#include <atomic>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/synchronization/mutex.h"
#include "absl/time/clock.h"
#include "client/cpp/load_runner.h"
#include "client/cpp/policy_client.h"
#include "gmock/gmock.h"
#include "grpcpp/server.h"
#include "grpcpp/server_builder.h"
#include "grpcpp/security/server_credentials.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

struct SeenCall {
  std::string method;
  std::multimap<std::string, std::string> metadata;
  double deadline_s = 0;  // seconds from receipt to the call's deadline
};

// actions[r * 2 + c] = first pixel + state[c] + 10 r: the test can check the round trip.
class FakeService final : public v1::PolicyService::Service {
 public:
  std::atomic<int> unavailable_left{0};
  std::atomic<int> max_batch_act_items{256};  // GetServerInfo's
  std::atomic<bool> stall_acts{false};  // Act answers only once the client has given up on it

  std::vector<SeenCall> calls() {
    absl::MutexLock lock(&mu_);
    return calls_;
  }

  grpc::Status GetServerInfo(grpc::ServerContext* c, const v1::GetServerInfoRequest*,
                             v1::GetServerInfoResponse* r) override {
    if (auto s = Enter("GetServerInfo", c); !s.ok()) return s;
    r->add_cameras("base_0_rgb");
    r->set_state_dim(2);
    r->set_horizon(3);
    r->set_action_dim(2);
    r->set_device("fake");
    r->set_max_batch_act_items(max_batch_act_items.load());
    v1::DeviceInfo* d = r->add_devices();
    d->set_name("cuda:1");
    d->set_episodes_active(2);
    return grpc::Status::OK;
  }
  grpc::Status StartEpisode(grpc::ServerContext* c, const v1::StartEpisodeRequest* q,
                            v1::StartEpisodeResponse* r) override {
    if (auto s = Enter("StartEpisode", c); !s.ok()) return s;
    r->set_episode_id(q->episode_id().empty() ? "ep-server" : q->episode_id());
    r->add_cameras("base_0_rgb");
    r->set_state_dim(2);
    r->set_horizon(3);
    r->set_action_dim(2);
    return grpc::Status::OK;
  }
  grpc::Status Act(grpc::ServerContext* c, const v1::ActRequest* q, v1::ActResponse* r) override {
    if (auto s = Enter("Act", c); !s.ok()) return s;
    if (stall_acts.load()) {
      while (!c->IsCancelled()) absl::SleepFor(absl::Milliseconds(1));
      return grpc::Status(grpc::StatusCode::CANCELLED, "the client gave up");
    }
    return Chunk(*q, r);
  }
  std::vector<int> batch_sizes() {
    absl::MutexLock lock(&mu_);
    return batch_sizes_;
  }

  grpc::Status BatchAct(grpc::ServerContext* c, const v1::BatchActRequest* q, v1::BatchActResponse* r) override {
    if (auto s = Enter("BatchAct", c); !s.ok()) return s;
    {
      absl::MutexLock lock(&mu_);
      batch_sizes_.push_back(q->requests_size());
    }
    for (const v1::ActRequest& one : q->requests()) {
      v1::BatchActItem* item = r->add_items();
      grpc::Status s = Chunk(one, item->mutable_response());
      item->set_code(s.error_code());
      item->set_message(s.error_message());
    }
    return grpc::Status::OK;
  }
  grpc::Status StreamAct(grpc::ServerContext* c,
                         grpc::ServerReaderWriter<v1::StreamActResponse, v1::ActRequest>* stream) override {
    if (auto s = Enter("StreamAct", c); !s.ok()) return s;
    v1::ActRequest q;
    while (stream->Read(&q)) {
      v1::StreamActResponse out;
      grpc::Status s = Chunk(q, out.mutable_response());
      out.set_code(s.error_code());
      out.set_message(s.error_message());
      stream->Write(out);
    }
    return grpc::Status::OK;
  }
  grpc::Status EndEpisode(grpc::ServerContext* c, const v1::EndEpisodeRequest* q, v1::EndEpisodeResponse* r) override {
    if (auto s = Enter("EndEpisode", c); !s.ok()) return s;
    if (q->episode_id() == "ep-unknown") {
      return grpc::Status(grpc::StatusCode::NOT_FOUND, "unknown episode 'ep-unknown'");
    }
    r->set_acts(3);
    return grpc::Status::OK;
  }

 private:
  grpc::Status Enter(const std::string& method, grpc::ServerContext* c) {
    SeenCall call;
    call.method = method;
    for (const auto& [k, v] : c->client_metadata()) call.metadata.emplace(std::string(k.data(), k.size()), std::string(v.data(), v.size()));
    call.deadline_s = std::chrono::duration<double>(c->deadline() - std::chrono::system_clock::now()).count();
    {
      absl::MutexLock lock(&mu_);
      calls_.push_back(std::move(call));
    }
    if (unavailable_left.fetch_sub(1) > 0) return grpc::Status(grpc::StatusCode::UNAVAILABLE, "warming up");
    return grpc::Status::OK;
  }

  static grpc::Status Chunk(const v1::ActRequest& q, v1::ActResponse* r) {
    const v1::Observation& o = q.observation();
    if (o.images_size() == 0) return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "no image");
    const v1::Image& im = o.images(0);
    if (im.data().size() != static_cast<size_t>(im.width()) * im.height() * 3) {
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "image bytes disagree with its size");
    }
    if (o.state_size() != 2) return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "state must have 2 values");
    r->set_episode_id(q.episode_id());
    r->set_horizon(3);
    r->set_action_dim(2);
    for (int row = 0; row < 3; ++row) {
      for (int col = 0; col < 2; ++col) r->add_actions(static_cast<uint8_t>(im.data()[0]) + o.state(col) + 10 * row);
    }
    r->set_capture_timestamp_ns(q.capture_timestamp_ns());
    r->mutable_timing()->set_engine_s(0.001);
    r->mutable_timing()->set_total_s(0.0012);
    r->mutable_timing()->set_batch_size(3);  // as if three robots shared each engine pass
    return grpc::Status::OK;
  }

  absl::Mutex mu_;
  std::vector<SeenCall> calls_ ABSL_GUARDED_BY(mu_);
  std::vector<int> batch_sizes_ ABSL_GUARDED_BY(mu_);  // requests per BatchAct call
};

class PolicyClientTest : public ::testing::Test {
 protected:
  void SetUp() override {
    grpc::ServerBuilder builder;
    int port = 0;
    builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
    builder.RegisterService(&service_);
    server_ = builder.BuildAndStart();
    ASSERT_NE(server_, nullptr);
    ASSERT_GT(port, 0);
    target_ = "127.0.0.1:" + std::to_string(port);
  }
  void TearDown() override {
    if (server_) server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  }

  std::unique_ptr<PolicyClient> Client(PolicyClientOptions o = {}) {
    o.target = target_;
    auto c = PolicyClient::Create(o);
    EXPECT_TRUE(c.ok()) << c.status();
    return c.ok() ? *std::move(c) : nullptr;
  }

  // Client options of the load runner's tests. Each robot opens its own channel; on a loaded CI
  // machine a first connection attempt can fail and gRPC then waits ~1 s before reconnecting:
  // retries that span it keep these tests about the load runner. (Seen once in CI: a robot's
  // StartEpisode never reached the server.)
  PolicyClientOptions LoadClientOptions() const {
    PolicyClientOptions o;
    o.target = target_;
    o.retry = {.max_attempts = 12, .initial_backoff = absl::Milliseconds(100), .max_backoff = absl::Milliseconds(500)};
    return o;
  }

  static v1::ActRequest Request(const std::string& episode, uint8_t pixel, std::vector<float> state) {
    v1::ActRequest q;
    q.set_episode_id(episode);
    std::vector<uint8_t> rgb(4 * 5 * 3, pixel);
    AddRgbImage("base_0_rgb", 5, 4, rgb, q.mutable_observation());
    for (float v : state) q.mutable_observation()->add_state(v);
    return q;
  }

  FakeService service_;
  std::unique_ptr<grpc::Server> server_;
  std::string target_;
};

TEST_F(PolicyClientTest, ActRoundTripMetadataAndDeadline) {
  PolicyClientOptions o;
  o.timeout = absl::Seconds(7);
  o.bearer_token = "s3cret";
  auto client = Client(o);
  v1::StartEpisodeRequest start;
  start.set_episode_id("ep-1");
  auto episode = client->StartEpisode(start);
  ASSERT_TRUE(episode.ok()) << episode.status();
  v1::ActRequest q = Request("ep-1", 9, {0.5f, -2.0f});
  q.set_capture_timestamp_ns(4242);
  auto r = client->Act(q, {.timeout = absl::Seconds(3)});
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_THAT(r->actions(), ElementsAre(9.5f, 7.0f, 19.5f, 17.0f, 29.5f, 27.0f));
  EXPECT_EQ(r->capture_timestamp_ns(), 4242);

  const std::vector<SeenCall> calls = service_.calls();
  ASSERT_EQ(calls.size(), 2u);
  for (const SeenCall& c : calls) {
    EXPECT_EQ(c.metadata.find("authorization")->second, "Bearer s3cret") << c.method;
    ASSERT_EQ(c.metadata.count(kEpisodeIdMetadataKey), 1u) << c.method;
    EXPECT_EQ(c.metadata.find(kEpisodeIdMetadataKey)->second, "ep-1");
  }
  // The default deadline on StartEpisode, the per-call one on Act.
  EXPECT_GT(calls[0].deadline_s, 5.0);
  EXPECT_LE(calls[0].deadline_s, 7.1);
  EXPECT_GT(calls[1].deadline_s, 1.0);
  EXPECT_LE(calls[1].deadline_s, 3.1);
}

TEST_F(PolicyClientTest, RetriesUnavailableWithBackoffThenSucceeds) {
  service_.unavailable_left = 2;
  PolicyClientOptions o;
  o.retry = {.max_attempts = 3, .initial_backoff = absl::Milliseconds(40), .jitter = 0.0};
  auto client = Client(o);
  const absl::Time t0 = absl::Now();
  auto info = client->GetServerInfo();
  const absl::Duration elapsed = absl::Now() - t0;
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_EQ(info->device(), "fake");
  ASSERT_EQ(info->devices_size(), 1);  // per-device placement survives the round trip
  EXPECT_EQ(info->devices(0).name(), "cuda:1");
  EXPECT_EQ(info->devices(0).episodes_active(), 2);
  EXPECT_EQ(service_.calls().size(), 3u);
  EXPECT_GE(elapsed, absl::Milliseconds(40 + 80 - 5));
  EXPECT_EQ(service_.calls()[0].metadata.count(kEpisodeIdMetadataKey), 0u);  // not an episode call
}

TEST_F(PolicyClientTest, RetriesAreBoundedAndKeepTheServersStatus) {
  service_.unavailable_left = 100;
  PolicyClientOptions o;
  o.retry = {.max_attempts = 2, .initial_backoff = absl::Milliseconds(5)};
  auto client = Client(o);
  auto info = client->GetServerInfo();
  EXPECT_EQ(info.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_EQ(info.status().message(), "warming up");
  EXPECT_EQ(service_.calls().size(), 2u);
}

TEST_F(PolicyClientTest, OtherCodesAreNotRetried) {
  auto client = Client();
  auto ended = client->EndEpisode("ep-unknown");
  EXPECT_EQ(ended.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(std::string(ended.status().message()), HasSubstr("ep-unknown"));
  auto bad = client->Act(Request("ep-1", 1, {1.0f}));  // wrong state size
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(bad.status().message(), "state must have 2 values");
  EXPECT_EQ(service_.calls().size(), 2u);
}

TEST(PolicyClientDeadlineTest, DeadlineBoundsRetries) {
  // Nothing listens on port 1: every attempt is UNAVAILABLE; the deadline stops the long sleeps.
  PolicyClientOptions o;
  o.target = "127.0.0.1:1";
  o.timeout = absl::Milliseconds(300);
  o.retry = {.max_attempts = 10, .initial_backoff = absl::Seconds(1), .max_backoff = absl::Seconds(1)};
  auto client = PolicyClient::Create(o);
  ASSERT_TRUE(client.ok());
  const absl::Time t0 = absl::Now();
  auto info = (*client)->GetServerInfo();
  EXPECT_LT(absl::Now() - t0, absl::Milliseconds(900));
  EXPECT_TRUE(info.status().code() == absl::StatusCode::kUnavailable ||
              info.status().code() == absl::StatusCode::kDeadlineExceeded)
      << info.status();
}

TEST_F(PolicyClientTest, AnUnansweredActEndsAtItsDeadlineAndIsNotRetried) {
  service_.stall_acts = true;
  auto client = Client();
  auto late = client->Act(Request("ep-1", 1, {1, 2}), {.timeout = absl::Milliseconds(200)});
  EXPECT_EQ(late.status().code(), absl::StatusCode::kDeadlineExceeded) << late.status();
  EXPECT_EQ(service_.calls().size(), 1u);
}

TEST_F(PolicyClientTest, AnAttemptPastItsDeadlineIsNotSent) {
  auto client = Client();
  auto late = client->Act(Request("ep-1", 1, {1, 2}), {.timeout = absl::Nanoseconds(1)});
  EXPECT_EQ(late.status().code(), absl::StatusCode::kDeadlineExceeded) << late.status();
  EXPECT_THAT(late.status().message(), HasSubstr("longer timeout"));
  EXPECT_TRUE(service_.calls().empty());
}

TEST_F(PolicyClientTest, BatchActItemsSucceedOrFailOnTheirOwn) {
  auto client = Client();
  v1::BatchActRequest batch;
  *batch.add_requests() = Request("ep-a", 3, {1, 2});
  *batch.add_requests() = Request("ep-b", 3, {1});
  *batch.add_requests() = Request("ep-c", 5, {0, 0});
  auto items = client->BatchAct(batch);
  ASSERT_TRUE(items.ok()) << items.status();
  ASSERT_EQ(items->size(), 3u);
  ASSERT_TRUE((*items)[0].ok());
  EXPECT_EQ((*items)[0]->actions(0), 4.0f);
  EXPECT_EQ((*items)[1].status().code(), absl::StatusCode::kInvalidArgument);
  ASSERT_TRUE((*items)[2].ok());
  EXPECT_EQ((*items)[2]->episode_id(), "ep-c");
  EXPECT_EQ((*items)[2]->actions(5), 25.0f);
}

// More requests than the server takes in one call go as several calls, in order, under the one
// deadline; a bad item still fails alone, and the limit is read once per client.
TEST_F(PolicyClientTest, BatchActSplitsWhatOneCallCannotCarry) {
  service_.max_batch_act_items = 2;
  auto client = Client();
  v1::BatchActRequest batch;
  for (int i = 0; i < 5; ++i) *batch.add_requests() = Request(absl::StrCat("ep-", i), i, {0, 0});
  *batch.mutable_requests(3) = Request("ep-bad", 3, {0});  // the wrong state size
  for (int round = 0; round < 2; ++round) {
    auto items = client->BatchAct(batch);
    ASSERT_TRUE(items.ok()) << items.status();
    ASSERT_EQ(items->size(), 5u);
    for (int i : {0, 1, 2, 4}) {
      ASSERT_TRUE((*items)[i].ok()) << i << ": " << (*items)[i].status();
      EXPECT_EQ((*items)[i]->episode_id(), absl::StrCat("ep-", i));
      EXPECT_EQ((*items)[i]->actions(0), static_cast<float>(i));
    }
    EXPECT_EQ((*items)[3].status().code(), absl::StatusCode::kInvalidArgument);
  }
  EXPECT_THAT(service_.batch_sizes(), ElementsAre(2, 2, 1, 2, 2, 1));
  int infos = 0;
  for (const SeenCall& c : service_.calls()) infos += c.method == "GetServerInfo";
  EXPECT_EQ(infos, 1);
  // A single request needs no limit, so a fresh client sends it without asking for one.
  auto fresh = Client();
  v1::BatchActRequest one;
  *one.add_requests() = Request("ep-one", 7, {0, 0});
  ASSERT_TRUE(fresh->BatchAct(one).ok());
  infos = 0;
  for (const SeenCall& c : service_.calls()) infos += c.method == "GetServerInfo";
  EXPECT_EQ(infos, 1);
}

TEST_F(PolicyClientTest, StreamActAnswersInOrderAndSurvivesAnError) {
  auto client = Client();
  auto stream = client->OpenActStream("ep-s");
  ASSERT_TRUE(stream.ok()) << stream.status();
  auto a = (*stream)->Act(Request("", 1, {0, 0}));  // the stream fills in its episode
  auto b = (*stream)->Act(Request("", 1, {0}));
  auto c = (*stream)->Act(Request("", 2, {0, 0}));
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->episode_id(), "ep-s");
  EXPECT_EQ(a->actions(0), 1.0f);
  EXPECT_EQ(b.status().code(), absl::StatusCode::kInvalidArgument);
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->actions(0), 2.0f);
  EXPECT_TRUE((*stream)->Finish().ok());
  EXPECT_EQ(service_.calls()[0].metadata.find(kEpisodeIdMetadataKey)->second, "ep-s");
  EXPECT_EQ(client->OpenActStream("").status().code(), absl::StatusCode::kInvalidArgument);
}

TEST_F(PolicyClientTest, LoadRunsEveryRobotAndCountsErrors) {
  const PolicyClientOptions o = LoadClientOptions();
  LoadOptions load;
  load.robots = 3;
  load.duration = absl::Milliseconds(300);
  load.warmup_acts = 1;
  load.max_acts_per_robot = 20;
  load.image_width = 6;
  load.image_height = 4;
  auto report = RunLoad(o, load);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_GT(report->acts_ok, 3);
  EXPECT_LE(report->acts_ok, 60);  // bounded by max_acts_per_robot
  for (const auto& [code, n] : report->errors) ADD_FAILURE() << n << " call(s) failed with " << code;
  EXPECT_EQ(report->client.count, report->acts_ok);
  EXPECT_NEAR(report->engine.p50, 0.001, 1e-9);
  EXPECT_GT(report->client.p50, 0.0);
  EXPECT_NEAR(report->overhead.p50 + 0.001, report->client.p50, 2e-3);
  EXPECT_DOUBLE_EQ(report->mean_batch_size, 3.0);
  EXPECT_EQ(report->max_batch_size, 3);
  int episodes = 0;
  for (const SeenCall& c : service_.calls()) episodes += c.method == "StartEpisode";
  EXPECT_EQ(episodes, 3);
  const nlohmann::json j = LoadReportToJson(*report);
  EXPECT_EQ(j["robots"], 3);
  EXPECT_EQ(j["acts_ok"], report->acts_ok);
  EXPECT_TRUE(j["overhead"].contains("p99_s"));

  // Without images the fake answers INVALID_ARGUMENT to every Act: counted by code, no Act ok.
  load.cameras = 0;
  report = RunLoad(o, load);
  ASSERT_TRUE(report.ok()) << report.status();
  EXPECT_EQ(report->acts_ok, 0);
  EXPECT_GT(report->errors["INVALID_ARGUMENT"], 0);
}

TEST_F(PolicyClientTest, LockstepLoadStepsEveryRobotWithOneBatchActOrItsParts) {
  const PolicyClientOptions o = LoadClientOptions();
  LoadOptions load;
  load.robots = 4;
  load.lockstep = true;
  load.duration = absl::Milliseconds(300);
  load.warmup_acts = 1;
  load.max_acts_per_robot = 10;  // steps
  load.image_width = 6;
  load.image_height = 4;
  auto report = RunLoad(o, load);
  ASSERT_TRUE(report.ok()) << report.status();
  for (const auto& [code, n] : report->errors) ADD_FAILURE() << n << " call(s) failed with " << code;
  EXPECT_TRUE(report->lockstep);
  EXPECT_GT(report->steps_ok, 0);
  EXPECT_LE(report->steps_ok, 10);
  EXPECT_EQ(report->acts_ok, 4 * report->steps_ok);
  EXPECT_EQ(report->step.count, report->steps_ok);
  EXPECT_EQ(report->client.count, report->acts_ok);
  EXPECT_DOUBLE_EQ(report->client.p50, report->step.p50);  // an item's latency is its step's
  EXPECT_NEAR(report->engine.p50, 0.001, 1e-9);
  int starts = 0, batch_acts = 0, acts = 0, ends = 0;
  for (const SeenCall& c : service_.calls()) {
    starts += c.method == "StartEpisode";
    batch_acts += c.method == "BatchAct";
    acts += c.method == "Act";
    ends += c.method == "EndEpisode";
  }
  EXPECT_EQ(starts, 4);
  EXPECT_EQ(batch_acts, report->steps_ok + 1);  // one warm-up step
  EXPECT_EQ(acts, 0);
  EXPECT_EQ(ends, 4);
  const nlohmann::json j = LoadReportToJson(*report);
  EXPECT_EQ(j["lockstep"], true);
  EXPECT_EQ(j["steps_ok"], report->steps_ok);
  EXPECT_NE(FormatLoadReport(*report).find("lock-step"), std::string::npos);

  EXPECT_EQ(report->batch_act_calls_per_step, 1);

  // More robots than one BatchAct may carry: each step goes as two calls (3 + 1 items), every
  // robot still stepped once per step.
  service_.max_batch_act_items = 3;
  const size_t seen = service_.calls().size();
  const size_t sizes_seen = service_.batch_sizes().size();
  auto parts = RunLoad(o, load);
  ASSERT_TRUE(parts.ok()) << parts.status();
  for (const auto& [code, n] : parts->errors) ADD_FAILURE() << n << " call(s) failed with " << code;
  EXPECT_EQ(parts->batch_act_calls_per_step, 2);
  EXPECT_GT(parts->steps_ok, 0);
  EXPECT_EQ(parts->acts_ok, 4 * parts->steps_ok);
  const std::vector<int> sizes = service_.batch_sizes();
  ASSERT_EQ(sizes.size() - sizes_seen, static_cast<size_t>(2 * (parts->steps_ok + 1)));  // and the warm-up step
  for (size_t i = sizes_seen; i < sizes.size(); i += 2) {
    EXPECT_EQ(sizes[i], 3) << i;
    EXPECT_EQ(sizes[i + 1], 1) << i;
  }
  int starts_after = 0;
  const std::vector<SeenCall> calls = service_.calls();
  for (size_t i = seen; i < calls.size(); ++i) starts_after += calls[i].method == "StartEpisode";
  EXPECT_EQ(starts_after, 4);
  EXPECT_EQ(LoadReportToJson(*parts)["batch_act_calls_per_step"], 2);
  EXPECT_NE(FormatLoadReport(*parts).find("2 BatchAct calls per step: the server takes at most 3 per call"),
            std::string::npos);
}

TEST(LoadStatsTest, NearestRankPercentiles) {
  std::vector<double> v;
  for (int i = 100; i >= 1; --i) v.push_back(i);  // 1..100, unsorted
  const LatencySummary s = Summarize(v);
  EXPECT_EQ(s.count, 100);
  EXPECT_EQ(s.p50, 50);
  EXPECT_EQ(s.p90, 90);
  EXPECT_EQ(s.p99, 99);
  EXPECT_EQ(s.min, 1);
  EXPECT_EQ(s.max, 100);
  EXPECT_DOUBLE_EQ(s.mean, 50.5);
  const LatencySummary one = Summarize({7.0});
  EXPECT_EQ(one.p50, 7.0);
  EXPECT_EQ(one.p99, 7.0);
  EXPECT_EQ(Summarize({}).count, 0);
}

TEST(RetryBackoffTest, ExponentialCappedJittered) {
  const RetryPolicy p = {.max_attempts = 5,
                         .initial_backoff = absl::Milliseconds(100),
                         .max_backoff = absl::Milliseconds(500),
                         .backoff_multiplier = 2.0,
                         .jitter = 0.2};
  EXPECT_EQ(RetryBackoff(p, 1, 0.5), absl::Milliseconds(100));
  EXPECT_EQ(RetryBackoff(p, 2, 0.5), absl::Milliseconds(200));
  EXPECT_EQ(RetryBackoff(p, 3, 0.5), absl::Milliseconds(400));
  EXPECT_EQ(RetryBackoff(p, 4, 0.5), absl::Milliseconds(500));
  EXPECT_EQ(RetryBackoff(p, 1, 0.0), absl::Milliseconds(80));
  EXPECT_EQ(RetryBackoff(p, 1, 1.0), absl::Milliseconds(120));
}

TEST(PolicyClientOptionsTest, BadOptionsAreRejected) {
  PolicyClientOptions o;
  o.retry.max_attempts = 0;
  EXPECT_EQ(PolicyClient::Create(o).status().code(), absl::StatusCode::kInvalidArgument);
  o = {};
  o.timeout = absl::ZeroDuration();
  EXPECT_EQ(PolicyClient::Create(o).status().code(), absl::StatusCode::kInvalidArgument);
  o = {};
  o.tls_root_ca_file = "/x.pem";  // without use_tls
  EXPECT_EQ(PolicyClient::Create(o).status().code(), absl::StatusCode::kInvalidArgument);
  o.use_tls = true;
  o.tls_root_ca_file = "/nonexistent/ca.pem";
  EXPECT_EQ(PolicyClient::Create(o).status().code(), absl::StatusCode::kNotFound);
  o = {};
  o.bearer_token = "a\nb";
  EXPECT_EQ(PolicyClient::Create(o).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(NewEpisodeId(), NewEpisodeId());
  EXPECT_EQ(StatusCodeName(absl::StatusCode::kResourceExhausted), "RESOURCE_EXHAUSTED");
}

}  // namespace
}  // namespace blurr
