// Batched Acts on the CPU reference: a batch of episodes (different instructions, camera sets and
// options) gives each episode the chunk its own Act gives, whatever the batch's order, and the
// arena keeps serving single Acts before and after batches.
#include <gtest/gtest.h>

#include <algorithm>

#include "engine/model/pi0_model.h"
#include "model_test_util.h"

namespace blurr {
namespace {

using testing_util::CpuOptions;
using testing_util::kNoShortcuts;
using testing_util::MakeTestModel;
using testing_util::RandomObservation;
using testing_util::RandomPrompt;
using testing_util::RelL2;

// fp32: a stacked GEMM may sum in another order than the same rows alone.
constexpr double kTol = 2e-6;  // measured: about 2e-7

class Pi0BatchTest : public ::testing::Test {
 protected:
  static constexpr int kRobots = 5;

  void SetUp() override {
    m_ = MakeTestModel(Pi0ConfigFromPreset("pi0-tiny").value(), 21);
    ASSERT_NE(m_, nullptr);
    ASSERT_TRUE(m_->model->ReserveBatch(kRobots).ok());
    // Robots with instructions of different lengths and different cameras: all present; the wrist
    // camera absent; the wrist camera masked; the base camera absent; both absent.
    for (int r = 0; r < kRobots; ++r) {
      std::vector<int32_t> ids;
      std::vector<uint8_t> mask;
      RandomPrompt(m_->config, 3 + 2 * r, 100 + r, ids, mask);
      ids_.push_back(ids);
      masks_.push_back(mask);
      auto obs = RandomObservation(m_->config, 200 + r);
      if (r == 1) obs.cameras[1].rgb = nullptr;
      if (r == 2) obs.cameras[1].valid = false;
      if (r == 3) obs.cameras[0].rgb = nullptr;
      if (r == 4) obs.cameras[0].rgb = obs.cameras[1].rgb = nullptr;
      obs_.push_back(obs);
    }
  }

  std::vector<Pi0Episode> Prepare(const InferenceOptions& options, const ExactShortcuts& shortcuts) {
    std::vector<Pi0Episode> episodes;
    for (int r = 0; r < kRobots; ++r) {
      auto ep = m_->model->PrepareEpisode(ids_[r], masks_[r], options, shortcuts);
      EXPECT_TRUE(ep.ok()) << ep.status();
      episodes.push_back(*std::move(ep));
    }
    return episodes;
  }

  // Each robot's chunk from its own Act.
  std::vector<std::vector<float>> Singles(const std::vector<Pi0Episode>& episodes) {
    std::vector<std::vector<float>> out;
    for (int r = 0; r < kRobots; ++r) {
      auto result = m_->model->Act(episodes[r], obs_[r].Request());
      EXPECT_TRUE(result.ok()) << result.status();
      out.push_back(result.ok() ? result->actions : std::vector<float>());
    }
    return out;
  }

  // The chunks of one ActBatch over the robots in `order`, returned in robot order. `one_pass`: the
  // batch runs as one model pass (every entry's pass_flops is the batch's), else one per episode.
  std::vector<std::vector<float>> Batch(const std::vector<Pi0Episode>& episodes, const std::vector<int>& order,
                                        bool one_pass = true) {
    std::vector<const Pi0Episode*> eps;
    std::vector<ActRequest> requests;
    for (int r : order) {
      eps.push_back(&episodes[r]);
      requests.push_back(obs_[r].Request());
    }
    auto results = m_->model->ActBatch(eps, requests);
    EXPECT_TRUE(results.ok()) << results.status();
    std::vector<std::vector<float>> out(kRobots);
    if (!results.ok()) return out;
    EXPECT_EQ(results->size(), order.size());
    double pass_flops = 0;
    for (const ActResult& r : *results) pass_flops += r.flops.total();
    for (size_t i = 0; i < order.size(); ++i) {
      out[order[i]] = (*results)[i].actions;
      EXPECT_EQ((*results)[i].graph_kernels, -1);
      EXPECT_GT((*results)[i].flops.total(), 0);
      EXPECT_DOUBLE_EQ((*results)[i].pass_flops, one_pass ? pass_flops : (*results)[i].flops.total());
    }
    return out;
  }

  std::unique_ptr<testing_util::TestModel> m_;
  std::vector<std::vector<int32_t>> ids_;
  std::vector<std::vector<uint8_t>> masks_;
  std::vector<testing_util::Observation> obs_;
};

TEST_F(Pi0BatchTest, EachEpisodeGetsTheChunkOfItsOwnAct) {
  struct Case {
    const char* name;
    InferenceOptions options;
    ExactShortcuts shortcuts;
  };
  InferenceOptions cached = CpuOptions(3);
  cached.instruction_cache = InstructionCache::kOn;
  InferenceOptions joint = CpuOptions(2);
  joint.prefix_reuse = PrefixReuse::kNone;
  const std::vector<Case> cases = {
      {"default shortcuts", CpuOptions(3), {}},
      {"no shortcuts", CpuOptions(3), kNoShortcuts},
      {"one step", CpuOptions(1), {}},
      {"instruction cache", cached, {}},
      {"instruction cache, no shortcuts", cached, kNoShortcuts},
      {"joint pass (one at a time)", joint, {}},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    const auto episodes = Prepare(c.options, c.shortcuts);
    const auto singles = Singles(episodes);
    const auto batch = Batch(episodes, {0, 1, 2, 3, 4}, c.options.prefix_reuse == PrefixReuse::kPerAct);
    for (int r = 0; r < kRobots; ++r) {
      EXPECT_LT(RelL2(batch[r], singles[r]), kTol) << "robot " << r;
    }
    // The robots' chunks differ from each other (each saw its own inputs).
    EXPECT_GT(RelL2(batch[0], batch[1]), 1e-3);
  }
}

TEST_F(Pi0BatchTest, OrderAndSizeOfTheBatchDoNotChangeAChunk) {
  const auto episodes = Prepare(CpuOptions(3), {});
  const auto reference = Batch(episodes, {0, 1, 2, 3, 4});
  const auto reversed = Batch(episodes, {4, 3, 2, 1, 0});
  const auto pairs = Batch(episodes, {2, 0});
  const auto rest = Batch(episodes, {3, 1, 4});
  for (int r = 0; r < kRobots; ++r) {
    EXPECT_LT(RelL2(reversed[r], reference[r]), kTol) << "robot " << r;
    EXPECT_LT(RelL2(r == 0 || r == 2 ? pairs[r] : rest[r], reference[r]), kTol) << "robot " << r;
  }
}

// In a batch every text block has the rows of the longest instruction rounded up to 8 (the padding
// masked), so batches of other instruction lengths share stage shapes (and graphs); alone, an Act
// runs only its own text rows. The chunks are the same either way (EachEpisodeGetsTheChunkOfItsOwnAct).
TEST_F(Pi0BatchTest, ABatchPadsEveryTextBlockToOneLength) {
  const auto episodes = Prepare(CpuOptions(3), {});
  const int t = m_->config.vision.num_tokens();
  std::vector<const Pi0Episode*> eps = {&episodes[0], &episodes[1]};  // 3 and 5 text tokens; 2 and 1 cameras
  std::vector<ActRequest> requests = {obs_[0].Request(), obs_[1].Request()};
  auto pair = m_->model->ActBatch(eps, requests);
  ASSERT_TRUE(pair.ok()) << pair.status();
  EXPECT_EQ((*pair)[0].work.prefix_tokens, 2 * t + 8);
  EXPECT_EQ((*pair)[1].work.prefix_tokens, t + 8);
  eps.push_back(&episodes[4]);  // 11 text tokens: every block becomes 16 rows (pi0-tiny's max_token_len)
  requests.push_back(obs_[4].Request());
  auto three = m_->model->ActBatch(eps, requests);
  ASSERT_TRUE(three.ok()) << three.status();
  EXPECT_EQ((*three)[0].work.prefix_tokens, 2 * t + 16);
  EXPECT_EQ((*three)[2].work.prefix_tokens, 16);  // no camera
  auto alone = m_->model->Act(episodes[0], obs_[0].Request());
  ASSERT_TRUE(alone.ok());
  EXPECT_EQ(alone->work.prefix_tokens, 2 * t + 3);
  EXPECT_LT(RelL2((*pair)[0].actions, alone->actions), kTol);
  EXPECT_LT(RelL2((*three)[0].actions, alone->actions), kTol);
}

TEST_F(Pi0BatchTest, SingleActsBeforeAndAfterABatchStayExact) {
  // A robot's consecutive Acts skip its cache copies; a batch in between overwrites those rows,
  // so the next single Act must copy them again.
  const auto episodes = Prepare(CpuOptions(3), {});
  auto first = m_->model->Act(episodes[0], obs_[0].Request());
  ASSERT_TRUE(first.ok()) << first.status();
  Batch(episodes, {1, 2, 3, 4});
  auto after = m_->model->Act(episodes[0], obs_[0].Request());
  ASSERT_TRUE(after.ok()) << after.status();
  EXPECT_FALSE(after->episode_caches_resident);
  EXPECT_EQ(after->actions, first->actions);
  auto again = m_->model->Act(episodes[0], obs_[0].Request());
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(again->episode_caches_resident);
  EXPECT_EQ(again->actions, first->actions);
}

TEST_F(Pi0BatchTest, ReserveBatchGrowsTheArenaOnlyWhenAsked) {
  const size_t five = m_->model->arena_bytes();
  EXPECT_EQ(m_->model->batch_capacity(), kRobots);
  ASSERT_TRUE(m_->model->ReserveBatch(2).ok());  // smaller: nothing changes
  EXPECT_EQ(m_->model->arena_bytes(), five);
  ASSERT_TRUE(m_->model->ReserveBatch(8).ok());
  EXPECT_EQ(m_->model->batch_capacity(), 8);
  EXPECT_GT(m_->model->arena_bytes(), five);
  EXPECT_EQ(m_->model->ReserveBatch(0).code(), absl::StatusCode::kInvalidArgument);
  // A fresh model holds one Act.
  auto fresh = MakeTestModel(m_->config, 21);
  EXPECT_EQ(fresh->model->batch_capacity(), 1);
  EXPECT_LT(fresh->model->arena_bytes(), five);
}

TEST_F(Pi0BatchTest, BadBatchesAreRejectedWithClearErrors) {
  auto episodes = Prepare(CpuOptions(3), {});
  std::vector<const Pi0Episode*> eps;
  std::vector<ActRequest> requests;
  for (int r = 0; r < kRobots; ++r) {
    eps.push_back(&episodes[r]);
    requests.push_back(obs_[r].Request());
  }
  // More than the arena holds.
  auto small = MakeTestModel(m_->config, 21);
  std::vector<Pi0Episode> small_eps;
  for (int r = 0; r < 2; ++r) small_eps.push_back(small->model->PrepareEpisode(ids_[r], masks_[r], CpuOptions(3)).value());
  const std::vector<const Pi0Episode*> two = {&small_eps[0], &small_eps[1]};
  auto too_many = small->model->ActBatch(two, absl::MakeConstSpan(requests).subspan(0, 2));
  EXPECT_EQ(too_many.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(too_many.status().message().find("ReserveBatch"), std::string::npos) << too_many.status();
  // Mismatched counts.
  auto counts = m_->model->ActBatch(eps, absl::MakeConstSpan(requests).subspan(0, 2));
  EXPECT_EQ(counts.status().code(), absl::StatusCode::kInvalidArgument);
  // Different options in one batch.
  Pi0Episode other = m_->model->PrepareEpisode(ids_[1], masks_[1], CpuOptions(5)).value();
  std::vector<const Pi0Episode*> mixed = {eps[0], &other};
  auto mix = m_->model->ActBatch(mixed, absl::MakeConstSpan(requests).subspan(0, 2));
  EXPECT_EQ(mix.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(mix.status().message().find("batch entry 1"), std::string::npos) << mix.status();
  // A bad request names its entry.
  std::vector<float> short_state(3, 0.f);
  requests[3].state = short_state;
  auto bad = m_->model->ActBatch(eps, requests);
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("batch entry 3: state must have"), std::string::npos) << bad.status();
  // An empty batch is no work.
  auto none = m_->model->ActBatch({}, {});
  ASSERT_TRUE(none.ok());
  EXPECT_TRUE(none->empty());
}

}  // namespace
}  // namespace blurr
