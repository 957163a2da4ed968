// A gtest fixture whose whole suite shares one blurr-server process: started once with
// `Derived::ServerArgs()` (StartServing), killed after the suite's last test. Each test gets a
// fresh stub on the suite's channel.
#pragma once

#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "tests/server/server_test_util.h"

namespace blurr::testing {

// Starts the episode `start` asks for on its own stub of `channel`, then runs `acts` Acts on it
// (observation i drawn from seed0 + i), appending each chunk to *chunks in order; a failed call is
// a test failure. What a thread of a concurrency test does.
inline void RunEpisodeActs(const std::shared_ptr<grpc::Channel>& channel, const ModelShape& shape,
                           const v1::StartEpisodeRequest& start, int acts, uint32_t seed0,
                           std::vector<std::vector<float>>* chunks) {
  auto stub = PolicyStub(channel);
  v1::StartEpisodeResponse started;
  auto ctx = Context();
  const grpc::Status s = stub->StartEpisode(ctx.get(), start, &started);
  ASSERT_TRUE(s.ok()) << s.error_message();
  for (int i = 0; i < acts; ++i) {
    v1::ActResponse resp;
    auto actx = Context();
    const grpc::Status a = stub->Act(actx.get(), MakeActRequest(started.episode_id(), shape, seed0 + i), &resp);
    ASSERT_TRUE(a.ok()) << a.error_message();
    ASSERT_EQ(resp.first_step_index(), i);
    chunks->emplace_back(resp.actions().begin(), resp.actions().end());
  }
}

template <typename Derived>
class SharedServerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    std::string error;
    std::optional<ServingServer> s = StartServing(Derived::ServerArgs(), &error);
    ASSERT_TRUE(s.has_value()) << error;
    server_ = s->process.release();
    channel_ = new std::shared_ptr<grpc::Channel>(std::move(s->channel));
    shape_ = new ModelShape(std::move(s->shape));
  }
  static void TearDownTestSuite() {
    delete shape_;
    delete channel_;
    delete server_;  // kills it
    shape_ = nullptr;
    channel_ = nullptr;
    server_ = nullptr;
  }

  void SetUp() override {
    ASSERT_NE(server_, nullptr);
    ASSERT_NE(shape_, nullptr);
    stub_ = PolicyStub(*channel_);
  }

  static inline ServerProcess* server_ = nullptr;
  static inline std::shared_ptr<grpc::Channel>* channel_ = nullptr;
  static inline ModelShape* shape_ = nullptr;
  std::unique_ptr<v1::PolicyService::Stub> stub_;
};

}  // namespace blurr::testing
