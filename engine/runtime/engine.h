// Engine: the facade the server and the tools use. It owns the backend and the model of one
// device, shares the model source (the checkpoint or synthetic weights, the tokenizer, the norm
// stats: model_source.h) with the engines of other devices, and turns robot-level requests (an
// instruction string; named camera images of any size; the raw robot state) into action chunks
// in robot units.
//
// Lifecycle: Create() uploads the weights to the device (and, from EngineOptions, loads the source
// first: seconds to minutes for a real checkpoint); then StartEpisode() / Act() may be called from
// any thread. Acts are serialised on the model (one activation arena). ActBatch runs the Acts of
// several episodes as one pass of the model; which Acts go together is the scheduler's choice
// (design.md section 6). Several devices: one Engine each, over one source.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/types/span.h"
#include "engine/backend/backend.h"
#include "engine/core/random.h"
#include "engine/model/pi0_model.h"
#include "engine/runtime/model_source.h"
#include "engine/tokenizer/tokenizer.h"

namespace blurr {

// Where an engine runs and what it uploads there.
struct EngineDeviceOptions {
  Device device = Device::Cpu();
  // Which weight precisions to load on a GPU (one model replica each; an episode runs on the one
  // its resolved precision names). Empty: {kBf16}. The CPU reference always runs FP32.
  std::vector<Precision> precisions;
};

// A source and a device in one (the single-device shorthand of Engine::Create).
struct EngineOptions : ModelSourceOptions, EngineDeviceOptions {};

// One camera image of an observation, by camera name (one of config.camera_names).
struct NamedImage {
  std::string camera;
  int width = 0;
  int height = 0;
  const uint8_t* rgb = nullptr;  // height × width × 3 bytes
};

struct Observation {
  std::vector<NamedImage> images;  // cameras not listed are absent
  std::vector<float> state;        // raw robot state (robot_state_dim values)
  std::optional<std::vector<float>> noise;  // explicit x at t = 1 (H × A); else drawn from the episode RNG
};

struct ActOutput {
  std::vector<float> actions;  // horizon × action_dim, row-major, in robot units (unnormalized)
  int horizon = 0;
  int action_dim = 0;     // robot action dim
  int64_t step_index = 0;  // this Act's index within its episode (0, 1, ...)
  ActTimings timings;
  FlopCount flops;
  ActWork work;
  double pass_flops = 0;  // of the whole model pass (every robot's of a batch)
  GraphUse graph_use = GraphUse::kOff;  // how that pass used CUDA graphs (ActResult::graph_use)
};

// Per-episode state (design.md section 5): resolved options, the tokenized instruction and its
// embeddings (and, with the instruction cache, its K/V), the noise RNG, counters and the last chunk.
struct Episode {
  std::string instruction;
  TokenizedPrompt prompt;
  Pi0Episode model;
  Rng rng{0};
  uint64_t noise_seed = 0;
  int64_t acts = 0;
  std::vector<float> last_chunk;
  size_t cache_bytes() const { return model.device_bytes(); }
};

class Engine {
 public:
  // Loads a source for this engine alone, then Create(source, options).
  static absl::StatusOr<std::unique_ptr<Engine>> Create(const EngineOptions& options);
  // An engine on `options.device` over a shared source (kept alive as long as the engine).
  static absl::StatusOr<std::unique_ptr<Engine>> Create(std::shared_ptr<const ModelSource> source,
                                                        const EngineDeviceOptions& options);

  const ModelSource& source() const { return *source_; }
  const Pi0Config& config() const { return source_->config(); }
  const std::string& model_identity() const { return source_->identity(); }
  // The first replica's backend and model (the only ones on the CPU).
  Backend& backend() const { return *replicas_.front()->backend; }
  Pi0Model& model() const { return *replicas_.front()->model; }
  // Precisions with a loaded replica.
  std::vector<Precision> loaded_precisions() const;
  // Device bytes in use / at peak over every replica. Safe from any thread (the backends count
  // with atomics).
  BackendMemoryStats MemoryStats() const;
  const Tokenizer& tokenizer() const { return source_->tokenizer(); }
  const std::optional<NormStats>& norm_stats() const { return source_->norm_stats(); }
  int robot_state_dim() const { return source_->robot_state_dim(); }
  int robot_action_dim() const { return source_->robot_action_dim(); }

  // What this device actually executes for `requested`: the CPU reference runs FP32, without
  // CUDA graphs, with its one (materialized) attention. On a GPU the requested precision must be
  // loaded (FailedPrecondition otherwise). Validates num_steps.
  absl::StatusOr<InferenceOptions> ResolveOptions(const InferenceOptions& requested) const;

  // Tokenizes the instruction and builds the episode's caches (resolved options).
  absl::StatusOr<std::unique_ptr<Episode>> StartEpisode(absl::string_view instruction,
                                                        const InferenceOptions& options, uint64_t noise_seed,
                                                        const ExactShortcuts& shortcuts = {});

  // One Act: validates the observation, normalizes the state, runs the model, unnormalizes.
  absl::StatusOr<ActOutput> Act(Episode& episode, const Observation& observation);

  // Room for batches of up to `max_batch` Acts on every replica (Pi0Model::ReserveBatch); call it
  // before serving (it reallocates the activation arenas).
  absl::Status ReserveBatch(int max_batch);
  int max_batch() const;

  // The Acts of distinct episodes, run together: entries with equal resolved options share model
  // passes of up to max_batch() Acts. Result i is episode i's, as Act would give it (up to the
  // order of sums in a GPU's stacked GEMMs); a bad observation fails only its own entry, and a
  // failed model pass only the entries it carried. The caller holds every episode exclusively.
  std::vector<absl::StatusOr<ActOutput>> ActBatch(absl::Span<Episode* const> episodes,
                                                  absl::Span<const Observation* const> observations);

 private:
  Engine() = default;

  // An observation checked and turned into the model's inputs (the noise drawn, if not given).
  struct PreparedAct {
    std::vector<CameraInput> cameras;
    std::vector<float> state;
    std::vector<float> noise;
    ActRequest request() const { return ActRequest{cameras, state, noise}; }
  };
  absl::StatusOr<PreparedAct> PrepareAct(Episode& episode, const Observation& observation) const;
  // The model's result in robot units, counted as the episode's next step.
  absl::StatusOr<ActOutput> FinishAct(Episode& episode, const ActResult& result) const;

  EngineDeviceOptions options_;
  // Declared before the replicas, so it outlives them (a backend may view the host weights).
  std::shared_ptr<const ModelSource> source_;
  // One model per loaded precision. A model's Acts are serialised on its mutex (one arena).
  struct Replica {
    Precision precision = Precision::kFp32;
    std::unique_ptr<Backend> backend;
    std::unique_ptr<Pi0Model> model;
    absl::Mutex mu;
  };
  std::vector<std::unique_ptr<Replica>> replicas_;
  Replica* ReplicaFor(Precision precision) const;
};

}  // namespace blurr
