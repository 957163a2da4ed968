#include "engine/runtime/warmup.h"

#include <algorithm>
#include <cstdint>
#include <iterator>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

// One image for every camera of the model (the same pixels) and a zero state.
struct WarmUpInput {
  std::vector<uint8_t> pixels;
  std::vector<float> state;
  // The observation of the first `cameras` cameras.
  Observation With(const Engine& engine, int cameras) const {
    Observation o;
    const int size = engine.config().vision.image_size;
    for (int c = 0; c < cameras; ++c) {
      o.images.push_back(NamedImage{engine.config().camera_names[static_cast<size_t>(c)], size, size, pixels.data()});
    }
    o.state = state;
    return o;
  }
};

WarmUpInput MakeInput(const Engine& engine) {
  WarmUpInput w;
  const int size = engine.config().vision.image_size;
  w.pixels.resize(static_cast<size_t>(size) * size * 3);
  for (size_t i = 0; i < w.pixels.size(); ++i) w.pixels[i] = static_cast<uint8_t>((i * 7) % 251);
  w.state.assign(static_cast<size_t>(engine.robot_state_dim()), 0.0f);
  return w;
}

}  // namespace

absl::StatusOr<std::string> WarmUpInstruction(const Tokenizer& tokenizer, int max_len) {
  constexpr const char* kWords[] = {"pick", "up", "the", "red", "block", "and", "put", "it", "on", "the", "towel"};
  std::string text;
  for (int i = 0; i < 4 * max_len; ++i) {
    const std::string next = text.empty() ? kWords[0] : absl::StrCat(text, " ", kWords[i % std::size(kWords)]);
    BLURR_ASSIGN_OR_RETURN(TokenizedPrompt p, TokenizePi0Prompt(tokenizer, next, max_len));
    if (p.truncated) break;
    text = next;
    if (p.num_valid >= max_len) break;
  }
  return text.empty() ? std::string("warm up") : text;
}

absl::StatusOr<WarmUpReport> WarmUpDevice(Engine& engine, Scheduler& scheduler, const InferenceOptions& options,
                                          const WarmUpOptions& warm, const absl::Notification& shutdown) {
  WarmUpReport report;
  if (warm.acts <= 0) return report;
  const WarmUpInput input = MakeInput(engine);
  const int episodes_needed = std::max(1, warm.max_batch);
  // An episode started on the worker (its device caches are built there).
  auto start = [&](const std::string& text, uint64_t seed) -> absl::StatusOr<std::unique_ptr<Episode>> {
    absl::StatusOr<std::unique_ptr<Episode>> e = absl::UnknownError("the worker did not run");
    BLURR_RETURN_IF_ERROR(scheduler.RunOnWorker([&] { e = engine.StartEpisode(text, options, seed); }));
    return e;
  };
  std::vector<std::unique_ptr<Episode>> episodes;
  absl::Status status;
  for (int i = 0; status.ok() && i < episodes_needed; ++i) {
    absl::StatusOr<std::unique_ptr<Episode>> e = start("warm up", static_cast<uint64_t>(i));
    if (e.ok()) episodes.push_back(*std::move(e));
    status = e.status();
  }
  if (!status.ok()) {
    (void)scheduler.RunOnWorker([&] { episodes.clear(); });
    return status;
  }
  // One Act on the worker, its error in `status`.
  auto act = [&](Episode& episode, const Observation& observation) {
    absl::Status run = scheduler.RunOnWorker([&] { status = engine.Act(episode, observation).status(); });
    if (!run.ok()) status = run;
  };
  const Observation one = input.With(engine, 1);
  for (int i = 0; status.ok() && i < warm.acts && !shutdown.HasBeenNotified(); ++i) {
    act(*episodes[0], one);
    if (status.ok()) ++report.acts;
  }
  if (status.ok() && report.acts > 0) report.cameras = 1;
  for (int c = 2; status.ok() && report.acts > 0 && c <= engine.config().max_cameras() && !shutdown.HasBeenNotified();
       ++c) {
    act(*episodes[0], input.With(engine, c));
    if (status.ok()) {
      ++report.acts;
      report.cameras = c;
    }
  }
  if (status.ok() && !shutdown.HasBeenNotified()) {
    absl::StatusOr<std::string> text = WarmUpInstruction(engine.tokenizer(), engine.config().max_token_len);
    if (!text.ok()) status = text.status();
    std::unique_ptr<Episode> long_episode;
    if (status.ok()) {
      absl::StatusOr<std::unique_ptr<Episode>> e = start(*text, 0);
      if (e.ok()) long_episode = *std::move(e);
      status = e.status();
    }
    if (status.ok()) {
      act(*long_episode, one);
      if (status.ok()) {
        ++report.acts;
        report.long_prompt_tokens = long_episode->prompt.num_valid;
      }
    }
    (void)scheduler.RunOnWorker([&] { long_episode.reset(); });
  }
  const absl::Time batch_deadline = absl::Now() + warm.batch_budget;
  for (int b = 2; status.ok() && b <= warm.max_batch && !shutdown.HasBeenNotified(); ++b) {
    if (absl::Now() >= batch_deadline) {
      report.batch_cut = true;
      break;
    }
    std::vector<Episode*> batch;
    std::vector<const Observation*> observations;
    for (int i = 0; i < b; ++i) {
      batch.push_back(episodes[static_cast<size_t>(i)].get());
      observations.push_back(&one);
    }
    absl::Status pass;
    status = scheduler.RunOnWorker([&] {
      for (absl::StatusOr<ActOutput>& r : engine.ActBatch(batch, observations)) {
        if (pass.ok() && !r.ok()) {
          pass = absl::Status(r.status().code(), absl::StrCat("a batch of ", b, ": ", r.status().message()));
        }
      }
    });
    if (status.ok()) status = pass;
    if (status.ok()) report.batch_sizes = b;
  }
  (void)scheduler.RunOnWorker([&] { episodes.clear(); });  // device memory is freed on the worker
  if (!status.ok()) return status;
  return report;
}

}  // namespace blurr
