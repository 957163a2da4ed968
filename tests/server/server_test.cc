// blurr-server end to end: one real server process (pi0-tiny, synthetic weights) shared by these
// tests, real gRPC clients. Episodes, isolation under concurrency, StreamAct / BatchAct, every kind
// of bad input (each followed by a check that the server still serves), metrics, health and
// reflection.
#include <atomic>
#include <cmath>
#include <map>
#include <set>
#include <thread>

#include <gmock/gmock.h>
#include <google/protobuf/descriptor.pb.h>
#include <gtest/gtest.h>

#include "absl/strings/match.h"
#include "absl/synchronization/notification.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "grpc/reflection/v1alpha/reflection.grpc.pb.h"
#include "tests/server/shared_server_fixture.h"

namespace blurr::testing {
namespace {

using ::testing::HasSubstr;
using ::testing::Not;

constexpr int kMaxReceiveBytes = 1 << 20;

class ServerTest : public SharedServerTest<ServerTest> {
 public:
  static std::vector<std::string> ServerArgs() {
    return {"--seed", "7", "--max_receive_bytes", std::to_string(kMaxReceiveBytes), "--warmup_acts", "1",
            "--max_queue", "256"};
  }

 protected:

  // Starts an episode (3 steps: fast) and returns its ID.
  std::string Start(const std::string& id, const std::string& instruction = "put the spoon on the towel",
                    uint64_t seed = 1, int steps = 3) {
    v1::StartEpisodeRequest req;
    req.set_episode_id(id);
    req.set_instruction(instruction);
    req.set_noise_seed(seed);
    req.set_has_noise_seed(true);
    req.mutable_options()->set_num_steps(steps);
    v1::StartEpisodeResponse resp;
    auto ctx = Context();
    const grpc::Status s = stub_->StartEpisode(ctx.get(), req, &resp);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return resp.episode_id();
  }

  grpc::Status Act(const v1::ActRequest& req, v1::ActResponse* resp) {
    auto ctx = Context();
    return stub_->Act(ctx.get(), req, resp);
  }

  grpc::Status StartWith(const v1::StartEpisodeRequest& req, v1::StartEpisodeResponse* resp = nullptr) {
    v1::StartEpisodeResponse ignored;
    auto ctx = Context();
    return stub_->StartEpisode(ctx.get(), req, resp != nullptr ? resp : &ignored);
  }

  // The server still serves: a fresh episode gets a full chunk.
  void ExpectStillServing() {
    const std::string id = Start("");
    v1::ActResponse resp;
    const grpc::Status s = Act(MakeActRequest(id, *shape_, 99), &resp);
    ASSERT_TRUE(s.ok()) << s.error_message();
    EXPECT_EQ(resp.actions_size(), shape_->horizon * shape_->action_dim);
  }

  void ExpectInvalidAct(const v1::ActRequest& req, const std::string& needle) {
    v1::ActResponse resp;
    const grpc::Status s = Act(req, &resp);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
    EXPECT_THAT(s.error_message(), HasSubstr(needle));
    ExpectStillServing();
  }

};

bool AllFinite(const google::protobuf::RepeatedField<float>& v) {
  for (float x : v) {
    if (!std::isfinite(x)) return false;
  }
  return true;
}

std::vector<float> Chunk(const v1::ActResponse& r) { return {r.actions().begin(), r.actions().end()}; }

// ---- the happy paths -------------------------------------------------------------------------------

TEST_F(ServerTest, GetServerInfoDescribesModelDeviceAndLimits) {
  v1::GetServerInfoResponse info;
  auto ctx = Context();
  ASSERT_TRUE(stub_->GetServerInfo(ctx.get(), {}, &info).ok());
  EXPECT_FALSE(info.version().empty());
  EXPECT_EQ(info.model().name(), "pi0-tiny");
  EXPECT_EQ(info.model().family(), "pi0");
  EXPECT_THAT(info.model().identity(), HasSubstr("seed 7"));
  EXPECT_EQ(info.device(), "cpu");
  // One device: its pool has the whole budget and the whole queue.
  ASSERT_EQ(info.devices_size(), 1);
  EXPECT_EQ(info.devices(0).name(), "cpu:0");
  EXPECT_EQ(info.devices(0).backend(), "cpu");
  EXPECT_EQ(info.devices(0).episode_cache_limit_bytes(), info.episode_cache_limit_bytes());
  EXPECT_EQ(info.devices(0).episodes_active(), info.episodes_active());
  EXPECT_GT(info.devices(0).memory_used_bytes(), 0);
  EXPECT_GE(info.devices(0).memory_peak_bytes(), info.devices(0).memory_used_bytes());
  EXPECT_EQ(info.cameras_size(), 2);
  EXPECT_GT(info.image_width(), 0);
  EXPECT_EQ(info.image_width(), info.image_height());
  EXPECT_GT(info.state_dim(), 0);
  EXPECT_GT(info.action_dim(), 0);
  EXPECT_GT(info.horizon(), 1);
  EXPECT_GE(info.model_action_dim(), info.action_dim());
  EXPECT_EQ(info.max_receive_bytes(), kMaxReceiveBytes);
  EXPECT_EQ(info.max_queue(), 256);
  EXPECT_EQ(info.max_batch_act_items(), 256);
  EXPECT_EQ(info.max_batch(), 1);  // --max_batch's default on a CPU engine (16 on CUDA devices)
  EXPECT_GT(info.max_episodes(), 0);
  EXPECT_GT(info.episode_cache_limit_bytes(), 0);
  EXPECT_EQ(info.episode_ttl_s(), 600.0);
  EXPECT_EQ(info.serving_status(), "SERVING");
  // The CPU reference resolves the default preset to what it executes.
  EXPECT_EQ(info.default_options().preset(), "pi0");
  EXPECT_EQ(info.default_options().precision(), v1::PRECISION_FP32);
  EXPECT_EQ(info.default_options().num_steps(), 10);
  EXPECT_EQ(info.default_options().cuda_graphs(), v1::TOGGLE_OFF);
}

TEST_F(ServerTest, FullEpisodeStartActsEnd) {
  v1::StartEpisodeRequest start;
  start.set_instruction("pick up the red block");
  start.mutable_options()->set_num_steps(4);
  v1::StartEpisodeResponse started;
  ASSERT_TRUE(StartWith(start, &started).ok());
  EXPECT_THAT(started.episode_id(), ::testing::StartsWith("ep-"));  // generated
  EXPECT_EQ(started.image_width(), shape_->image_size);
  EXPECT_EQ(started.resize_method(), "resize_with_pad_bilinear_centered");
  EXPECT_EQ(started.cameras_size(), 2);
  EXPECT_EQ(started.state_dim(), shape_->state_dim);
  EXPECT_EQ(started.horizon(), shape_->horizon);
  EXPECT_EQ(started.action_dim(), shape_->action_dim);
  EXPECT_EQ(started.resolved_options().num_steps(), 4);
  EXPECT_EQ(started.resolved_options().precision(), v1::PRECISION_FP32);
  EXPECT_EQ(started.model().name(), "pi0-tiny");
  EXPECT_GT(started.instruction_tokens(), 2);
  EXPECT_FALSE(started.instruction_truncated());
  EXPECT_FALSE(started.replaced());
  EXPECT_EQ(started.device(), "cpu:0");

  for (int i = 0; i < 3; ++i) {
    v1::ActRequest req = MakeActRequest(started.episode_id(), *shape_, 10 + i);
    req.set_capture_timestamp_ns(1234567890123 + i);
    v1::ActResponse resp;
    const grpc::Status s = Act(req, &resp);
    ASSERT_TRUE(s.ok()) << s.error_message();
    EXPECT_EQ(resp.episode_id(), started.episode_id());
    EXPECT_EQ(resp.first_step_index(), i);
    EXPECT_EQ(resp.capture_timestamp_ns(), 1234567890123 + i);
    EXPECT_EQ(resp.horizon(), shape_->horizon);
    EXPECT_EQ(resp.action_dim(), shape_->action_dim);
    ASSERT_EQ(resp.actions_size(), shape_->horizon * shape_->action_dim);
    EXPECT_TRUE(AllFinite(resp.actions()));
    const v1::ActTiming& t = resp.timing();
    EXPECT_GT(t.total_s(), 0);
    EXPECT_GT(t.engine_s(), 0);
    EXPECT_GE(t.total_s(), t.engine_s());
    EXPECT_GE(t.queue_s(), 0);
    EXPECT_GT(t.denoise_s(), 0);
    EXPECT_GT(t.gflop(), 0);
    EXPECT_EQ(t.batch_size(), 1);
  }
  v1::EndEpisodeRequest end;
  end.set_episode_id(started.episode_id());
  v1::EndEpisodeResponse ended;
  auto ctx = Context();
  ASSERT_TRUE(stub_->EndEpisode(ctx.get(), end, &ended).ok());
  EXPECT_EQ(ended.acts(), 3);
}

TEST_F(ServerTest, StartingAnExistingIdWithANewInstructionReplacesIt) {
  const v1::ActRequest act = MakeActRequest("robot-1", *shape_, 5);
  Start("robot-1", "open the drawer", 5);
  v1::ActResponse a0, a1, b0, c0;
  ASSERT_TRUE(Act(act, &a0).ok());
  ASSERT_TRUE(Act(act, &a1).ok());
  EXPECT_EQ(a1.first_step_index(), 1);

  v1::StartEpisodeRequest again;
  again.set_episode_id("robot-1");
  again.set_instruction("close the drawer");
  again.set_noise_seed(5);
  again.set_has_noise_seed(true);
  again.mutable_options()->set_num_steps(3);
  v1::StartEpisodeResponse replaced;
  ASSERT_TRUE(StartWith(again, &replaced).ok());
  EXPECT_TRUE(replaced.replaced());
  ASSERT_TRUE(Act(act, &b0).ok());
  EXPECT_EQ(b0.first_step_index(), 0);     // a fresh episode
  EXPECT_NE(Chunk(b0), Chunk(a0));          // the new instruction is in effect

  Start("robot-1", "open the drawer", 5);  // back to the first: the very same chunk again
  ASSERT_TRUE(Act(act, &c0).ok());
  EXPECT_EQ(Chunk(c0), Chunk(a0));
}

// Isolation: episodes driven concurrently give exactly what each gives alone, never each other's.
TEST_F(ServerTest, ConcurrentEpisodesGiveTheirSoloChunks) {
  constexpr int kEpisodes = 6;
  constexpr int kActs = 4;
  auto instruction = [](int e) { return absl::StrCat("task number ", e, ": move the block to the left"); };
  auto run = [&](const std::string& prefix, int e, std::vector<std::vector<float>>* out) {
    v1::StartEpisodeRequest start;
    start.set_episode_id(absl::StrCat(prefix, e));
    start.set_instruction(instruction(e));
    start.set_noise_seed(100 + e);
    start.set_has_noise_seed(true);
    start.mutable_options()->set_num_steps(3);
    RunEpisodeActs(*channel_, *shape_, start, kActs, 1000 * e, out);
  };
  std::vector<std::vector<std::vector<float>>> solo(kEpisodes), concurrent(kEpisodes);
  for (int e = 0; e < kEpisodes; ++e) run("solo-", e, &solo[e]);
  std::vector<std::thread> threads;
  for (int e = 0; e < kEpisodes; ++e) threads.emplace_back([&, e] { run("conc-", e, &concurrent[e]); });
  for (auto& t : threads) t.join();
  for (int e = 0; e < kEpisodes; ++e) {
    ASSERT_EQ(concurrent[e].size(), static_cast<size_t>(kActs));
    for (int i = 0; i < kActs; ++i) EXPECT_EQ(concurrent[e][i], solo[e][i]) << "episode " << e << " act " << i;
  }
  for (int e = 1; e < kEpisodes; ++e) EXPECT_NE(solo[e][0], solo[0][0]) << "episodes must differ to prove isolation";

  // The same, as one BatchAct with an item per episode (their next Act: index kActs).
  std::vector<std::vector<float>> solo_next;
  for (int e = 0; e < kEpisodes; ++e) {
    v1::ActResponse resp;
    ASSERT_TRUE(Act(MakeActRequest(absl::StrCat("solo-", e), *shape_, 1000 * e + kActs), &resp).ok());
    solo_next.push_back(Chunk(resp));
  }
  v1::BatchActRequest batch;
  for (int e = 0; e < kEpisodes; ++e) {
    *batch.add_requests() = MakeActRequest(absl::StrCat("conc-", e), *shape_, 1000 * e + kActs);
  }
  v1::BatchActResponse batched;
  auto ctx = Context();
  ASSERT_TRUE(stub_->BatchAct(ctx.get(), batch, &batched).ok());
  ASSERT_EQ(batched.items_size(), kEpisodes);
  for (int e = 0; e < kEpisodes; ++e) {
    EXPECT_EQ(batched.items(e).code(), 0) << batched.items(e).message();
    EXPECT_EQ(batched.items(e).response().episode_id(), absl::StrCat("conc-", e));
    EXPECT_EQ(batched.items(e).response().first_step_index(), kActs);
    EXPECT_EQ(Chunk(batched.items(e).response()), solo_next[e]) << "episode " << e;
  }
}

TEST_F(ServerTest, BatchActReportsEachItemOnItsOwn) {
  const std::string id = Start("batch-ok");
  v1::BatchActRequest batch;
  *batch.add_requests() = MakeActRequest(id, *shape_, 1);
  *batch.add_requests() = MakeActRequest("no-such-episode", *shape_, 2);
  v1::ActRequest bad_state = MakeActRequest(id, *shape_, 3);
  bad_state.mutable_observation()->mutable_state()->RemoveLast();
  *batch.add_requests() = bad_state;
  *batch.add_requests() = MakeActRequest(id, *shape_, 4);
  v1::BatchActResponse resp;
  auto ctx = Context();
  ASSERT_TRUE(stub_->BatchAct(ctx.get(), batch, &resp).ok());
  ASSERT_EQ(resp.items_size(), 4);
  EXPECT_EQ(resp.items(0).code(), grpc::StatusCode::OK);
  EXPECT_EQ(resp.items(0).response().first_step_index(), 0);
  EXPECT_EQ(resp.items(1).code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(resp.items(1).message(), HasSubstr("unknown episode 'no-such-episode'"));
  EXPECT_FALSE(resp.items(1).has_response());
  EXPECT_EQ(resp.items(2).code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(resp.items(2).message(), HasSubstr("observation.state"));
  EXPECT_EQ(resp.items(3).code(), grpc::StatusCode::OK);
  EXPECT_EQ(resp.items(3).response().first_step_index(), 1);  // items of one episode run in order
  EXPECT_EQ(resp.items(3).response().actions_size(), shape_->horizon * shape_->action_dim);
}

TEST_F(ServerTest, StreamActAnswersEveryMessageInOrderAndStaysOpen) {
  const std::string id = Start("stream-robot");
  auto ctx = Context();
  auto stream = stub_->StreamAct(ctx.get());
  std::vector<v1::ActRequest> requests;
  for (int i = 0; i < 8; ++i) requests.push_back(MakeActRequest(id, *shape_, 50 + i));
  requests[2].set_episode_id("stream-nobody");
  requests[5].mutable_observation()->set_state(0, NAN);
  for (size_t i = 0; i < requests.size(); ++i) {
    requests[i].set_capture_timestamp_ns(static_cast<int64_t>(i) + 1);
    ASSERT_TRUE(stream->Write(requests[i]));
  }
  ASSERT_TRUE(stream->WritesDone());
  std::vector<v1::StreamActResponse> responses;
  v1::StreamActResponse r;
  while (responses.size() < 20 && stream->Read(&r)) responses.push_back(r);
  const grpc::Status s = stream->Finish();
  ASSERT_TRUE(s.ok()) << s.error_message();
  ASSERT_EQ(responses.size(), requests.size());
  int64_t next_step = 0;
  for (size_t i = 0; i < responses.size(); ++i) {
    if (i == 2) {
      EXPECT_EQ(responses[i].code(), grpc::StatusCode::NOT_FOUND);
      EXPECT_THAT(responses[i].message(), HasSubstr("unknown episode"));
    } else if (i == 5) {
      EXPECT_EQ(responses[i].code(), grpc::StatusCode::INVALID_ARGUMENT);
      EXPECT_THAT(responses[i].message(), HasSubstr("observation.state[0] is nan"));
    } else {
      ASSERT_EQ(responses[i].code(), 0) << responses[i].message();
      EXPECT_EQ(responses[i].response().capture_timestamp_ns(), static_cast<int64_t>(i) + 1);  // in order
      EXPECT_EQ(responses[i].response().first_step_index(), next_step++);
      EXPECT_EQ(responses[i].response().actions_size(), shape_->horizon * shape_->action_dim);
    }
  }
}

TEST_F(ServerTest, StreamActInterleavesWithReads) {
  // A robot loop: write one observation, read its chunk, repeat, on one long-lived stream.
  const std::string id = Start("stream-loop");
  auto ctx = Context();
  auto stream = stub_->StreamAct(ctx.get());
  for (int i = 0; i < 5; ++i) {
    ASSERT_TRUE(stream->Write(MakeActRequest(id, *shape_, 70 + i)));
    v1::StreamActResponse r;
    ASSERT_TRUE(stream->Read(&r));
    ASSERT_EQ(r.code(), 0) << r.message();
    EXPECT_EQ(r.response().first_step_index(), i);
  }
  stream->WritesDone();
  EXPECT_TRUE(stream->Finish().ok());
}

TEST_F(ServerTest, StreamActRunsEachStreamsMessagesInOrderUnderConcurrency) {
  // Regression: the reactor started the next read before queueing the current message's Act, so
  // with messages already buffered the next message's OnReadDone (on another gRPC thread) could
  // queue its Act first, and the episode's steps ran out of order. Several streams at once, every
  // message written up front, keep the reads racing; each episode's step indices must still
  // follow its stream's message order.
  constexpr int kStreams = 4;
  constexpr int kMessages = 40;
  std::vector<std::string> ids;
  for (int s = 0; s < kStreams; ++s) ids.push_back(Start(absl::StrCat("stream-order-", s)));
  std::vector<std::vector<int64_t>> steps(kStreams);
  std::vector<grpc::Status> finished(kStreams);
  std::vector<std::thread> threads;
  for (int s = 0; s < kStreams; ++s) {
    threads.emplace_back([&, s] {
      auto stub = PolicyStub(*channel_);
      auto ctx = Context();
      auto stream = stub->StreamAct(ctx.get());
      std::thread writer([&] {
        for (int i = 0; i < kMessages; ++i) {
          if (!stream->Write(MakeActRequest(ids[s], *shape_, 200 + 100 * s + i))) break;
        }
        stream->WritesDone();
      });
      v1::StreamActResponse r;
      while (static_cast<int>(steps[s].size()) < kMessages && stream->Read(&r)) {
        steps[s].push_back(r.code() == 0 ? r.response().first_step_index() : -1);
      }
      writer.join();
      finished[s] = stream->Finish();
    });
  }
  for (std::thread& t : threads) t.join();
  std::vector<int64_t> in_order(kMessages);
  for (int i = 0; i < kMessages; ++i) in_order[i] = i;
  for (int s = 0; s < kStreams; ++s) {
    EXPECT_TRUE(finished[s].ok()) << "stream " << s << ": " << finished[s].error_message();
    EXPECT_EQ(steps[s], in_order) << "stream " << s;
  }
}

TEST_F(ServerTest, StreamActSurvivesAClientThatCancelsMidStream) {
  const std::string id = Start("stream-cancel", "push the button", 1, 50);
  for (int round = 0; round < 3; ++round) {
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
    auto stream = stub_->StreamAct(&ctx);
    for (int i = 0; i < 6; ++i) ASSERT_TRUE(stream->Write(MakeActRequest(id, *shape_, i)));
    if (round > 0) {  // read some, then walk away with Acts still queued
      v1::StreamActResponse r;
      ASSERT_TRUE(stream->Read(&r));
    }
    ctx.TryCancel();
    EXPECT_EQ(stream->Finish().error_code(), grpc::StatusCode::CANCELLED);
  }
  ExpectStillServing();
  v1::ActResponse resp;
  EXPECT_TRUE(Act(MakeActRequest(id, *shape_, 9), &resp).ok());
}

// ---- bad input: the right code, a message that says what to fix, and the server still serves ----------

TEST_F(ServerTest, UnknownEpisodeIsNotFound) {
  v1::ActResponse resp;
  const grpc::Status s = Act(MakeActRequest("never-started", *shape_, 1), &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(s.error_message(), HasSubstr("unknown episode 'never-started'"));
  EXPECT_THAT(s.error_message(), HasSubstr("StartEpisode"));
  ExpectStillServing();
}

TEST_F(ServerTest, ActAfterEndEpisodeIsNotFoundEnded) {
  const std::string id = Start("ended-robot");
  v1::EndEpisodeRequest end;
  end.set_episode_id(id);
  v1::EndEpisodeResponse ended;
  auto ctx = Context();
  ASSERT_TRUE(stub_->EndEpisode(ctx.get(), end, &ended).ok());
  EXPECT_EQ(ended.acts(), 0);
  v1::ActResponse resp;
  const grpc::Status s = Act(MakeActRequest(id, *shape_, 1), &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_THAT(s.error_message(), HasSubstr("episode 'ended-robot' ended"));
  auto ctx2 = Context();
  EXPECT_EQ(stub_->EndEpisode(ctx2.get(), end, &ended).error_code(), grpc::StatusCode::NOT_FOUND);
  ExpectStillServing();
}

TEST_F(ServerTest, WrongImageByteCountIsInvalid) {
  const std::string id = Start("bytes");
  v1::ActRequest req = MakeActRequest(id, *shape_, 1);
  req.mutable_observation()->mutable_images(0)->mutable_data()->pop_back();
  ExpectInvalidAct(req, "data has 3599 bytes, but width 40 x height 30 x 3 = 3600");
}

TEST_F(ServerTest, WrongImageEncodingIsInvalid) {
  const std::string id = Start("encoding");
  v1::ActRequest req = MakeActRequest(id, *shape_, 1);
  req.mutable_observation()->mutable_images(0)->set_encoding(v1::IMAGE_ENCODING_UNSPECIFIED);
  ExpectInvalidAct(req, "send IMAGE_ENCODING_RAW_RGB8");
  req.mutable_observation()->mutable_images(0)->set_encoding(static_cast<v1::ImageEncoding>(7));
  ExpectInvalidAct(req, "encoding 7 is not supported");
}

TEST_F(ServerTest, WrongImageSizeIsInvalid) {
  const std::string id = Start("size");
  v1::ActRequest req = MakeActRequest(id, *shape_, 1);
  v1::Image* image = req.mutable_observation()->mutable_images(0);
  image->set_width(0);
  image->set_height(0);
  image->clear_data();
  ExpectInvalidAct(req, "size 0x0 is out of range; width and height must be 1..4096");
  image->set_width(5000);
  image->set_height(2);
  image->set_data(std::string(5000 * 2 * 3, 'x'));
  ExpectInvalidAct(req, "size 5000x2 is out of range");
}

TEST_F(ServerTest, UnknownOrMissingCameraIsInvalid) {
  const std::string id = Start("cameras");
  v1::ActRequest req = MakeActRequest(id, *shape_, 1);
  req.mutable_observation()->mutable_images(0)->set_camera("top_cam");
  ExpectInvalidAct(req, "camera 'top_cam' is not a camera of this model; use one of " + shape_->cameras[0]);
  req.mutable_observation()->mutable_images(0)->clear_camera();
  ExpectInvalidAct(req, "observation.images[0].camera is empty");
  req.mutable_observation()->clear_images();
  ExpectInvalidAct(req, "observation has no images");
  v1::ActRequest twice = MakeActRequest(id, *shape_, 1);
  *twice.mutable_observation()->add_images() = twice.observation().images(0);
  ExpectInvalidAct(twice, "appears twice");
}

TEST_F(ServerTest, NonFiniteOrWrongLengthStateIsInvalid) {
  const std::string id = Start("state");
  v1::ActRequest req = MakeActRequest(id, *shape_, 1);
  req.mutable_observation()->set_state(1, NAN);
  ExpectInvalidAct(req, "observation.state[1] is nan; every state value must be a finite number");
  req.mutable_observation()->set_state(1, INFINITY);
  ExpectInvalidAct(req, "observation.state[1] is inf");
  req = MakeActRequest(id, *shape_, 1);
  req.mutable_observation()->add_state(0.5f);
  ExpectInvalidAct(req, absl::StrCat("observation.state has ", shape_->state_dim + 1, " values; this model expects ",
                                     shape_->state_dim));
  req.mutable_observation()->clear_state();
  ExpectInvalidAct(req, "observation.state has 0 values");
}

TEST_F(ServerTest, WrongNoiseIsInvalid) {
  const std::string id = Start("noise");
  v1::ActRequest req = MakeActRequest(id, *shape_, 1);
  req.mutable_observation()->add_noise(0.1f);
  ExpectInvalidAct(req, absl::StrCat("send none (the episode's seeded noise) or ",
                                     shape_->horizon * shape_->model_action_dim));
  // Explicit noise of the right size is used as given: the same noise gives the same chunk.
  v1::ActRequest a = MakeActRequest(id, *shape_, 1);
  for (int i = 0; i < shape_->horizon * shape_->model_action_dim; ++i) a.mutable_observation()->add_noise(0.01f * (i % 17));
  v1::ActResponse r1, r2;
  ASSERT_TRUE(Act(a, &r1).ok());
  ASSERT_TRUE(Act(a, &r2).ok());
  EXPECT_EQ(Chunk(r1), Chunk(r2));
}

TEST_F(ServerTest, EmptyOrOversizeInstructionIsInvalid) {
  v1::StartEpisodeRequest req;
  req.set_episode_id("instr");
  req.set_instruction("");
  grpc::Status s = StartWith(req);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("instruction is empty"));
  req.set_instruction(" \t\n ");
  EXPECT_EQ(StartWith(req).error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  req.set_instruction(std::string(4097, 'a'));
  s = StartWith(req);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("instruction has 4097 bytes; send at most 4096"));
  req.set_instruction(std::string(4096, 'a'));  // the limit itself is fine (truncated to the token budget)
  v1::StartEpisodeResponse ok;
  s = StartWith(req, &ok);
  EXPECT_TRUE(s.ok()) << s.error_message();
  EXPECT_TRUE(ok.instruction_truncated());
  ExpectStillServing();
}

TEST_F(ServerTest, BadEpisodeIdIsInvalid) {
  v1::StartEpisodeRequest req;
  req.set_instruction("wave");
  req.set_episode_id(std::string(129, 'r'));
  grpc::Status s = StartWith(req);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("episode_id has 129 characters; use at most 128"));
  req.set_episode_id(std::string(128, 'r'));
  EXPECT_TRUE(StartWith(req).ok());
  req.set_episode_id("robot\x01");
  s = StartWith(req);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("non-printable"));
  v1::ActResponse resp;
  s = Act(MakeActRequest(std::string(200, 'r'), *shape_, 1), &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  s = Act(MakeActRequest("", *shape_, 1), &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("episode_id is empty"));
  ExpectStillServing();
}

TEST_F(ServerTest, BadOptionsAreInvalid) {
  v1::StartEpisodeRequest req;
  req.set_instruction("wave");
  req.mutable_options()->set_preset("turbo");
  grpc::Status s = StartWith(req);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("options.preset 'turbo' is unknown; use one of baseline, pi0, blurr"));
  req.mutable_options()->set_preset("blurr");
  req.mutable_options()->set_num_steps(51);
  s = StartWith(req);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_THAT(s.error_message(), HasSubstr("num_steps must be in 1..50"));
  req.mutable_options()->set_num_steps(0);
  v1::StartEpisodeResponse ok;
  ASSERT_TRUE(StartWith(req, &ok).ok());
  EXPECT_EQ(ok.resolved_options().preset(), "blurr");
  EXPECT_EQ(ok.resolved_options().num_steps(), 1);
  EXPECT_EQ(ok.resolved_options().instruction_cache(), v1::TOGGLE_ON);
  ExpectStillServing();
}

TEST_F(ServerTest, MessageOverMaxReceiveBytesIsResourceExhausted) {
  const std::string id = Start("big");
  v1::ActRequest req;
  req.set_episode_id(id);
  *req.mutable_observation() = MakeObservation(*shape_, 1, 700, 700);  // 1.47 MB > 1 MiB
  v1::ActResponse resp;
  const grpc::Status s = Act(req, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
  EXPECT_THAT(s.error_message(), HasSubstr("larger than max"));
  ExpectStillServing();
}

// Keeps the engine busy with slow Acts from other threads while `fn` runs.
template <typename Fn>
void UnderLoad(ServerTest* /*test*/, const std::shared_ptr<grpc::Channel>& channel, const ModelShape& shape, Fn fn) {
  std::atomic<bool> stop{false};
  std::vector<std::thread> load;
  for (int t = 0; t < 3; ++t) {
    load.emplace_back([&, t] {
      auto stub = PolicyStub(channel);
      v1::StartEpisodeRequest start;
      start.set_episode_id(absl::StrCat("load-", t));
      start.set_instruction("sort the objects by color");
      start.mutable_options()->set_preset("baseline");
      start.mutable_options()->set_num_steps(50);
      v1::StartEpisodeResponse started;
      auto ctx = Context();
      if (!stub->StartEpisode(ctx.get(), start, &started).ok()) return;
      for (int i = 0; i < 200 && !stop.load(); ++i) {
        v1::ActResponse resp;
        auto actx = Context();
        (void)stub->Act(actx.get(), MakeActRequest(started.episode_id(), shape, i), &resp);
      }
    });
  }
  absl::SleepFor(absl::Milliseconds(100));
  fn();
  stop = true;
  for (auto& t : load) t.join();
}

TEST_F(ServerTest, DeadlineExceededWhileQueued) {
  const std::string id = Start("deadline");
  UnderLoad(this, *channel_, *shape_, [&] {
    for (int i = 0; i < 3; ++i) {
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(2));
      v1::ActResponse resp;
      const grpc::Status s = stub_->Act(&ctx, MakeActRequest(id, *shape_, i), &resp);
      EXPECT_EQ(s.error_code(), grpc::StatusCode::DEADLINE_EXCEEDED) << s.error_message();
    }
  });
  ExpectStillServing();
}

TEST_F(ServerTest, ClientCancelsMidAct) {
  const std::string id = Start("cancel");
  UnderLoad(this, *channel_, *shape_, [&] {
    for (int i = 0; i < 3; ++i) {
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
      v1::ActRequest req = MakeActRequest(id, *shape_, i);
      v1::ActResponse resp;
      absl::Notification done;
      grpc::Status status;
      stub_->async()->Act(&ctx, &req, &resp, [&](grpc::Status s) {
        status = s;
        done.Notify();
      });
      absl::SleepFor(absl::Milliseconds(3));
      ctx.TryCancel();
      ASSERT_TRUE(done.WaitForNotificationWithTimeout(absl::Seconds(20)));
      EXPECT_EQ(status.error_code(), grpc::StatusCode::CANCELLED) << status.error_message();
    }
  });
  ExpectStillServing();
  // The episode itself is intact.
  v1::ActResponse resp;
  EXPECT_TRUE(Act(MakeActRequest(id, *shape_, 9), &resp).ok());
}

// ---- metrics, health, reflection ---------------------------------------------------------------------

TEST_F(ServerTest, MetricsUseTheDesignNamesAndNoEpisodeLabels) {
  ExpectStillServing();  // at least one Act
  {
    v1::StartEpisodeRequest req;  // default options: the "pi0" preset label
    req.set_episode_id("metrics-default");
    req.set_instruction("fold the cloth");
    ASSERT_TRUE(StartWith(req).ok());
    v1::ActResponse resp;
    ASSERT_TRUE(Act(MakeActRequest("metrics-default", *shape_, 3), &resp).ok());
  }
  const std::string metrics = HttpGet(server_->metrics_address(), "/metrics");
  ASSERT_FALSE(metrics.empty());
  for (const char* name :
       {"blurr_act_duration_seconds_bucket", "blurr_act_stage_duration_seconds_bucket", "blurr_requests_total",
        "blurr_batch_size_bucket", "blurr_queue_depth", "blurr_episodes_active", "blurr_episode_evictions_total",
        "blurr_episode_cache_bytes", "blurr_gpu_memory_used_bytes", "blurr_gpu_memory_peak_bytes",
        "blurr_model_flops_total", "blurr_act_gflops", "blurr_act_graphs_total", "blurr_build_info"}) {
    EXPECT_THAT(metrics, HasSubstr(std::string("\n") + name)) << name;
  }
  // Low-cardinality labels only: every label of every blurr_ series is one of the design's.
  const std::set<std::string> allowed = {"rpc", "code",    "preset", "model",  "stage", "reason",
                                         "le",  "version", "git",    "device", "use"};
  for (absl::string_view line : absl::StrSplit(metrics, '\n')) {
    if (!absl::StartsWith(line, "blurr_")) continue;
    const size_t open = line.find('{');
    if (open == absl::string_view::npos) continue;
    const absl::string_view labels = line.substr(open + 1, line.find('}') - open - 1);
    for (absl::string_view pair : absl::StrSplit(labels, ',')) {
      const std::string name(pair.substr(0, pair.find('=')));
      EXPECT_TRUE(allowed.count(name)) << "label '" << name << "' in " << line;
    }
  }
  EXPECT_THAT(metrics, Not(HasSubstr("episode_id")));
  EXPECT_GE(MetricValue(metrics, R"(blurr_requests_total{code="OK",rpc="Act"})").value_or(0), 1);
  EXPECT_GE(MetricValue(metrics, R"(blurr_requests_total{code="NOT_FOUND",rpc="Act"})").value_or(-1), 0);
  EXPECT_GE(
      MetricValue(metrics, R"(blurr_act_duration_seconds_count{device="cpu:0",model="pi0-tiny",preset="pi0"})")
          .value_or(0),
      1);
  EXPECT_GE(
      MetricValue(metrics, R"(blurr_act_duration_seconds_count{device="cpu:0",model="pi0-tiny",preset="custom"})")
          .value_or(0),
      1);
  EXPECT_GE(MetricValue(metrics, R"(blurr_act_stage_duration_seconds_count{stage="denoise"})").value_or(0), 1);
  EXPECT_GE(MetricValue(metrics, R"(blurr_act_stage_duration_seconds_count{stage="queue"})").value_or(0), 1);
  // One device: every per-device series is labelled device="cpu:0".
  EXPECT_GE(MetricValue(metrics, R"(blurr_batch_size_count{device="cpu:0"})").value_or(0), 1);
  EXPECT_GT(MetricValue(metrics, R"(blurr_model_flops_total{device="cpu:0"})").value_or(0), 0);
  EXPECT_GT(MetricValue(metrics, R"(blurr_act_gflops{device="cpu:0"})").value_or(0), 0);
  // The CPU engine has no graphs: every Act counts as use="off", and the other uses stay at 0.
  EXPECT_GE(MetricValue(metrics, R"(blurr_act_graphs_total{device="cpu:0",use="off"})").value_or(0), 1);
  EXPECT_EQ(MetricValue(metrics, R"(blurr_act_graphs_total{device="cpu:0",use="recorded"})").value_or(-1), 0);
  EXPECT_GT(MetricValue(metrics, R"(blurr_gpu_memory_peak_bytes{device="cpu:0"})").value_or(0), 0);
  EXPECT_GT(MetricValue(metrics, R"(blurr_gpu_memory_used_bytes{device="cpu:0"})").value_or(0), 0);
  EXPECT_GE(MetricValue(metrics, R"(blurr_episodes_active{device="cpu:0"})").value_or(0), 1);
  EXPECT_GT(MetricValue(metrics, R"(blurr_episode_cache_bytes{device="cpu:0"})").value_or(0), 0);
  EXPECT_TRUE(MetricValue(metrics, R"(blurr_queue_depth{device="cpu:0"})").has_value());
  EXPECT_THAT(metrics, HasSubstr("blurr_build_info{git=\""));
  EXPECT_THAT(metrics, HasSubstr("version=\""));
  EXPECT_THAT(metrics, HasSubstr(R"(blurr_episode_evictions_total{reason="lru"})"));
  EXPECT_THAT(metrics, HasSubstr(R"(blurr_episode_evictions_total{reason="idle_ttl"})"));
  EXPECT_THAT(metrics, HasSubstr(R"(le="0.001")"));
  EXPECT_THAT(metrics, HasSubstr(R"(le="2")"));
}

TEST_F(ServerTest, HealthReportsServing) {
  EXPECT_EQ(HealthStatus(*channel_, ""), grpc::health::v1::HealthCheckResponse::SERVING);
  EXPECT_EQ(HealthStatus(*channel_, "blurr.v1.PolicyService"), grpc::health::v1::HealthCheckResponse::SERVING);
}

TEST_F(ServerTest, ReflectionDescribesThePolicyService) {
  auto stub = grpc::reflection::v1alpha::ServerReflection::NewStub(*channel_);
  auto ctx = Context();
  auto stream = stub->ServerReflectionInfo(ctx.get());
  grpc::reflection::v1alpha::ServerReflectionRequest list;
  list.set_list_services("");
  ASSERT_TRUE(stream->Write(list));
  grpc::reflection::v1alpha::ServerReflectionResponse resp;
  ASSERT_TRUE(stream->Read(&resp));
  std::vector<std::string> services;
  for (const auto& s : resp.list_services_response().service()) services.push_back(s.name());
  EXPECT_THAT(services, ::testing::Contains("blurr.v1.PolicyService"));
  EXPECT_THAT(services, ::testing::Contains("grpc.health.v1.Health"));

  grpc::reflection::v1alpha::ServerReflectionRequest symbol;
  symbol.set_file_containing_symbol("blurr.v1.PolicyService");
  ASSERT_TRUE(stream->Write(symbol));
  ASSERT_TRUE(stream->Read(&resp));
  ASSERT_GE(resp.file_descriptor_response().file_descriptor_proto_size(), 1);
  google::protobuf::FileDescriptorProto file;
  ASSERT_TRUE(file.ParseFromString(resp.file_descriptor_response().file_descriptor_proto(0)));
  EXPECT_EQ(file.name(), "blurr/v1/policy_service.proto");
  EXPECT_EQ(file.package(), "blurr.v1");
  stream->WritesDone();
  EXPECT_TRUE(stream->Finish().ok());
}

}  // namespace
}  // namespace blurr::testing
