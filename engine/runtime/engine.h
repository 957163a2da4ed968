// Engine: the facade the server and the tools use. It owns the backend, the checkpoint (or the
// synthetic weights), the tokenizer and the model, and turns robot-level requests (an instruction
// string; named camera images of any size; the raw robot state) into action chunks in robot units.
//
// Lifecycle: Create() loads and uploads everything (seconds to minutes for a real checkpoint);
// then StartEpisode() / Act() may be called from any thread. Acts are serialised on the model (one
// activation arena); batching across episodes is the scheduler's job (design.md section 6).
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "engine/backend/backend.h"
#include "engine/core/random.h"
#include "engine/loader/checkpoint.h"
#include "engine/model/pi0_model.h"
#include "engine/tokenizer/tokenizer.h"

namespace blurr {

struct EngineOptions {
  // Exactly one source of weights: a checkpoint directory, or a synthetic preset + seed
  // (deterministic weights generated in memory, with the bundled tokenizer and synthetic norm stats).
  std::string checkpoint_dir;
  std::string synthetic_preset;
  uint64_t synthetic_seed = 0;
  CheckpointLoadOptions load;
  Device device = Device::Cpu();
  // Which weight precisions to load on a GPU (one model replica each; an episode runs on the one
  // its resolved precision names). Empty: {kBf16}. The CPU reference always runs FP32.
  std::vector<Precision> precisions;
};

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
  static absl::StatusOr<std::unique_ptr<Engine>> Create(const EngineOptions& options);

  const Pi0Config& config() const { return config_; }
  const std::string& model_identity() const { return identity_; }
  // The first replica's backend and model (the only ones on the CPU).
  Backend& backend() const { return *replicas_.front()->backend; }
  Pi0Model& model() const { return *replicas_.front()->model; }
  // Precisions with a loaded replica.
  std::vector<Precision> loaded_precisions() const;
  // Device bytes in use / at peak over every replica.
  BackendMemoryStats MemoryStats() const;
  const Tokenizer& tokenizer() const { return *tokenizer_; }
  const std::optional<NormStats>& norm_stats() const { return norm_stats_; }
  int robot_state_dim() const { return robot_state_dim_; }
  int robot_action_dim() const { return robot_action_dim_; }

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

 private:
  Engine() = default;

  EngineOptions options_;
  Pi0Config config_;
  std::string identity_;
  std::optional<Checkpoint> checkpoint_;  // keeps the mapped files alive
  HostWeights synthetic_weights_;
  std::unique_ptr<Tokenizer> tokenizer_;
  std::optional<NormStats> norm_stats_;
  int robot_state_dim_ = 0;
  int robot_action_dim_ = 0;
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
