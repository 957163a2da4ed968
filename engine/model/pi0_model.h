// Pi0Model: the pi0 forward pass, written once against the Backend interface.
//
//   vision   SigLIP over each camera image → projector → image tokens [256 per image, C]
//   prefix   Gemma-2B over [images; text] → per-layer K/V in the KV cache (text embedded once per
//            episode, on the host, from the host-resident embedding table)
//   denoise  N Euler steps: the action expert over the suffix [state; H actions] attends to
//            [prefix K/V | suffix K/V] → action_out_proj → v_t; x ← x + dt·v_t
//
// Layout of the KV cache of one layer (rows = tokens):  [ prefix P | state 1 | actions H ]
// With InstructionCache::kOn the prefix is [ text | images ] and the text rows come from the episode.
//
// Batched Acts (ActBatch, design.md section 6): B episodes run as one pass. GEMMs and norms run over
// the stacked rows of all B; each episode's K/V goes to its own region of the KV cache
//   [ prefix P_0 | state | actions ][ prefix P_1 | state | actions ] ...
// (one SplitQkvRopeScatter per segment and layer) and its queries attend only to that region (one
// AttentionBatch per layer, a problem or two per episode). The stacked suffix is
// [ B state rows | B·H action rows ], so the flow heads run stacked too. With B = 1 this is exactly
// the single Act's layout and op sequence.
//
// Threading: Create(), ReserveBatch() and PrepareEpisode() / Act() / ActBatch() must not run
// concurrently with each other on the same model (they share one activation arena); episodes are
// plain values owned by the caller.
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/types/span.h"
#include "engine/backend/backend.h"
#include "engine/model/flops.h"
#include "engine/model/inference_options.h"
#include "engine/model/pi0_config.h"
#include "engine/model/weight_table.h"

namespace blurr {

// Weights of one SigLIP block on the backend.  D = vision width, F = vision MLP dim.
struct VisionLayerWeights {
  Tensor ln1_w, ln1_b;  // (D)
  Tensor qkv_w;         // (3D, D)  rows q | k | v
  Tensor qkv_b;         // (3D)
  Tensor o_w, o_b;      // (D, D), (D)
  Tensor ln2_w, ln2_b;  // (D)
  Tensor fc1_w, fc1_b;  // (F, D), (F)
  Tensor fc2_w, fc2_b;  // (D, F), (D)
};

// Weights of one Gemma block on the backend.  C = width, F = MLP dim.
struct GemmaLayerWeights {
  Tensor attn_norm;  // (C) offset form: the gain is 1 + w
  Tensor qkv_w;      // ((NH + 2·NKV)·HD, C)  rows q | k | v
  Tensor o_w;        // (C, NH·HD)
  Tensor ffw_norm;   // (C)
  Tensor gate_up_w;  // (2F, C)  rows gate | up
  Tensor down_w;     // (C, F)
};

// Every weight on the backend, carved out of one allocation. E = expert width, A = action dim.
struct Pi0Weights {
  Tensor patch_w;    // (D, 3, p, p)
  Tensor patch_b;    // (D)
  Tensor pos_emb;    // (T, D)
  std::vector<VisionLayerWeights> vision;
  Tensor post_ln_w, post_ln_b;  // (D)
  Tensor proj_w, proj_b;        // (C, D), (C)
  std::vector<GemmaLayerWeights> llm;
  Tensor llm_final_norm;  // (C) unused at inference (no consumer of prefix outputs); kept for dumps
  std::vector<GemmaLayerWeights> expert;
  Tensor expert_final_norm;  // (E)
  Tensor state_w, state_b;                // (E, A), (E)
  Tensor action_in_w, action_in_b;        // (E, A), (E)
  Tensor action_time_a_w;                 // (E, E)  action_time_mlp_in columns [0, E): the action half
  Tensor action_time_t_w;                 // (E, E)  columns [E, 2E): the time half
  Tensor action_time_in_b;                // (E)
  Tensor action_time_out_w, action_time_out_b;  // (E, E), (E)
  Tensor action_out_w, action_out_b;      // (A, E), (A)
};

// One camera slot of an Act. rgb == nullptr: the camera is absent.
struct CameraInput {
  const uint8_t* rgb = nullptr;  // height × width × 3, row-major
  int width = 0;
  int height = 0;
  bool valid = true;  // false: present but masked (its tokens are ignored, as openpi's image_mask)
};

struct ActRequest {
  std::vector<CameraInput> cameras;  // exactly config.max_cameras() slots, in config order
  absl::Span<const float> state;     // normalized, zero-padded: A values
  absl::Span<const float> noise;     // x at t = 1: H·A values, row-major
};

// Seconds per stage, measured on the host around backend synchronisation points.
struct ActTimings {
  double preprocess = 0;  // image upload + resize-with-pad
  double vision = 0;
  double prefix = 0;
  double denoise = 0;
  double postprocess = 0;  // copy of the chunk to the host
  double total = 0;
};

// How the model pass of an Act used CUDA graphs (graphs option on): every stage replayed a recorded
// graph, or some stage ran eagerly the first time its shape key was seen (kEager: not recorded, as a
// batch key on its first use; kRecorded: run eagerly, then recorded). The slow passes of a serving
// run are the kEager and kRecorded ones.
enum class GraphUse : uint8_t { kOff, kReplayed, kEager, kRecorded };
absl::string_view GraphUseName(GraphUse use);  // "off", "replayed", "eager", "recorded"

struct ActResult {
  std::vector<float> actions;  // H × A, normalized space
  ActTimings timings;
  FlopCount flops;
  ActWork work;
  // FLOPs of the whole model pass this Act ran in: every episode's of its batch (its own alone).
  double pass_flops = 0;
  // Kernel launches of the CUDA graphs this Act replayed (or recorded, on a stage's first run);
  // -1 with graphs off or when the backend cannot count them.
  int64_t graph_kernels = -1;
  GraphUse graph_use = GraphUse::kOff;
  // The episode's caches (instruction K/V, text embeddings, time projections) and its layout
  // inputs (positions, kv_len, key_valid, flow times) were still in the arena from this episode's
  // previous Act with the same camera layout, so none was copied.
  bool episode_caches_resident = false;
};

// What an episode caches on the model's backend (design.md section 5): built once by
// PrepareEpisode, read by every Act. Move-only in spirit; copies share the device tensors.
struct Pi0Episode {
  InferenceOptions options;
  ExactShortcuts shortcuts;
  std::vector<int32_t> token_ids;  // max_token_len slots
  std::vector<uint8_t> token_mask;
  int num_text_tokens = 0;  // text rows in the prefix (valid only when compacted)
  Tensor text_embed;        // (num_text_tokens, C): embedding·√C (padding rows included if not compacted)
  std::vector<float> times;  // t_k fed at each step (fp32 accumulation of dt = −1/N from t = 1)
  Tensor time_proj;          // (N, E): time_emb(t_k)·W_τᵀ + b, when precomputed
  Tensor instruction_kv;     // (L, 2, num_text_tokens, NKV·HD) with InstructionCache::kOn
  double prepare_flops = 0;
  // Unique per PrepareEpisode in the process (never 0): tells the arena whose caches it holds.
  uint64_t serial = 0;
  size_t device_bytes() const;
};

class Pi0Model {
 public:
  // Uploads `weights` (canonical names, any float dtype) to `backend` in its activation dtype and
  // sizes the activation arena for the largest Act of `config`. The embedding table stays on the
  // host: `weights` must outlive the model (it may view an mmapped file).
  static absl::StatusOr<std::unique_ptr<Pi0Model>> Create(const Pi0Config& config, const HostWeights& weights,
                                                          Backend* backend);

  const Pi0Config& config() const { return config_; }
  const Pi0Weights& weights() const { return w_; }
  Backend* backend() const { return backend_; }
  size_t weight_bytes() const { return weight_bytes_; }
  size_t arena_bytes() const { return arena_bytes_; }

  // Builds the per-episode caches for a tokenized instruction (max_token_len ids and mask).
  absl::StatusOr<Pi0Episode> PrepareEpisode(absl::Span<const int32_t> token_ids,
                                            absl::Span<const uint8_t> token_mask, const InferenceOptions& options,
                                            const ExactShortcuts& shortcuts = {});

  // One Act: returns the H × A chunk (normalized space) for the observation.
  absl::StatusOr<ActResult> Act(const Pi0Episode& episode, const ActRequest& request);

  // Room for ActBatch over up to `max_batch` episodes: when the arena holds fewer, it is allocated
  // again for that many (its recorded graphs go with it). The arena grows about linearly with it.
  absl::Status ReserveBatch(int max_batch);
  int batch_capacity() const { return batch_capacity_; }

  // The Acts of several episodes in one pass (see the top of this file). All of them need equal
  // options and shortcuts, and at most batch_capacity() of them. Result i is episode i's chunk:
  // what Act would return, up to the order of sums in a GPU's stacked GEMMs; its timings are the
  // whole batch's. A bad request fails the whole call (INVALID_ARGUMENT naming its entry): callers
  // that must isolate robots validate first (Engine::ActBatch does). Under PrefixReuse::kNone the
  // joint pass runs one episode at a time.
  absl::StatusOr<std::vector<ActResult>> ActBatch(absl::Span<const Pi0Episode* const> episodes,
                                                  absl::Span<const ActRequest> requests);

  // Debug hooks, valid after an Act (after a batch: of the episode that ran first, whose cache
  // region starts at row 0): the prefix K/V of `layer` (rows [0, P) of the cache) and the
  // projected image tokens (N·T, C) of the last Act. Copies to host F32.
  absl::StatusOr<Tensor> DebugPrefixKv(int layer, int which /*0 = K, 1 = V*/) const;
  absl::StatusOr<Tensor> DebugImageTokens() const;

 private:
  struct Arena;
  struct Segment;

  Pi0Model(const Pi0Config& config, Backend* backend, const Tensor& embedding)
      : config_(config), backend_(backend), embedding_(embedding) {}

  // Rows of the joint q / attn buffers [q_row0, +q_rows) attending to the KV-cache rows
  // [key_row0, +key_rows) of the layer (one episode's region, or its first key_rows).
  struct AttentionCall {
    int q_row0 = 0;
    int q_rows = 0;
    int key_row0 = 0;
    int key_rows = 0;
  };

  absl::Status UploadWeights(const HostWeights& weights);
  // Sizes the arena for batches of up to `batch` episodes (1: the single Act).
  absl::Status AllocateArena(int batch);

  // Uploads and resizes the images of `slots` of `request` into arena images [image0, +slots)
  // (outside any graph).
  absl::Status PreprocessImages(absl::Span<const int> slots, const ActRequest& request, int image0);
  // SigLIP + projector over the first n preprocessed images → out_rows (n·T, C).
  absl::Status RunVision(int64_t n, AttentionImpl impl, const Tensor& out_rows);
  // Runs `body` directly, or (use_graph) replays the graph recorded for `key`; a key's first run
  // runs `body` eagerly and then, if `record`, records it (not replayed: the eager run was this
  // Act's). With a graph its kernel launches are added to *graph_kernels (which turns -1 if they
  // are unknown, or when the stage ran eagerly), and *use is raised to what the stage did
  // (replayed < eager < recorded).
  absl::Status RunStage(const std::string& key, bool use_graph, bool record, const std::function<absl::Status()>& body,
                        int64_t* graph_kernels, GraphUse* use);
  // One Gemma layer over up to two segments; `attention` lists the attention calls, whose queries
  // are rows of the segments (both segments share them in the joint pass of spec 2.5).
  // `final_norm`: the norm after the suffix's last layer (the expert's final norm), which a fused
  // last layer leaves in the suffix's h (normed_layer_ then reads the depth).
  absl::Status RunLayer(int layer, Segment* prefix, Segment* suffix, absl::Span<const AttentionCall> attention,
                        AttentionImpl impl, const Tensor& final_norm = Tensor());
  // The segment and layer whose attention norm the last RunLayer left in the segment's h
  // (DecoderLayerOp::next_attn_norm), which that layer then reads (h_ready); null / -1 when none.
  const Segment* normed_segment_ = nullptr;
  int normed_layer_ = -1;
  // The flow heads of `batch` episodes' action rows x_out_rows [batch·H, E] at `step`.
  absl::Status DenoiseStepHeads(const Pi0Episode& episode, int step, int batch, const Tensor& x_out_rows);

  Pi0Config config_;
  Backend* backend_;
  Tensor embedding_;  // host (V, C), on-disk dtype
  Pi0Weights w_;
  size_t weight_bytes_ = 0;
  size_t arena_bytes_ = 0;
  int batch_capacity_ = 1;
  std::shared_ptr<Arena> arena_;
  // What of an episode the arena still holds from the last Act (empty: nothing known). An Act of
  // the same episode with the same layout skips the cache and layout copies; any other Act or a
  // PrepareEpisode with the instruction cache (both write those rows) clears it first.
  std::string resident_caches_;
  int last_prefix_rows_ = 0;
  int last_image_rows_ = 0;
  int last_image_row0_ = 0;
};

}  // namespace blurr
