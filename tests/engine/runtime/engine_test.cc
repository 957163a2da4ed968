// End to end through the real loading path: the checkpoint writer writes a synthetic checkpoint,
// the Engine loads it (key maps, tokenizer.model, norm stats) and runs Acts on the CPU.
#include "engine/runtime/engine.h"

#include <cmath>
#include <cstdlib>
#include <filesystem>

#include <gtest/gtest.h>

#include "engine/loader/checkpoint_writer.h"
#include "engine/tokenizer/bundled_model.h"

namespace blurr {
namespace {

double RelL2(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size() || a.empty()) return INFINITY;
  double num = 0, den = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    if (std::isnan(a[i]) || std::isnan(b[i])) return INFINITY;
    num += (double(a[i]) - b[i]) * (double(a[i]) - b[i]);
    den += double(b[i]) * b[i];
  }
  return std::sqrt(num / std::max(den, 1e-300));
}

std::string TempDir(const std::string& name) {
  const std::string dir = ::testing::TempDir() + "/blurr_engine_test_" + name + "_" + std::to_string(::getpid());
  std::filesystem::remove_all(dir);
  return dir;
}

std::string WriteTiny(const std::string& name, CheckpointLayout layout, DType dtype, uint64_t seed) {
  Pi0Config c = Pi0ConfigFromPreset("pi0-tiny").value();
  c.vocab_size = BundledTokenizerVocabSize();
  const std::string dir = TempDir(name);
  CheckpointWriteOptions o;
  o.layout = layout;
  o.dtype = dtype;
  o.tokenizer_model = std::string(BundledTokenizerModel());
  const absl::Status s = WriteSyntheticCheckpoint(dir, c, seed, o);
  EXPECT_TRUE(s.ok()) << s;
  return dir;
}

EngineOptions FromDir(const std::string& dir) {
  EngineOptions o;
  o.checkpoint_dir = dir;
  return o;
}

EngineOptions Synthetic(const std::string& preset, uint64_t seed) {
  EngineOptions o;
  o.synthetic_preset = preset;
  o.synthetic_seed = seed;
  return o;
}

InferenceOptions Options(int steps = 3) {
  InferenceOptions o = InferenceOptionsFromPreset("pi0").value();
  o.num_steps = steps;
  return o;
}

struct Camera {
  std::vector<uint8_t> pixels;
  int width, height;
};

Camera MakeCamera(int w, int h, uint8_t seed) {
  Camera c{std::vector<uint8_t>(static_cast<size_t>(w) * h * 3), w, h};
  for (size_t i = 0; i < c.pixels.size(); ++i) c.pixels[i] = static_cast<uint8_t>(i * 31 + seed);
  return c;
}

Observation MakeObservation(const Engine& e, const Camera& cam) {
  Observation obs;
  obs.images.push_back(NamedImage{e.config().camera_names[0], cam.width, cam.height, cam.pixels.data()});
  obs.state.assign(e.robot_state_dim(), 0.25f);
  return obs;
}

TEST(EngineTest, CheckpointOnDiskEqualsSyntheticInMemory) {
  const std::string dir = WriteTiny("f32", CheckpointLayout::kOpenpi, DType::kF32, 5);
  auto from_disk = Engine::Create(FromDir(dir)).value();
  auto in_memory = Engine::Create(Synthetic("pi0-tiny", 5)).value();
  const Camera cam = MakeCamera(61, 45, 3);
  auto ep1 = from_disk->StartEpisode("put the spoon on the towel", Options(), 9).value();
  auto ep2 = in_memory->StartEpisode("put the spoon on the towel", Options(), 9).value();
  const auto a = from_disk->Act(*ep1, MakeObservation(*from_disk, cam)).value();
  const auto b = in_memory->Act(*ep2, MakeObservation(*in_memory, cam)).value();
  EXPECT_EQ(a.actions, b.actions);
  EXPECT_EQ(a.action_dim, from_disk->robot_action_dim());
  EXPECT_EQ(a.actions.size(), static_cast<size_t>(a.horizon * a.action_dim));
  std::filesystem::remove_all(dir);
}

TEST(EngineTest, BothLayoutsAndDtypesLoadAndAgree) {
  const std::string f32 = WriteTiny("lerobot_f32", CheckpointLayout::kLerobot, DType::kF32, 6);
  const std::string bf16 = WriteTiny("openpi_bf16", CheckpointLayout::kOpenpi, DType::kBF16, 6);
  auto e32 = Engine::Create(FromDir(f32)).value();
  auto e16 = Engine::Create(FromDir(bf16)).value();
  const Camera cam = MakeCamera(32, 32, 1);
  auto ep32 = e32->StartEpisode("open the drawer", Options(), 1).value();
  auto ep16 = e16->StartEpisode("open the drawer", Options(), 1).value();
  const auto a = e32->Act(*ep32, MakeObservation(*e32, cam)).value();
  const auto b = e16->Act(*ep16, MakeObservation(*e16, cam)).value();
  // bf16-rounded weights computed in fp32: close, not equal.
  EXPECT_LT(RelL2(b.actions, a.actions), 5e-2);
  EXPECT_GT(RelL2(b.actions, a.actions), 0.0);
  std::filesystem::remove_all(f32);
  std::filesystem::remove_all(bf16);
}

TEST(EngineTest, NoiseSeedReproducesTheEpisodeAndExplicitNoiseIsUsed) {
  auto e = Engine::Create(Synthetic("pi0-tiny", 2)).value();
  const Camera cam = MakeCamera(40, 30, 7);
  const Observation obs = MakeObservation(*e, cam);
  auto ep1 = e->StartEpisode("stack the blocks", Options(), 42).value();
  auto ep2 = e->StartEpisode("stack the blocks", Options(), 42).value();
  const auto a1 = e->Act(*ep1, obs).value();
  const auto a2 = e->Act(*ep1, obs).value();
  EXPECT_NE(a1.actions, a2.actions) << "fresh noise every Act";
  EXPECT_EQ(a1.step_index, 0);
  EXPECT_EQ(a2.step_index, 1);
  EXPECT_EQ(e->Act(*ep2, obs)->actions, a1.actions);
  EXPECT_EQ(e->Act(*ep2, obs)->actions, a2.actions);
  Observation explicit_noise = obs;
  explicit_noise.noise = std::vector<float>(e->config().action_horizon * e->config().action_dim, 0.5f);
  auto ep3 = e->StartEpisode("stack the blocks", Options(), 1).value();
  auto ep4 = e->StartEpisode("stack the blocks", Options(), 2).value();
  EXPECT_EQ(e->Act(*ep3, explicit_noise)->actions, e->Act(*ep4, explicit_noise)->actions);
}

TEST(EngineTest, ResolvedOptionsOnTheCpu) {
  auto e = Engine::Create(Synthetic("pi0-tiny", 2)).value();
  const InferenceOptions r = e->ResolveOptions(InferenceOptionsFromPreset("blurr").value()).value();
  EXPECT_EQ(r.precision, Precision::kFp32);
  EXPECT_EQ(r.graphs, CudaGraphs::kOff);
  EXPECT_EQ(r.num_steps, 1);
  EXPECT_EQ(r.instruction_cache, InstructionCache::kOn);
  InferenceOptions bad = r;
  bad.num_steps = 51;
  EXPECT_EQ(e->ResolveOptions(bad).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(EngineTest, BadObservationsAreRejectedClearly) {
  auto e = Engine::Create(Synthetic("pi0-tiny", 3)).value();
  auto ep = e->StartEpisode("wipe the table", Options(), 1).value();
  const Camera cam = MakeCamera(32, 32, 1);
  const Observation good = MakeObservation(*e, cam);
  auto expect_invalid = [&](const Observation& obs, const std::string& needle) {
    auto r = e->Act(*ep, obs);
    ASSERT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
    EXPECT_NE(r.status().message().find(needle), absl::string_view::npos) << r.status();
  };
  Observation unknown = good;
  unknown.images[0].camera = "top_cam";
  expect_invalid(unknown, "unknown camera");
  Observation twice = good;
  twice.images.push_back(twice.images[0]);
  expect_invalid(twice, "given twice");
  Observation empty = good;
  empty.images[0].width = 0;
  expect_invalid(empty, "empty");
  Observation short_state = good;
  short_state.state.pop_back();
  expect_invalid(short_state, "state must have");
  Observation nan_state = good;
  nan_state.state[2] = NAN;
  expect_invalid(nan_state, "not finite");
  Observation bad_noise = good;
  bad_noise.noise = std::vector<float>(3, 0.0f);
  expect_invalid(bad_noise, "noise must have");
  // The episode still works afterwards.
  EXPECT_TRUE(e->Act(*ep, good).ok());
  EXPECT_EQ(e->StartEpisode("   ", Options(), 1).status().code(), absl::StatusCode::kInvalidArgument);
}

// ActBatch: each episode gets what its own Act gives (same noise seed, same step count), a bad
// observation fails only its entry, episodes with other options run in their own pass, and groups
// larger than the arena run in several passes.
TEST(EngineTest, ActBatchMatchesSingleActsAndIsolatesBadEntries) {
  auto e = Engine::Create(Synthetic("pi0-tiny", 4)).value();
  ASSERT_TRUE(e->ReserveBatch(2).ok());
  EXPECT_EQ(e->max_batch(), 2);
  const std::vector<std::string> instructions = {"stack the blocks", "open the drawer", "wipe the table",
                                                 "put the red cup in the sink"};
  std::vector<Camera> cams;
  for (int i = 0; i < 4; ++i) cams.push_back(MakeCamera(30 + 3 * i, 28 + i, static_cast<uint8_t>(9 * i)));
  InferenceOptions other = Options(2);  // entry 3 runs with other options
  std::vector<std::unique_ptr<Episode>> batched, single;
  for (int i = 0; i < 4; ++i) {
    const InferenceOptions o = i == 3 ? other : Options();
    batched.push_back(e->StartEpisode(instructions[i], o, 50 + i).value());
    single.push_back(e->StartEpisode(instructions[i], o, 50 + i).value());
  }
  std::vector<Observation> obs;
  for (int i = 0; i < 4; ++i) obs.push_back(MakeObservation(*e, cams[i]));
  Observation bad = obs[1];
  bad.state.pop_back();
  const std::vector<Episode*> eps = {batched[0].get(), batched[1].get(), batched[2].get(), batched[3].get()};
  // Two rounds: the first with entry 1 bad; in the second all four are good, and the three with
  // equal options need two passes of the capacity of 2.
  const std::vector<const Observation*> round1 = {&obs[0], &bad, &obs[2], &obs[3]};
  const std::vector<const Observation*> round2 = {&obs[0], &obs[1], &obs[2], &obs[3]};
  const auto r1 = e->ActBatch(eps, round1);
  ASSERT_EQ(r1.size(), 4u);
  EXPECT_EQ(r1[1].status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(r1[1].status().message().find("state must have"), std::string::npos) << r1[1].status();
  const auto r2 = e->ActBatch(eps, round2);
  // The single-Act reference: the same Acts in the same order per episode (entry 1 skipped in
  // round 1, and its noise not drawn there: a rejected observation draws none).
  std::vector<std::vector<ActOutput>> want(4);
  for (int i = 0; i < 4; ++i) {
    if (i != 1) want[i].push_back(e->Act(*single[i], obs[i]).value());
    want[i].push_back(e->Act(*single[i], obs[i]).value());
  }
  for (int i = 0; i < 4; ++i) {
    if (i != 1) {
      ASSERT_TRUE(r1[i].ok()) << i << ": " << r1[i].status();
      EXPECT_LT(RelL2(r1[i]->actions, want[i][0].actions), 2e-6) << i;
      EXPECT_EQ(r1[i]->step_index, 0);
    }
    ASSERT_TRUE(r2[i].ok()) << i << ": " << r2[i].status();
    EXPECT_LT(RelL2(r2[i]->actions, want[i].back().actions), 2e-6) << i;
    EXPECT_EQ(r2[i]->step_index, i == 1 ? 0 : 1);
    EXPECT_EQ(r2[i]->work.num_steps, i == 3 ? 2 : 3);
    EXPECT_EQ(batched[i]->last_chunk, r2[i]->actions);
  }
  // Mismatched spans fail every entry.
  const auto mismatched = e->ActBatch(eps, absl::MakeConstSpan(round2).subspan(0, 3));
  for (const auto& r : mismatched) EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
}

// Engines of several devices over one source: the synthetic weights are generated once, every
// engine reads them, and the engines compute the same chunks.
TEST(EngineTest, EnginesShareOneModelSource) {
  ModelSourceOptions so;
  so.synthetic_preset = "pi0-tiny";
  so.synthetic_seed = 4;
  auto source = ModelSource::Load(so);
  ASSERT_TRUE(source.ok()) << source.status();
  const void* weights = &(*source)->weights();
  auto a = Engine::Create(*source, EngineDeviceOptions{}).value();
  auto b = Engine::Create(*source, EngineDeviceOptions{}).value();
  EXPECT_EQ(source->use_count(), 3);  // ours and one per engine: no copy
  EXPECT_EQ(&a->source().weights(), weights);
  EXPECT_EQ(&b->source().weights(), weights);
  EXPECT_EQ(&a->tokenizer(), &b->tokenizer());
  EXPECT_EQ(a->model_identity(), "pi0-tiny (synthetic, seed 4)");
  EXPECT_EQ(a->robot_state_dim(), (*source)->robot_state_dim());

  const Camera cam = MakeCamera(50, 40, 9);
  auto ep_a = a->StartEpisode("wipe the table", Options(), 13).value();
  auto ep_b = b->StartEpisode("wipe the table", Options(), 13).value();
  const ActOutput out_a = a->Act(*ep_a, MakeObservation(*a, cam)).value();
  const ActOutput out_b = b->Act(*ep_b, MakeObservation(*b, cam)).value();
  EXPECT_EQ(out_a.actions, out_b.actions);
  // The same as an engine with its own source of the same seed.
  auto own = Engine::Create(Synthetic("pi0-tiny", 4)).value();
  auto ep_own = own->StartEpisode("wipe the table", Options(), 13).value();
  EXPECT_EQ(own->Act(*ep_own, MakeObservation(*own, cam)).value().actions, out_a.actions);

  // The source outlives the handle that loaded it: the engines keep it.
  std::weak_ptr<const ModelSource> watch = *source;
  source->reset();
  own.reset();
  EXPECT_FALSE(watch.expired());
  EXPECT_TRUE(a->Act(*ep_a, MakeObservation(*a, cam)).ok());
  ep_a.reset();
  ep_b.reset();
  a.reset();
  b.reset();
  EXPECT_TRUE(watch.expired());
  EXPECT_EQ(Engine::Create(nullptr, EngineDeviceOptions{}).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(EngineTest, CreateRejectsBadSources) {
  EXPECT_EQ(Engine::Create(EngineOptions{}).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(Engine::Create(FromDir("/nonexistent/blurr")).ok());
  EXPECT_EQ(Engine::Create(Synthetic("pi9", 0)).status().code(), absl::StatusCode::kNotFound);
}

}  // namespace
}  // namespace blurr
