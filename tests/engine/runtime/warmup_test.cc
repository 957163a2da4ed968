// WarmUpDevice on a CPU engine of pi0-tiny behind a real scheduler: every camera count, a prompt of
// about the model's text slots and each batch size up to max_batch run before it returns; nothing
// runs without Acts; a shutdown stops it early and OK. WarmUpInstruction fills the text slots
// without truncation.
#include "engine/runtime/warmup.h"

#include <memory>

#include <gtest/gtest.h>

#include "engine/core/status.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/scheduler.h"
#include "engine/tokenizer/tokenizer.h"

namespace blurr {
namespace {

struct Device {
  std::unique_ptr<Engine> engine;
  std::unique_ptr<Scheduler> scheduler;
};

Device MakeDevice(int max_batch) {
  Device d;
  SchedulerOptions so;
  so.max_batch = max_batch;
  auto scheduler = Scheduler::Create(so, [&]() -> absl::StatusOr<ActBatchFn> {
    EngineOptions eo;
    eo.synthetic_preset = "pi0-tiny";
    eo.synthetic_seed = 3;
    BLURR_ASSIGN_OR_RETURN(d.engine, Engine::Create(eo));
    if (max_batch == 1) return RunActsOneByOne(d.engine.get());
    BLURR_RETURN_IF_ERROR(d.engine->ReserveBatch(max_batch));
    return RunActsBatched(d.engine.get());
  });
  EXPECT_TRUE(scheduler.ok()) << scheduler.status();
  if (scheduler.ok()) d.scheduler = *std::move(scheduler);
  return d;
}

InferenceOptions Pi0Options() { return InferenceOptionsFromPreset("pi0").value(); }

TEST(WarmUpTest, EveryCameraCountALongPromptAndEachBatchSize) {
  Device d = MakeDevice(3);
  ASSERT_NE(d.scheduler, nullptr);
  const absl::Notification shutdown;
  WarmUpOptions warm;
  warm.acts = 2;
  warm.max_batch = 3;
  absl::StatusOr<WarmUpReport> r = WarmUpDevice(*d.engine, *d.scheduler, Pi0Options(), warm, shutdown);
  ASSERT_TRUE(r.ok()) << r.status();
  const Pi0Config& c = d.engine->config();
  ASSERT_GE(c.max_cameras(), 2) << "pi0-tiny has two cameras: the test needs a second count";
  EXPECT_EQ(r->cameras, c.max_cameras());
  EXPECT_EQ(r->acts, 2 + (c.max_cameras() - 1) + 1);  // the short Acts, one per further camera count, the long one
  EXPECT_GE(r->long_prompt_tokens, c.max_token_len - 8);
  EXPECT_LE(r->long_prompt_tokens, c.max_token_len);
  EXPECT_EQ(r->batch_sizes, 3);
  EXPECT_FALSE(r->batch_cut);
}

TEST(WarmUpTest, NoActsRunsNothingAndAShutdownStopsItEarly) {
  Device d = MakeDevice(1);
  ASSERT_NE(d.scheduler, nullptr);
  absl::Notification shutdown;
  WarmUpOptions none;
  none.acts = 0;
  absl::StatusOr<WarmUpReport> r = WarmUpDevice(*d.engine, *d.scheduler, Pi0Options(), none, shutdown);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->acts, 0);
  EXPECT_EQ(r->cameras, 0);
  shutdown.Notify();
  WarmUpOptions some;
  some.acts = 5;
  r = WarmUpDevice(*d.engine, *d.scheduler, Pi0Options(), some, shutdown);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->acts, 0);
  EXPECT_EQ(r->cameras, 0);
  EXPECT_EQ(r->long_prompt_tokens, 0);
}

TEST(WarmUpTest, TheInstructionFillsTheTextSlotsUntruncated) {
  auto tokenizer = Tokenizer::FromBundledModel();
  ASSERT_TRUE(tokenizer.ok()) << tokenizer.status();
  for (int max_len : {8, 20, 48}) {
    absl::StatusOr<std::string> text = WarmUpInstruction(**tokenizer, max_len);
    ASSERT_TRUE(text.ok()) << text.status();
    absl::StatusOr<TokenizedPrompt> p = TokenizePi0Prompt(**tokenizer, *text, max_len);
    ASSERT_TRUE(p.ok()) << p.status();
    EXPECT_FALSE(p->truncated) << max_len << ": " << *text;
    EXPECT_GE(p->num_valid, max_len - 4) << max_len << ": " << *text;
  }
}

}  // namespace
}  // namespace blurr
