// blurr-server with several engines in one process: three CPU engines (--device cpu:0,cpu:1,cpu:2,
// pi0-tiny synthetic weights), real gRPC clients. StartEpisode placement (least loaded, lowest
// index on ties, replacements sticky), Acts / BatchAct / StreamAct routed to each episode's
// device, GetServerInfo's per-device view, the `device` metric label, and --device errors.
#include <map>
#include <set>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "tests/server/shared_server_fixture.h"

namespace blurr::testing {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

constexpr int kDevices = 3;
constexpr int kMaxQueue = 32;
const char* const kDeviceNames[kDevices] = {"cpu:0", "cpu:1", "cpu:2"};

class MultiDeviceTest : public SharedServerTest<MultiDeviceTest> {
 public:
  static std::vector<std::string> ServerArgs() {
    return {"--seed", "7", "--device", "cpu:0,cpu:1,cpu:2", "--warmup_acts", "1", "--max_queue",
            std::to_string(kMaxQueue)};
  }

 protected:
  // Every test ends the episodes it started, so the next one starts from empty pools.
  void TearDown() override {
    const std::set<std::string> ids = started_;
    for (const std::string& id : ids) End(id);
  }

  v1::GetServerInfoResponse Info() {
    v1::GetServerInfoResponse info;
    auto ctx = Context();
    EXPECT_TRUE(stub_->GetServerInfo(ctx.get(), {}, &info).ok());
    return info;
  }

  // Waits (bounded) until no device has work queued or running, so placement sees only the pools.
  void WaitIdle() {
    for (int i = 0; i < 400; ++i) {
      const v1::GetServerInfoResponse info = Info();
      bool idle = true;
      for (const v1::DeviceInfo& d : info.devices()) idle = idle && d.queue_depth() == 0 && d.running() == 0;
      if (idle) return;
      absl::SleepFor(absl::Milliseconds(5));
    }
    ADD_FAILURE() << "the devices never became idle";
  }

  // Starts an episode (3 steps) and returns the response.
  v1::StartEpisodeResponse Start(const std::string& id, const std::string& instruction = "stack the red cube",
                                 uint64_t seed = 1) {
    v1::StartEpisodeRequest req;
    req.set_episode_id(id);
    req.set_instruction(instruction);
    req.set_noise_seed(seed);
    req.set_has_noise_seed(true);
    req.mutable_options()->set_num_steps(3);
    v1::StartEpisodeResponse resp;
    auto ctx = Context();
    const grpc::Status s = stub_->StartEpisode(ctx.get(), req, &resp);
    EXPECT_TRUE(s.ok()) << s.error_message();
    started_.insert(id);
    return resp;
  }

  grpc::Status End(const std::string& id, int64_t* acts = nullptr) {
    v1::EndEpisodeRequest req;
    req.set_episode_id(id);
    v1::EndEpisodeResponse resp;
    auto ctx = Context();
    const grpc::Status s = stub_->EndEpisode(ctx.get(), req, &resp);
    if (acts != nullptr) *acts = resp.acts();
    started_.erase(id);
    return s;
  }

  grpc::Status Act(const std::string& id, uint32_t seed, v1::ActResponse* resp) {
    auto ctx = Context();
    return stub_->Act(ctx.get(), MakeActRequest(id, *shape_, seed), resp);
  }

  // The value of `series` (a per-device counter) on every device, from /metrics.
  std::map<std::string, double> PerDevice(const std::string& name, const std::string& other_labels = "") {
    const std::string metrics = HttpGet(server_->metrics_address(), "/metrics");
    std::map<std::string, double> out;
    for (const char* device : kDeviceNames) {
      out[device] =
          MetricValue(metrics, absl::StrCat(name, "{device=\"", device, "\"", other_labels, "}")).value_or(-1);
    }
    return out;
  }

  std::set<std::string> started_;
};

std::vector<float> Chunk(const v1::ActResponse& r) { return {r.actions().begin(), r.actions().end()}; }

TEST_F(MultiDeviceTest, GetServerInfoListsEveryDevice) {
  const v1::GetServerInfoResponse info = Info();
  EXPECT_EQ(info.device(), "cpu:0, cpu:1, cpu:2");
  ASSERT_EQ(info.devices_size(), kDevices);
  int64_t limits = 0;
  for (int d = 0; d < kDevices; ++d) {
    const v1::DeviceInfo& device = info.devices(d);
    EXPECT_EQ(device.name(), kDeviceNames[d]);
    EXPECT_EQ(device.backend(), "cpu");
    EXPECT_GT(device.episode_cache_limit_bytes(), 0);
    EXPECT_GT(device.memory_used_bytes(), 0) << "each engine holds its own weights and arena";
    EXPECT_GE(device.memory_peak_bytes(), device.memory_used_bytes());
    limits += device.episode_cache_limit_bytes();
  }
  EXPECT_EQ(info.episode_cache_limit_bytes(), limits);  // the pools together
  EXPECT_EQ(info.max_queue(), kMaxQueue);               // per device
  EXPECT_EQ(info.serving_status(), "SERVING");
}

TEST_F(MultiDeviceTest, StartEpisodeGoesToTheLeastLoadedDeviceAndStaysThere) {
  // Idle devices: equal work, so the fewest pool bytes wins, then the lowest index. Equal
  // instructions and options give equal footprints: round robin.
  std::vector<std::string> placed;
  for (int i = 0; i < 4; ++i) {
    WaitIdle();
    placed.push_back(Start(absl::StrCat("placed-", i)).device());
  }
  EXPECT_THAT(placed, ElementsAre("cpu:0", "cpu:1", "cpu:2", "cpu:0"));

  v1::GetServerInfoResponse info = Info();
  ASSERT_EQ(info.devices_size(), kDevices);
  EXPECT_EQ(info.devices(0).episodes_active(), 2);
  EXPECT_EQ(info.devices(1).episodes_active(), 1);
  EXPECT_EQ(info.devices(2).episodes_active(), 1);
  EXPECT_EQ(info.devices(0).episode_cache_bytes(), 2 * info.devices(1).episode_cache_bytes());
  EXPECT_EQ(info.episodes_active(), 4);
  EXPECT_EQ(info.episode_cache_bytes(), info.devices(0).episode_cache_bytes() +
                                            info.devices(1).episode_cache_bytes() +
                                            info.devices(2).episode_cache_bytes());

  // Replacing placed-0 keeps it on cpu:0, although cpu:1 is less loaded now.
  WaitIdle();
  const v1::StartEpisodeResponse replaced = Start("placed-0", "unstack the red cube", 2);
  EXPECT_TRUE(replaced.replaced());
  EXPECT_EQ(replaced.device(), "cpu:0");
  EXPECT_EQ(Info().devices(0).episodes_active(), 2);
  // A new ID goes to the least loaded again.
  WaitIdle();
  EXPECT_EQ(Start("placed-4").device(), "cpu:1");

  // Ending frees the device's pool; the next episode fills the gap.
  ASSERT_TRUE(End("placed-2").ok());
  info = Info();
  EXPECT_EQ(info.devices(2).episodes_active(), 0);
  EXPECT_EQ(info.devices(2).episode_cache_bytes(), 0);
  WaitIdle();
  EXPECT_EQ(Start("placed-5").device(), "cpu:2");
}

TEST_F(MultiDeviceTest, ActsRunOnTheirEpisodesDevice) {
  std::map<std::string, std::string> device_of;
  for (int i = 0; i < kDevices; ++i) {
    WaitIdle();
    const std::string id = absl::StrCat("route-", i);
    device_of[id] = Start(id).device();
  }
  ASSERT_EQ(device_of.size(), 3u);
  const std::string act_labels = R"(,model="pi0-tiny",preset="custom")";
  const std::map<std::string, double> before = PerDevice("blurr_act_duration_seconds_count", act_labels);
  // route-i gets i + 1 Acts: each device's count must grow by exactly its episode's Acts.
  for (int i = 0; i < kDevices; ++i) {
    for (int a = 0; a <= i; ++a) {
      v1::ActResponse resp;
      const grpc::Status s = Act(absl::StrCat("route-", i), 10 * i + a, &resp);
      ASSERT_TRUE(s.ok()) << s.error_message();
      EXPECT_EQ(resp.first_step_index(), a);
      EXPECT_EQ(resp.actions_size(), shape_->horizon * shape_->action_dim);
    }
  }
  const std::map<std::string, double> after = PerDevice("blurr_act_duration_seconds_count", act_labels);
  for (int i = 0; i < kDevices; ++i) {
    const std::string& device = device_of[absl::StrCat("route-", i)];
    EXPECT_EQ(after.at(device) - before.at(device), i + 1) << device;
  }
  // EndEpisode reaches the episode on its device: the Act count comes from there.
  int64_t acts = -1;
  ASSERT_TRUE(End("route-2", &acts).ok());
  EXPECT_EQ(acts, 3);
  v1::ActResponse resp;
  const grpc::Status gone = Act("route-2", 1, &resp);
  EXPECT_EQ(gone.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(gone.error_message(), HasSubstr("episode 'route-2' ended"));
  const grpc::Status unknown = Act("route-never", 1, &resp);
  EXPECT_EQ(unknown.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(unknown.error_message(), HasSubstr("unknown episode 'route-never'"));
  EXPECT_EQ(End("route-never").error_code(), grpc::StatusCode::NOT_FOUND);
}

TEST_F(MultiDeviceTest, BatchActRunsItemsOnTheirOwnDevices) {
  // The same seed and instruction on every device: one model source, so the same first chunk.
  std::vector<std::string> devices;
  for (int i = 0; i < kDevices; ++i) {
    WaitIdle();
    devices.push_back(Start(absl::StrCat("batch-", i), "put the eggplant in the basket", 42).device());
  }
  EXPECT_THAT(devices, ElementsAre("cpu:0", "cpu:1", "cpu:2"));
  const std::map<std::string, double> before = PerDevice("blurr_batch_size_count");
  v1::BatchActRequest batch;
  for (int i = 0; i < kDevices; ++i) *batch.add_requests() = MakeActRequest(absl::StrCat("batch-", i), *shape_, 5);
  *batch.add_requests() = MakeActRequest("batch-missing", *shape_, 5);
  *batch.add_requests() = MakeActRequest("batch-1", *shape_, 6);  // the same episode again: after its first
  v1::BatchActResponse resp;
  auto ctx = Context();
  ASSERT_TRUE(stub_->BatchAct(ctx.get(), batch, &resp).ok());
  ASSERT_EQ(resp.items_size(), kDevices + 2);
  for (int i = 0; i < kDevices; ++i) {
    ASSERT_EQ(resp.items(i).code(), 0) << resp.items(i).message();
    EXPECT_EQ(resp.items(i).response().episode_id(), absl::StrCat("batch-", i));
    EXPECT_EQ(resp.items(i).response().first_step_index(), 0);
    EXPECT_EQ(Chunk(resp.items(i).response()), Chunk(resp.items(0).response())) << "device " << devices[i];
  }
  EXPECT_EQ(resp.items(kDevices).code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(resp.items(kDevices).message(), HasSubstr("unknown episode 'batch-missing'"));
  EXPECT_EQ(resp.items(kDevices + 1).code(), 0) << resp.items(kDevices + 1).message();
  EXPECT_EQ(resp.items(kDevices + 1).response().first_step_index(), 1);
  const std::map<std::string, double> after = PerDevice("blurr_batch_size_count");
  EXPECT_EQ(after.at("cpu:0") - before.at("cpu:0"), 1);
  EXPECT_EQ(after.at("cpu:1") - before.at("cpu:1"), 2);
  EXPECT_EQ(after.at("cpu:2") - before.at("cpu:2"), 1);
}

TEST_F(MultiDeviceTest, StreamActMessagesFollowTheirEpisodes) {
  WaitIdle();
  const std::string a = Start("stream-a").device();
  WaitIdle();
  const std::string b = Start("stream-b").device();
  ASSERT_NE(a, b);
  const std::map<std::string, double> before = PerDevice("blurr_batch_size_count");
  auto ctx = Context();
  auto stream = stub_->StreamAct(ctx.get());
  const std::vector<std::string> order = {"stream-a", "stream-b", "stream-b", "stream-a"};
  for (size_t i = 0; i < order.size(); ++i) {
    ASSERT_TRUE(stream->Write(MakeActRequest(order[i], *shape_, static_cast<uint32_t>(i))));
  }
  stream->WritesDone();
  std::vector<int64_t> steps;
  v1::StreamActResponse r;
  while (stream->Read(&r)) {
    EXPECT_EQ(r.code(), 0) << r.message();
    steps.push_back(r.response().first_step_index());
  }
  EXPECT_TRUE(stream->Finish().ok());
  EXPECT_THAT(steps, ElementsAre(0, 0, 1, 1));
  const std::map<std::string, double> after = PerDevice("blurr_batch_size_count");
  EXPECT_EQ(after.at(a) - before.at(a), 2);
  EXPECT_EQ(after.at(b) - before.at(b), 2);
}

TEST_F(MultiDeviceTest, MetricsCarryTheDeviceLabel) {
  for (int i = 0; i < 2; ++i) {
    WaitIdle();
    Start(absl::StrCat("metrics-", i));
  }
  v1::ActResponse resp;
  ASSERT_TRUE(Act("metrics-1", 1, &resp).ok());
  const std::map<std::string, double> episodes = PerDevice("blurr_episodes_active");
  EXPECT_EQ(episodes.at("cpu:0"), 1);
  EXPECT_EQ(episodes.at("cpu:1"), 1);
  EXPECT_EQ(episodes.at("cpu:2"), 0);
  const std::map<std::string, double> bytes = PerDevice("blurr_episode_cache_bytes");
  EXPECT_GT(bytes.at("cpu:0"), 0);
  EXPECT_EQ(bytes.at("cpu:0"), bytes.at("cpu:1"));
  EXPECT_EQ(bytes.at("cpu:2"), 0);
  for (const char* series : {"blurr_gpu_memory_used_bytes", "blurr_gpu_memory_peak_bytes"}) {
    for (const auto& [device, value] : PerDevice(series)) EXPECT_GT(value, 0) << series << " " << device;
  }
  for (const auto& [device, value] : PerDevice("blurr_queue_depth")) EXPECT_GE(value, 0) << device;
  EXPECT_GT(PerDevice("blurr_model_flops_total").at("cpu:1"), 0);
  EXPECT_GT(PerDevice("blurr_act_gflops").at("cpu:1"), 0);
  // No unlabelled twin of a per-device series (a sum over devices would count it twice).
  const std::string metrics = HttpGet(server_->metrics_address(), "/metrics");
  for (const char* name : {"blurr_queue_depth", "blurr_episodes_active", "blurr_episode_cache_bytes",
                           "blurr_gpu_memory_used_bytes", "blurr_batch_size_count"}) {
    EXPECT_FALSE(MetricValue(metrics, name).has_value()) << name;
  }
}

// ---- --device errors ----------------------------------------------------------------------------------

TEST(MultiDeviceFlagsTest, BadDeviceListsExitWithCodeTwoNamingTheElement) {
  struct Case {
    std::string devices;
    std::string message;
  };
  const std::vector<Case> cases = {
      {"cpu:0,cpu:0", "'cpu:0' (element 2) is already listed as element 1"},
      {"cpu:0,cpu", "'cpu' (element 2, that is cpu:0) is already listed as element 1"},
      {"cuda:1,cuda:0,cuda:1", "'cuda:1' (element 3) is already listed as element 1"},
      {"cpu:0,gpu:1", "'gpu:1' (element 2) is not a device"},
      {"cpu:0,cpu:x", "'cpu:x' (element 2) is not a device"},
      {"cpu:0,,cpu:1", "element 2 of 'cpu:0,,cpu:1' is empty"},
      {"cpu:0,cuda:0", "'cuda:0' (element 2) is not of the kind of 'cpu:0'"},
      {"cuda:all,cuda:1", "'cuda:all' (element 1) means every CUDA device"},
      {"", "no device given"},
  };
  for (const Case& c : cases) {
    std::string err;
    EXPECT_EQ(ServerProcess::RunToExit({"--synthetic", "pi0-tiny", "--device", c.devices, "--listen", "127.0.0.1:0",
                                        "--metrics_listen", ""},
                                       &err),
              2)
        << c.devices;
    EXPECT_THAT(err, HasSubstr("--device: " + c.message)) << c.devices;
  }
}

}  // namespace
}  // namespace blurr::testing
