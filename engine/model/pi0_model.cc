#include "engine/model/pi0_model.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <tuple>
#include <utility>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

constexpr size_t kAlign = 256;
constexpr int kMaxSteps = 50;  // InferenceOptions::Validate bounds num_steps to 1..50

size_t AlignUp(size_t n) { return (n + kAlign - 1) / kAlign * kAlign; }

// Hands out tensors from one storage: Plan() every tensor first, then Allocate(), then Bind().
class Carver {
 public:
  void Plan(Tensor* slot, DType dtype, Shape shape) {
    const size_t bytes = static_cast<size_t>(ShapeNumel(shape)) * DTypeSize(dtype);
    items_.push_back({slot, dtype, std::move(shape), offset_});
    offset_ += AlignUp(bytes);
  }
  size_t bytes() const { return offset_; }
  absl::Status Bind(Backend* backend) {
    BLURR_ASSIGN_OR_RETURN(std::shared_ptr<Storage> storage, backend->AllocateStorage(offset_));
    for (Item& item : items_) {
      BLURR_ASSIGN_OR_RETURN(*item.slot, Tensor::FromStorage(storage, item.offset, item.dtype, item.shape));
    }
    storage_ = std::move(storage);
    return absl::OkStatus();
  }
  const std::shared_ptr<Storage>& storage() const { return storage_; }

 private:
  struct Item {
    Tensor* slot;
    DType dtype;
    Shape shape;
    size_t offset;
  };
  std::vector<Item> items_;
  size_t offset_ = 0;
  std::shared_ptr<Storage> storage_;
};

absl::StatusOr<Tensor> GetWeight(const HostWeights& weights, const std::string& name, const Shape& shape) {
  auto it = weights.find(name);
  if (it == weights.end()) return absl::NotFoundError(absl::StrCat("missing weight ", name));
  if (it->second.shape() != shape) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": expected ", ShapeToString(shape), ", got ",
                                                   ShapeToString(it->second.shape())));
  }
  return it->second;
}

double Seconds(std::chrono::steady_clock::time_point a, std::chrono::steady_clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

// A view of shape {rows, 0}: the (absent) query output of a K/V-only projection.
Tensor EmptyRows(const Tensor& like, int64_t rows) {
  auto t = Tensor::FromStorage(like.storage(), like.byte_offset(), like.dtype(), {rows, 0});
  return *std::move(t);
}

}  // namespace

size_t Pi0Episode::device_bytes() const {
  size_t n = 0;
  for (const Tensor* t : {&text_embed, &time_proj, &instruction_kv}) {
    if (t->defined()) n += t->nbytes();
  }
  return n;
}

// Activation arena: every buffer an Act touches, sized for the largest batch of the largest Act
// (Create: one Act; ReserveBatch: more). Row counts below are for one episode; a batch arena has
// `batch` times as many (the camera upload buffers excepted: the episodes of a batch reuse them in
// stream order).
struct Pi0Model::Arena {
  Carver carver;
  // vision (N images × T tokens)
  Tensor images;                 // f32 (N, 3, S, S)
  Tensor vx, vh, vq, vk, vv, va;  // (N·T, D)
  Tensor vqkv;                   // (N·T, 3D)
  Tensor vmlp;                   // (N·T, Fv)
  Tensor vision_kv_len;          // i32 (T), every entry T
  Tensor black;                  // u8 (1, 1, 3): the image of an absent camera
  Tensor vout;                   // (N·T, C) image tokens of a batch (batch arenas only), then spread into prefix_embed
  Tensor zero_text;              // (max_token_len, C) zeros: a batch's text padding rows (batch arenas only)
  // Camera uploads: u8 (N, kRawImageBytes), one row per camera slot, so an Act allocates nothing
  // for images up to that size; a larger image gets its slot's own buffer once (raw_large), kept
  // and reused by later Acts.
  Tensor raw_rgb;
  std::vector<std::shared_ptr<Storage>> raw_large;
  // prefix (P rows)
  Tensor prefix_embed;  // (P, C) image tokens and text embeddings in KV-cache row order, kept across steps
  Tensor px, ph;        // (P, C)  the prefix query rows (rows in the order of the joint q buffer)
  Tensor pqkv;          // (P, qkv)
  Tensor pmlp;          // (P, 2F)
  Tensor pact;          // (P, F)
  Tensor prefix_pos;    // i32 (P)
  Tensor prefix_rope;   // u8 (P, RopeTableBytes(HD)): RoPE's rotations at prefix_pos, once per Act
  Tensor prefix_cache_rows;  // i32 (P): a batch's prefix query rows → their KV-cache rows (batch arenas only)
  // joint attention over [prefix | suffix]
  Tensor q, attn;                        // (P + S, NH·HD)
  std::vector<Tensor> k_cache, v_cache;  // per layer (P + S, NKV·HD)
  Tensor kv_len;                         // i32 (P + S)
  Tensor key_valid;                      // u8 (P + S)
  // suffix (S rows: state, then H actions)
  Tensor sx, sh;    // (S, E)
  Tensor sqkv;      // (S, qkv_e)
  Tensor smlp;      // (S, 2Fe)
  Tensor sact;      // (S, Fe)
  Tensor suffix_pos;  // i32 (S)
  Tensor suffix_rope;  // u8 (S, RopeTableBytes(HD)): at suffix_pos, once per Act for all steps
  Tensor suffix_cache_rows;  // i32 (S): a batch's suffix rows → their KV-cache rows (batch arenas only)
  // heads
  Tensor state;   // f32 (1, A)
  Tensor x_t;     // f32 (H, A)
  Tensor v_t;     // f32 (H, A)
  Tensor a_emb;   // (H, E)
  Tensor h1;      // (H, E)
  Tensor t_emb;   // (H, E) time embedding rows (time projection not precomputed)
  Tensor t_times;    // f32 (50, H): t_k repeated over the H rows, per step (time projection not precomputed)
  Tensor time_proj;  // (50, E): the episode's precomputed time projections, copied in per Act
  // Stage graphs by shape key (graphs option), captured on first use; a batch's on its key's second
  // use (batches of varied instructions seldom repeat a key), at most kMaxBatchGraphKeys keys.
  absl::flat_hash_map<std::string, std::unique_ptr<CapturedGraph>> graphs;
  absl::flat_hash_map<std::string, int> batch_key_uses;
  int batch_graph_keys = 0;
};

struct Pi0Model::Segment {
  const GemmaLayerWeights* layers = nullptr;  // one per layer
  const GemmaConfig* cfg = nullptr;
  Tensor x, h, qkv, mlp, act;  // T rows each (every episode's, stacked); x is the residual stream
  Tensor positions;            // i32 (T), or their RopeTable (u8)
  int q_row0 = 0;              // first row in the joint q / attn buffers (which hold x's rows in order)
  int kv_only_from_layer = 1 << 30;  // layers >= this only project K/V (outputs unused)
  // Where x's K/V rows go in the cache. One episode: rows [cache_row0, +T), consecutive. A batch:
  // cache_rows, i32 (T), each row's own cache row (its episode's region; SplitQkvRopeScatter).
  int cache_row0 = 0;
  Tensor cache_rows;
  int64_t rows() const { return x.dim(0); }
  bool batched() const { return cache_rows.defined(); }
};

absl::StatusOr<std::unique_ptr<Pi0Model>> Pi0Model::Create(const Pi0Config& config, const HostWeights& weights,
                                                           Backend* backend) {
  BLURR_RETURN_IF_ERROR(config.Validate());
  if (backend == nullptr) return absl::InvalidArgumentError("Pi0Model::Create: backend is null");
  BLURR_ASSIGN_OR_RETURN(Tensor embedding,
                         GetWeight(weights, kEmbeddingName, {config.vocab_size, config.llm.width}));
  if (!embedding.device().is_cpu()) {
    return absl::InvalidArgumentError("the token embedding table must be a host tensor");
  }
  std::unique_ptr<Pi0Model> model(new Pi0Model(config, backend, embedding));
  BLURR_RETURN_IF_ERROR(model->UploadWeights(weights));
  BLURR_RETURN_IF_ERROR(model->AllocateArena(1));
  return model;
}

absl::Status Pi0Model::UploadWeights(const HostWeights& host) {
  const Pi0Config& c = config_;
  const VisionConfig& vc = c.vision;
  const DType dt = backend_->activation_dtype();
  const int64_t d = vc.width;
  const int64_t e = c.expert.width;
  const int64_t a = c.action_dim;
  Carver carver;
  // (device slot, host source, row offset within the slot) for every copy to make after Bind().
  struct Copy {
    Tensor* slot;
    Tensor src;
    int64_t row0;
  };
  std::vector<Copy> copies;
  auto plain = [&](Tensor* slot, const std::string& name, const Shape& shape) -> absl::Status {
    BLURR_ASSIGN_OR_RETURN(Tensor src, GetWeight(host, name, shape));
    carver.Plan(slot, dt, shape);
    copies.push_back({slot, src, -1});
    return absl::OkStatus();
  };
  // A fused tensor whose rows are the named tensors one after another.
  auto fused = [&](Tensor* slot, const std::vector<std::pair<std::string, Shape>>& parts) -> absl::Status {
    Shape shape = parts[0].second;
    shape[0] = 0;
    for (const auto& [name, part_shape] : parts) {
      BLURR_ASSIGN_OR_RETURN(Tensor src, GetWeight(host, name, part_shape));
      copies.push_back({slot, src, shape[0]});
      shape[0] += part_shape[0];
    }
    carver.Plan(slot, dt, shape);
    return absl::OkStatus();
  };

  const std::string vp = kVisionPrefix;
  BLURR_RETURN_IF_ERROR(plain(&w_.patch_w, vp + "embeddings.patch_embedding.weight",
                              {d, 3, vc.patch_size, vc.patch_size}));
  BLURR_RETURN_IF_ERROR(plain(&w_.patch_b, vp + "embeddings.patch_embedding.bias", {d}));
  BLURR_RETURN_IF_ERROR(plain(&w_.pos_emb, vp + "embeddings.position_embedding.weight", {vc.num_tokens(), d}));
  w_.vision.resize(vc.depth);
  for (int i = 0; i < vc.depth; ++i) {
    VisionLayerWeights& l = w_.vision[i];
    const std::string p = absl::StrCat(vp, "encoder.layers.", i, ".");
    const std::string sa = p + "self_attn.";
    BLURR_RETURN_IF_ERROR(plain(&l.ln1_w, p + "layer_norm1.weight", {d}));
    BLURR_RETURN_IF_ERROR(plain(&l.ln1_b, p + "layer_norm1.bias", {d}));
    BLURR_RETURN_IF_ERROR(fused(&l.qkv_w, {{sa + "q_proj.weight", {d, d}},
                                           {sa + "k_proj.weight", {d, d}},
                                           {sa + "v_proj.weight", {d, d}}}));
    BLURR_RETURN_IF_ERROR(
        fused(&l.qkv_b, {{sa + "q_proj.bias", {d}}, {sa + "k_proj.bias", {d}}, {sa + "v_proj.bias", {d}}}));
    BLURR_RETURN_IF_ERROR(plain(&l.o_w, sa + "out_proj.weight", {d, d}));
    BLURR_RETURN_IF_ERROR(plain(&l.o_b, sa + "out_proj.bias", {d}));
    BLURR_RETURN_IF_ERROR(plain(&l.ln2_w, p + "layer_norm2.weight", {d}));
    BLURR_RETURN_IF_ERROR(plain(&l.ln2_b, p + "layer_norm2.bias", {d}));
    BLURR_RETURN_IF_ERROR(plain(&l.fc1_w, p + "mlp.fc1.weight", {vc.mlp_dim, d}));
    BLURR_RETURN_IF_ERROR(plain(&l.fc1_b, p + "mlp.fc1.bias", {vc.mlp_dim}));
    BLURR_RETURN_IF_ERROR(plain(&l.fc2_w, p + "mlp.fc2.weight", {d, vc.mlp_dim}));
    BLURR_RETURN_IF_ERROR(plain(&l.fc2_b, p + "mlp.fc2.bias", {d}));
  }
  BLURR_RETURN_IF_ERROR(plain(&w_.post_ln_w, vp + "post_layernorm.weight", {d}));
  BLURR_RETURN_IF_ERROR(plain(&w_.post_ln_b, vp + "post_layernorm.bias", {d}));
  BLURR_RETURN_IF_ERROR(plain(&w_.proj_w, std::string(kProjectorPrefix) + "weight", {c.llm.width, d}));
  BLURR_RETURN_IF_ERROR(plain(&w_.proj_b, std::string(kProjectorPrefix) + "bias", {c.llm.width}));

  auto gemma = [&](const std::string& prefix, const GemmaConfig& g, std::vector<GemmaLayerWeights>& layers,
                   Tensor* final_norm) -> absl::Status {
    const int64_t w = g.width;
    layers.resize(g.depth);
    for (int i = 0; i < g.depth; ++i) {
      GemmaLayerWeights& l = layers[i];
      const std::string p = absl::StrCat(prefix, "layers.", i, ".");
      BLURR_RETURN_IF_ERROR(plain(&l.attn_norm, p + "input_layernorm.weight", {w}));
      BLURR_RETURN_IF_ERROR(fused(&l.qkv_w, {{p + "self_attn.q_proj.weight", {g.q_dim(), w}},
                                             {p + "self_attn.k_proj.weight", {g.kv_dim(), w}},
                                             {p + "self_attn.v_proj.weight", {g.kv_dim(), w}}}));
      BLURR_RETURN_IF_ERROR(plain(&l.o_w, p + "self_attn.o_proj.weight", {w, g.q_dim()}));
      BLURR_RETURN_IF_ERROR(plain(&l.ffw_norm, p + "post_attention_layernorm.weight", {w}));
      BLURR_RETURN_IF_ERROR(fused(&l.gate_up_w, {{p + "mlp.gate_proj.weight", {g.mlp_dim, w}},
                                                 {p + "mlp.up_proj.weight", {g.mlp_dim, w}}}));
      BLURR_RETURN_IF_ERROR(plain(&l.down_w, p + "mlp.down_proj.weight", {w, g.mlp_dim}));
    }
    return plain(final_norm, prefix + "norm.weight", {w});
  };
  BLURR_RETURN_IF_ERROR(gemma(kLlmPrefix, c.llm, w_.llm, &w_.llm_final_norm));
  BLURR_RETURN_IF_ERROR(gemma(kExpertPrefix, c.expert, w_.expert, &w_.expert_final_norm));

  BLURR_RETURN_IF_ERROR(plain(&w_.state_w, "state_proj.weight", {e, a}));
  BLURR_RETURN_IF_ERROR(plain(&w_.state_b, "state_proj.bias", {e}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_in_w, "action_in_proj.weight", {e, a}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_in_b, "action_in_proj.bias", {e}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_time_in_b, "action_time_mlp_in.bias", {e}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_time_out_w, "action_time_mlp_out.weight", {e, e}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_time_out_b, "action_time_mlp_out.bias", {e}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_out_w, "action_out_proj.weight", {a, e}));
  BLURR_RETURN_IF_ERROR(plain(&w_.action_out_b, "action_out_proj.bias", {a}));

  // action_time_mlp_in.weight (E, 2E) acts on concat([action_emb, time_emb]): split its columns
  // into the action half and the time half (spec 2.7), so the time half can be precomputed.
  BLURR_ASSIGN_OR_RETURN(Tensor time_in, GetWeight(host, "action_time_mlp_in.weight", {e, 2 * e}));
  BLURR_ASSIGN_OR_RETURN(Tensor time_in_f32, Tensor::Host(DType::kF32, {e, 2 * e}));
  ConvertToFloat(time_in.dtype(), time_in.raw(), time_in_f32.data<float>(), static_cast<size_t>(2 * e * e));
  BLURR_ASSIGN_OR_RETURN(Tensor half_a, Tensor::Host(DType::kF32, {e, e}));
  BLURR_ASSIGN_OR_RETURN(Tensor half_t, Tensor::Host(DType::kF32, {e, e}));
  for (int64_t r = 0; r < e; ++r) {
    const float* row = time_in_f32.data<float>() + r * 2 * e;
    std::copy(row, row + e, half_a.data<float>() + r * e);
    std::copy(row + e, row + 2 * e, half_t.data<float>() + r * e);
  }
  carver.Plan(&w_.action_time_a_w, dt, {e, e});
  carver.Plan(&w_.action_time_t_w, dt, {e, e});
  copies.push_back({&w_.action_time_a_w, half_a, -1});
  copies.push_back({&w_.action_time_t_w, half_t, -1});

  BLURR_RETURN_IF_ERROR(carver.Bind(backend_));
  for (const Copy& copy : copies) {
    const Tensor dst = copy.row0 < 0 ? *copy.slot : copy.slot->Slice(copy.row0, copy.row0 + copy.src.dim(0));
    BLURR_RETURN_IF_ERROR(backend_->CopyFromHost(copy.src, dst));
  }
  weight_bytes_ = carver.bytes();
  return backend_->Synchronize();
}

// Bytes of one camera's upload buffer in the arena: a 1280×1024 RGB image (robot cameras are
// 640×480 to 1280×1024; SimplerEnv renders 640×512).
constexpr int64_t kRawImageBytes = int64_t{1280} * 1024 * 3;

absl::Status Pi0Model::AllocateArena(int batch) {
  const Pi0Config& c = config_;
  const VisionConfig& vc = c.vision;
  const DType dt = backend_->activation_dtype();
  auto arena = std::make_shared<Arena>();
  Arena& ar = *arena;
  Carver& cv = ar.carver;
  const int64_t nb = batch;
  const int64_t n = nb * c.max_cameras();
  const int64_t nt = n * vc.num_tokens();
  const int64_t d = vc.width;
  cv.Plan(&ar.images, DType::kF32, {n, 3, vc.image_size, vc.image_size});
  for (Tensor* t : {&ar.vx, &ar.vh, &ar.vq, &ar.vk, &ar.vv, &ar.va}) cv.Plan(t, dt, {nt, d});
  cv.Plan(&ar.vqkv, dt, {nt, 3 * d});
  cv.Plan(&ar.vmlp, dt, {nt, vc.mlp_dim});
  cv.Plan(&ar.vision_kv_len, DType::kI32, {vc.num_tokens()});
  cv.Plan(&ar.black, DType::kU8, {1, 1, 3});
  cv.Plan(&ar.raw_rgb, DType::kU8, {c.max_cameras(), kRawImageBytes});
  ar.raw_large.resize(c.max_cameras());
  if (nb > 1) {
    cv.Plan(&ar.vout, dt, {nt, c.llm.width});
    cv.Plan(&ar.zero_text, dt, {c.max_token_len, c.llm.width});
  }

  const int64_t p = nb * c.max_prefix_len();
  const int64_t s = nb * c.suffix_len();
  const GemmaConfig& g = c.llm;
  const GemmaConfig& ge = c.expert;
  for (Tensor* t : {&ar.prefix_embed, &ar.px, &ar.ph}) cv.Plan(t, dt, {p, g.width});
  cv.Plan(&ar.pqkv, dt, {p, g.qkv_dim()});
  cv.Plan(&ar.pmlp, dt, {p, 2 * g.mlp_dim});
  cv.Plan(&ar.pact, dt, {p, g.mlp_dim});
  cv.Plan(&ar.prefix_pos, DType::kI32, {p});
  cv.Plan(&ar.prefix_rope, DType::kU8, {p, Backend::RopeTableBytes(g.head_dim)});
  // The joint q / attn buffers hold the prefix query rows then the suffix rows: fewer than the
  // P + S of every episode's cache region.
  cv.Plan(&ar.q, dt, {p + s, g.q_dim()});
  cv.Plan(&ar.attn, dt, {p + s, g.q_dim()});
  ar.k_cache.resize(g.depth);
  ar.v_cache.resize(g.depth);
  for (int l = 0; l < g.depth; ++l) {
    cv.Plan(&ar.k_cache[l], dt, {p + s, g.kv_dim()});
    cv.Plan(&ar.v_cache[l], dt, {p + s, g.kv_dim()});
  }
  cv.Plan(&ar.kv_len, DType::kI32, {p + s});
  cv.Plan(&ar.key_valid, DType::kU8, {p + s});
  for (Tensor* t : {&ar.sx, &ar.sh}) cv.Plan(t, dt, {s, ge.width});
  cv.Plan(&ar.sqkv, dt, {s, ge.qkv_dim()});
  cv.Plan(&ar.smlp, dt, {s, 2 * ge.mlp_dim});
  cv.Plan(&ar.sact, dt, {s, ge.mlp_dim});
  cv.Plan(&ar.suffix_pos, DType::kI32, {s});
  cv.Plan(&ar.suffix_rope, DType::kU8, {s, Backend::RopeTableBytes(ge.head_dim)});
  if (nb > 1) {
    cv.Plan(&ar.prefix_cache_rows, DType::kI32, {p});
    cv.Plan(&ar.suffix_cache_rows, DType::kI32, {s});
  }
  const int64_t h = nb * c.action_horizon;
  cv.Plan(&ar.state, DType::kF32, {nb, c.action_dim});
  cv.Plan(&ar.x_t, DType::kF32, {h, c.action_dim});
  cv.Plan(&ar.v_t, DType::kF32, {h, c.action_dim});
  for (Tensor* t : {&ar.a_emb, &ar.h1, &ar.t_emb}) cv.Plan(t, dt, {h, ge.width});
  cv.Plan(&ar.t_times, DType::kF32, {kMaxSteps, h});
  cv.Plan(&ar.time_proj, dt, {kMaxSteps, ge.width});
  BLURR_RETURN_IF_ERROR(cv.Bind(backend_));

  std::vector<int32_t> kv_len(vc.num_tokens(), vc.num_tokens());
  BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(kv_len.data(), ar.vision_kv_len));
  const uint8_t black[3] = {0, 0, 0};
  BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(black, ar.black));
  if (ar.zero_text.defined()) {
    BLURR_ASSIGN_OR_RETURN(Tensor zeros, Tensor::Host(DType::kF32, ar.zero_text.shape()));
    std::fill_n(zeros.data<float>(), zeros.numel(), 0.0f);
    BLURR_RETURN_IF_ERROR(backend_->CopyFromHost(zeros, ar.zero_text));
  }
  arena_bytes_ = cv.bytes();
  arena_ = std::move(arena);
  batch_capacity_ = batch;
  return backend_->Synchronize();
}

absl::Status Pi0Model::ReserveBatch(int max_batch) {
  if (max_batch < 1) return absl::InvalidArgumentError(absl::StrCat("max_batch must be at least 1, got ", max_batch));
  if (max_batch <= batch_capacity_) return absl::OkStatus();
  const int old = batch_capacity_;
  // The old arena goes first (with its graphs), so both never need to fit at once.
  resident_caches_.clear();
  arena_.reset();
  BLURR_RETURN_IF_ERROR(backend_->Synchronize());
  const absl::Status grown = AllocateArena(max_batch);
  if (grown.ok()) return grown;
  BLURR_RETURN_IF_ERROR(AllocateArena(old));
  return absl::ResourceExhaustedError(absl::StrCat("no room for an arena of ", max_batch, " Acts (",
                                                   grown.message(), "); the arena stays at ", old));
}

// Segments of at most this many rows (the action expert's suffix) run each pre-norm and the
// projection that consumes it as one op (RmsNormQkvRope with the q|k|v split and RoPE,
// RmsNormGemm with the MLP's gelu gate, GemmEpilogue::kGeluTanhGate): at few rows a projection streams its weights,
// and the fused forms save launches and round trips of [rows, width] activations. Longer segments
// (the prefix) keep the separate ops, whose intermediates a backend would otherwise need as
// scratch. Both forms compute the same function.
constexpr int64_t kFusedMaxRows = 64;

absl::Status Pi0Model::RunLayer(int layer, Segment* prefix, Segment* suffix, absl::Span<const AttentionCall> attention,
                                AttentionImpl impl, const Tensor& final_norm) {
  Arena& ar = *arena_;
  const GemmaConfig& g = config_.llm;  // heads and head dim are shared by both experts
  const float scale = 1.0f / std::sqrt(static_cast<float>(g.head_dim));
  auto call_mask = [&ar](const AttentionCall& call) {
    return AttentionMask{ar.kv_len.Slice(call.q_row0, call.q_row0 + call.q_rows),
                         ar.key_valid.Slice(call.key_row0, call.key_row0 + call.key_rows)};
  };
  // The segment whose h already holds this layer's attention norm (the layer before left it).
  const Segment* carried = normed_layer_ == layer ? normed_segment_ : nullptr;
  normed_segment_ = nullptr;
  normed_layer_ = -1;
  const bool h_ready = carried != nullptr && carried == suffix;
  // One small segment of one episode whose rows are exactly the queries (the action expert's
  // suffix in the denoise): the whole layer is one backend op, which a backend may run as one kernel.
  if (prefix == nullptr && suffix != nullptr && suffix->rows() <= kFusedMaxRows && !suffix->batched() &&
      attention.size() == 1 && attention[0].q_row0 == suffix->q_row0 && attention[0].q_rows == suffix->rows() &&
      attention[0].key_row0 == 0 && layer < suffix->kv_only_from_layer) {
    const GemmaLayerWeights& w = suffix->layers[layer];
    const AttentionCall& call = attention[0];
    DecoderLayerOp op;
    op.attn_norm = w.attn_norm;
    op.qkv_w = w.qkv_w;
    op.o_w = w.o_w;
    op.ffw_norm = w.ffw_norm;
    op.gate_up_w = w.gate_up_w;
    op.down_w = w.down_w;
    op.eps = suffix->cfg->rms_norm_eps;
    op.num_heads = g.num_heads;
    op.num_kv_heads = g.num_kv_heads;
    op.head_dim = g.head_dim;
    op.max_wavelength = config_.rope_max_wavelength;
    op.scale = scale;
    op.attention = impl;
    op.x = suffix->x;
    op.positions = suffix->positions;
    op.k_cache = ar.k_cache[layer];
    op.v_cache = ar.v_cache[layer];
    op.cache_row0 = suffix->cache_row0;
    op.key_rows = call.key_rows;
    op.mask = call_mask(call);
    op.q = ar.q.Slice(call.q_row0, call.q_row0 + call.q_rows);
    op.attn = ar.attn.Slice(call.q_row0, call.q_row0 + call.q_rows);
    op.act = suffix->act;
    // The next layer's attention norm fused into this one's last residual add (h carries it).
    op.h = suffix->h;
    op.h_ready = h_ready;
    const bool next_fused = layer + 1 < suffix->cfg->depth && layer + 1 < suffix->kv_only_from_layer;
    const bool last = layer + 1 == suffix->cfg->depth && final_norm.defined();
    if (next_fused) op.next_attn_norm = suffix->layers[layer + 1].attn_norm;
    if (last) op.next_attn_norm = final_norm;
    BLURR_RETURN_IF_ERROR(backend_->DecoderLayer(op));
    if (next_fused || last) {
      normed_segment_ = suffix;
      normed_layer_ = layer + 1;
    }
    return absl::OkStatus();
  }
  for (Segment* seg : {prefix, suffix}) {
    if (seg == nullptr) continue;
    const GemmaLayerWeights& w = seg->layers[layer];
    // One episode may write its K/V straight from the fused projection; a batch's rows go to their
    // episodes' cache regions, scattered by the split of the stacked projection.
    const bool fused = seg->rows() <= kFusedMaxRows && !seg->batched();
    const float eps = seg->cfg->rms_norm_eps;
    const bool kv_only = layer >= seg->kv_only_from_layer;
    // Only K and V are consumed in a K/V-only layer: project with the k | v rows of the fused weight.
    const Tensor qkv_w = kv_only ? w.qkv_w.Slice(g.q_dim(), g.qkv_dim()) : w.qkv_w;
    const int heads = kv_only ? 0 : g.num_heads;
    const Tensor q_out = kv_only ? EmptyRows(ar.q, seg->rows()) : ar.q.Slice(seg->q_row0, seg->q_row0 + seg->rows());
    const int64_t c0 = seg->cache_row0;
    const Tensor k_out = ar.k_cache[layer].Slice(c0, c0 + seg->rows());  // one episode's
    const Tensor v_out = ar.v_cache[layer].Slice(c0, c0 + seg->rows());
    if (fused) {
      BLURR_RETURN_IF_ERROR(backend_->RmsNormQkvRope(seg->x, w.attn_norm, eps, qkv_w, seg->positions, heads,
                                                     g.num_kv_heads, g.head_dim, config_.rope_max_wavelength, q_out,
                                                     k_out, v_out));
      continue;
    }
    if (carried != seg) BLURR_RETURN_IF_ERROR(backend_->RmsNorm(seg->x, w.attn_norm, eps, seg->h));
    const Tensor qkv_all = seg->qkv.ReshapeOrDie({seg->rows(), g.qkv_dim()});
    BLURR_ASSIGN_OR_RETURN(const Tensor qkv, Tensor::FromStorage(qkv_all.storage(), qkv_all.byte_offset(),
                                                                 qkv_all.dtype(), {seg->rows(), qkv_w.dim(0)}));
    BLURR_RETURN_IF_ERROR(backend_->Gemm(seg->h, qkv_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, qkv));
    if (seg->batched()) {
      BLURR_RETURN_IF_ERROR(backend_->SplitQkvRopeScatter(qkv, seg->positions, heads, g.num_kv_heads, g.head_dim,
                                                          config_.rope_max_wavelength, q_out, ar.k_cache[layer],
                                                          ar.v_cache[layer], seg->cache_rows));
    } else {
      BLURR_RETURN_IF_ERROR(backend_->SplitQkvRope(qkv, seg->positions, heads, g.num_kv_heads, g.head_dim,
                                                   config_.rope_max_wavelength, q_out, k_out, v_out));
    }
  }
  // The attention calls (one or two per episode of a batch) as one AttentionBatch: one call runs as
  // Attention, several as the backend can.
  std::vector<Backend::AttentionProblem> problems;
  for (const AttentionCall& call : attention) {
    if (call.q_rows == 0) continue;
    problems.push_back({ar.q.Slice(call.q_row0, call.q_row0 + call.q_rows),
                        ar.k_cache[layer].Slice(call.key_row0, call.key_row0 + call.key_rows),
                        ar.v_cache[layer].Slice(call.key_row0, call.key_row0 + call.key_rows), call_mask(call),
                        ar.attn.Slice(call.q_row0, call.q_row0 + call.q_rows)});
  }
  BLURR_RETURN_IF_ERROR(backend_->AttentionBatch(problems, g.num_heads, g.num_kv_heads, g.head_dim, scale, impl));
  for (Segment* seg : {prefix, suffix}) {
    if (seg == nullptr || layer >= seg->kv_only_from_layer) continue;
    const GemmaLayerWeights& w = seg->layers[layer];
    const float eps = seg->cfg->rms_norm_eps;
    const Tensor attn = ar.attn.Slice(seg->q_row0, seg->q_row0 + seg->rows());
    if (seg->rows() <= kFusedMaxRows) {
      BLURR_RETURN_IF_ERROR(
          backend_->Gemm(attn, w.o_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, seg->x));
      BLURR_RETURN_IF_ERROR(
          backend_->RmsNormGemm(seg->x, w.ffw_norm, eps, w.gate_up_w, Tensor(), GemmEpilogue::kGeluTanhGate, seg->act));
      BLURR_RETURN_IF_ERROR(
          backend_->Gemm(seg->act, w.down_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, seg->x));
      continue;
    }
    // Longer segments (the prefix, a batch of robots): each residual projection with the norm after
    // it as one GemmResidualNorm. The down projection also leaves the next layer's attention norm
    // in h when this call runs one segment (the next layer then skips its RmsNorm).
    BLURR_RETURN_IF_ERROR(backend_->GemmResidualNorm(attn, w.o_w, Tensor(), seg->x, w.ffw_norm, Tensor(), eps, seg->h));
    BLURR_RETURN_IF_ERROR(
        backend_->Gemm(seg->h, w.gate_up_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, seg->mlp));
    BLURR_RETURN_IF_ERROR(backend_->GeluTanhGate(seg->mlp, seg->act));
    const bool carry = (prefix == nullptr || suffix == nullptr) && layer + 1 < seg->cfg->depth;
    const Tensor next_norm = carry ? seg->layers[layer + 1].attn_norm : Tensor();
    BLURR_RETURN_IF_ERROR(backend_->GemmResidualNorm(seg->act, w.down_w, Tensor(), seg->x, next_norm, Tensor(), eps,
                                                     carry ? seg->h : Tensor()));
    if (carry) {
      normed_segment_ = seg;
      normed_layer_ = layer + 1;
    }
  }
  return absl::OkStatus();
}

absl::Status Pi0Model::PreprocessImages(absl::Span<const int> slots, const ActRequest& request, int image0) {
  Arena& ar = *arena_;
  for (size_t i = 0; i < slots.size(); ++i) {
    const CameraInput& cam = request.cameras[slots[i]];
    const Tensor image = ar.images.Row(image0 + static_cast<int64_t>(i));
    if (cam.rgb == nullptr) {
      // An absent camera runs as a black image (openpi): a 1×1 black image resized to S×S.
      BLURR_RETURN_IF_ERROR(backend_->ResizeWithPad(ar.black, image));
      continue;
    }
    const int64_t bytes = int64_t{cam.height} * cam.width * 3;
    const Tensor slot = ar.raw_rgb.Row(static_cast<int64_t>(i));
    std::shared_ptr<Storage> storage = slot.storage();
    size_t offset = slot.byte_offset();
    if (bytes > kRawImageBytes) {
      std::shared_ptr<Storage>& large = ar.raw_large[i];
      if (large == nullptr || large->bytes() < static_cast<size_t>(bytes)) {
        BLURR_LOG(INFO) << "camera slot " << i << ": a " << cam.width << "x" << cam.height
                        << " image is larger than the arena's upload buffer; allocating " << bytes << " bytes for it";
        large.reset();  // the old buffer first (stream-ordered free)
        BLURR_ASSIGN_OR_RETURN(large, backend_->AllocateStorage(static_cast<size_t>(bytes)));
      }
      storage = large;
      offset = 0;
    }
    BLURR_ASSIGN_OR_RETURN(const Tensor raw,
                           Tensor::FromStorage(std::move(storage), offset, DType::kU8, {cam.height, cam.width, 3}));
    // The upload buffers are per camera position, not per episode: the next episode's upload into
    // this one is ordered after this resize on the backend's stream.
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(cam.rgb, raw));
    BLURR_RETURN_IF_ERROR(backend_->ResizeWithPad(raw, image));
  }
  return absl::OkStatus();
}

absl::Status Pi0Model::RunVision(int64_t n, AttentionImpl impl, const Tensor& out_rows) {
  Arena& ar = *arena_;
  const VisionConfig& vc = config_.vision;
  const int64_t t = vc.num_tokens();
  const Tensor x = ar.vx.Slice(0, n * t);
  const Tensor h = ar.vh.Slice(0, n * t);
  const Tensor qkv = ar.vqkv.Slice(0, n * t);
  const Tensor q = ar.vq.Slice(0, n * t);
  const Tensor k = ar.vk.Slice(0, n * t);
  const Tensor v = ar.vv.Slice(0, n * t);
  const Tensor attn = ar.va.Slice(0, n * t);
  const Tensor mlp = ar.vmlp.Slice(0, n * t);
  const float eps = vc.layer_norm_eps;
  const float scale = 1.0f / std::sqrt(static_cast<float>(vc.head_dim()));
  BLURR_RETURN_IF_ERROR(backend_->PatchEmbed(ar.images.Slice(0, n), w_.patch_w, w_.patch_b, w_.pos_emb, x));
  // h holds the first LayerNorm of each layer on entry: the layer before computed it with its fc2's
  // residual add (GemmResidualNorm), the first layer's comes here; the last layer's fc2 leaves the
  // post-LayerNorm.
  if (w_.vision.empty()) {
    BLURR_RETURN_IF_ERROR(backend_->LayerNorm(x, w_.post_ln_w, w_.post_ln_b, eps, h));
  } else {
    BLURR_RETURN_IF_ERROR(backend_->LayerNorm(x, w_.vision[0].ln1_w, w_.vision[0].ln1_b, eps, h));
  }
  for (size_t layer = 0; layer < w_.vision.size(); ++layer) {
    const VisionLayerWeights& l = w_.vision[layer];
    BLURR_RETURN_IF_ERROR(backend_->Gemm(h, l.qkv_w, l.qkv_b, GemmEpilogue::kNone, GemmOutput::kOverwrite, qkv));
    // Each image attends only to its own tokens: one problem per image, read from the projection
    // in place where the backend can (q, k, v are the split's workspace where it cannot).
    BLURR_RETURN_IF_ERROR(backend_->AttentionOfQkv(qkv, n, AttentionMask{ar.vision_kv_len, Tensor()}, vc.num_heads,
                                                   vc.num_heads, vc.head_dim(), scale, impl, q, k, v, attn));
    const bool last = layer + 1 == w_.vision.size();
    BLURR_RETURN_IF_ERROR(backend_->GemmResidualNorm(attn, l.o_w, l.o_b, x, l.ln2_w, l.ln2_b, eps, h));
    BLURR_RETURN_IF_ERROR(backend_->Gemm(h, l.fc1_w, l.fc1_b, GemmEpilogue::kGeluTanh, GemmOutput::kOverwrite, mlp));
    const Tensor& next_w = last ? w_.post_ln_w : w_.vision[layer + 1].ln1_w;
    const Tensor& next_b = last ? w_.post_ln_b : w_.vision[layer + 1].ln1_b;
    BLURR_RETURN_IF_ERROR(backend_->GemmResidualNorm(mlp, l.fc2_w, l.fc2_b, x, next_w, next_b, eps, h));
  }
  return backend_->Gemm(h, w_.proj_w, w_.proj_b, GemmEpilogue::kNone, GemmOutput::kOverwrite, out_rows);
}

absl::string_view GraphUseName(GraphUse use) {
  switch (use) {
    case GraphUse::kOff: return "off";
    case GraphUse::kReplayed: return "replayed";
    case GraphUse::kEager: return "eager";
    case GraphUse::kRecorded: return "recorded";
  }
  return "off";
}

absl::Status Pi0Model::RunStage(const std::string& key, bool use_graph, bool record,
                                const std::function<absl::Status()>& body, int64_t* graph_kernels, GraphUse* use) {
  if (!use_graph) return body();
  auto raise = [use](GraphUse to) {
    if (static_cast<int>(to) > static_cast<int>(*use)) *use = to;
  };
  auto count = [graph_kernels](const CapturedGraph& g) {
    const int64_t n = g.kernel_nodes();
    *graph_kernels = n < 0 || *graph_kernels < 0 ? -1 : *graph_kernels + n;
  };
  auto& graphs = arena_->graphs;
  auto it = graphs.find(key);
  if (it != graphs.end()) {
    count(*it->second);
    raise(GraphUse::kReplayed);
    return backend_->Replay(*it->second);
  }
  // First run of this stage shape: run it eagerly (this Act's result), then record it without
  // running it. The eager run is where the backend does its one-time work (GEMM plans and their
  // timing, scratch growth), none of which may happen during a capture.
  BLURR_RETURN_IF_ERROR(body());
  if (!record) {
    *graph_kernels = -1;
    raise(GraphUse::kEager);
    return absl::OkStatus();
  }
  raise(GraphUse::kRecorded);
  BLURR_RETURN_IF_ERROR(backend_->BeginCapture());
  const absl::Status recorded = body();
  absl::StatusOr<std::unique_ptr<CapturedGraph>> graph = backend_->EndCapture();
  BLURR_RETURN_IF_ERROR(recorded);
  if (!graph.ok()) return graph.status();
  count(**graph);
  graphs.emplace(key, *std::move(graph));
  return absl::OkStatus();
}

absl::StatusOr<Pi0Episode> Pi0Model::PrepareEpisode(absl::Span<const int32_t> token_ids,
                                                    absl::Span<const uint8_t> token_mask,
                                                    const InferenceOptions& options,
                                                    const ExactShortcuts& shortcuts) {
  BLURR_RETURN_IF_ERROR(options.Validate());
  const Pi0Config& c = config_;
  const int64_t width = c.llm.width;
  if (static_cast<int>(token_ids.size()) != c.max_token_len || token_mask.size() != token_ids.size()) {
    return absl::InvalidArgumentError(absl::StrCat("expected ", c.max_token_len, " token ids and mask entries, got ",
                                                   token_ids.size(), " and ", token_mask.size()));
  }
  static std::atomic<uint64_t> next_serial{1};
  Pi0Episode ep;
  ep.serial = next_serial.fetch_add(1, std::memory_order_relaxed);
  ep.options = options;
  ep.shortcuts = shortcuts;
  ep.token_ids.assign(token_ids.begin(), token_ids.end());
  ep.token_mask.assign(token_mask.begin(), token_mask.end());
  std::vector<int32_t> rows;  // token ids of the text rows
  for (size_t i = 0; i < token_ids.size(); ++i) {
    if (token_ids[i] < 0 || token_ids[i] >= c.vocab_size) {
      return absl::InvalidArgumentError(
          absl::StrCat("token id ", token_ids[i], " out of range for a vocabulary of ", c.vocab_size));
    }
    if (token_mask[i] != 0 || !shortcuts.compact_prefix) rows.push_back(token_ids[i]);
  }
  ep.num_text_tokens = static_cast<int>(rows.size());

  // Embedding rows gathered on the host (the table never leaves it), scaled by √C.
  const float scale = std::sqrt(static_cast<float>(width));
  BLURR_ASSIGN_OR_RETURN(Tensor host_embed, Tensor::Host(DType::kF32, {ep.num_text_tokens, width}));
  const size_t row_bytes = static_cast<size_t>(width) * DTypeSize(embedding_.dtype());
  for (int i = 0; i < ep.num_text_tokens; ++i) {
    float* dst = host_embed.data<float>() + i * width;
    ConvertToFloat(embedding_.dtype(), static_cast<const char*>(embedding_.raw()) + rows[i] * row_bytes, dst,
                   static_cast<size_t>(width));
    for (int64_t j = 0; j < width; ++j) dst[j] *= scale;
  }
  BLURR_ASSIGN_OR_RETURN(ep.text_embed, backend_->Allocate(backend_->activation_dtype(), {ep.num_text_tokens, width}));
  BLURR_RETURN_IF_ERROR(backend_->CopyFromHost(host_embed, ep.text_embed));

  // Flow times, accumulated in fp32 exactly as openpi does: t = 1, t += dt.
  const float dt = -1.0f / static_cast<float>(options.num_steps);
  float t = 1.0f;
  for (int k = 0; k < options.num_steps; ++k) {
    ep.times.push_back(t);
    t += dt;
  }
  if (shortcuts.precompute_time_proj) {
    const int64_t e = c.expert.width;
    BLURR_ASSIGN_OR_RETURN(Tensor times, backend_->Allocate(DType::kF32, {options.num_steps}));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(ep.times.data(), times));
    BLURR_ASSIGN_OR_RETURN(Tensor emb, backend_->Allocate(backend_->activation_dtype(), {options.num_steps, e}));
    BLURR_RETURN_IF_ERROR(backend_->TimeEmbedding(times, c.time_min_period, c.time_max_period, emb));
    BLURR_ASSIGN_OR_RETURN(ep.time_proj, backend_->Allocate(backend_->activation_dtype(), {options.num_steps, e}));
    BLURR_RETURN_IF_ERROR(backend_->Gemm(emb, w_.action_time_t_w, w_.action_time_in_b, GemmEpilogue::kNone,
                                         GemmOutput::kOverwrite, ep.time_proj));
    ep.prepare_flops += 2.0 * options.num_steps * e * e;
  }

  if (options.instruction_cache == InstructionCache::kOn && ep.num_text_tokens > 0) {
    // BLURR's instruction cache: the text block attends only to itself, so its K/V for every
    // layer depends on the instruction alone; compute it once here. It runs in the arena's rows,
    // so whatever an Act left there is gone.
    resident_caches_.clear();
    Arena& ar = *arena_;
    const GemmaConfig& g = c.llm;
    const int n = ep.num_text_tokens;
    std::vector<int32_t> pos(n), kv_len(n, n);
    std::vector<uint8_t> valid(n);
    int next = 0;
    for (int i = 0, slot = 0; i < n; ++i, ++slot) {
      while (shortcuts.compact_prefix && token_mask[slot] == 0) ++slot;
      valid[i] = token_mask[slot] != 0 ? 1 : 0;
      pos[i] = std::max(0, next - (valid[i] ? 0 : 1));
      if (valid[i]) ++next;
    }
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(pos.data(), ar.prefix_pos.Slice(0, n)));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(kv_len.data(), ar.kv_len.Slice(0, n)));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(valid.data(), ar.key_valid.Slice(0, n)));
    BLURR_RETURN_IF_ERROR(backend_->Copy(ep.text_embed, ar.px.Slice(0, n)));
    Segment seg{w_.llm.data(), &g, ar.px.Slice(0, n), ar.ph.Slice(0, n), ar.pqkv.Slice(0, n), ar.pmlp.Slice(0, n),
                ar.pact.Slice(0, n), ar.prefix_pos.Slice(0, n), 0,
                shortcuts.kv_only_last_prefix_layer ? g.depth - 1 : g.depth, /*cache_row0=*/0, /*cache_rows=*/Tensor()};
    const AttentionCall call{0, n, 0, n};
    for (int l = 0; l < g.depth; ++l) {
      const bool kv_only = l >= seg.kv_only_from_layer;
      BLURR_RETURN_IF_ERROR(
          RunLayer(l, &seg, nullptr, kv_only ? absl::Span<const AttentionCall>() : absl::MakeConstSpan(&call, 1),
                   options.attention));
    }
    BLURR_ASSIGN_OR_RETURN(ep.instruction_kv,
                           backend_->Allocate(backend_->activation_dtype(), {g.depth, 2, n, g.kv_dim()}));
    for (int l = 0; l < g.depth; ++l) {
      BLURR_RETURN_IF_ERROR(backend_->Copy(ar.k_cache[l].Slice(0, n), ep.instruction_kv.Row(l).Row(0)));
      BLURR_RETURN_IF_ERROR(backend_->Copy(ar.v_cache[l].Slice(0, n), ep.instruction_kv.Row(l).Row(1)));
    }
    ep.prepare_flops += CountInstructionCacheFlops(c, n, shortcuts);
  }
  BLURR_RETURN_IF_ERROR(backend_->Synchronize());
  return ep;
}

absl::Status Pi0Model::DenoiseStepHeads(const Pi0Episode& episode, int step, int batch, const Tensor& x_out_rows) {
  Arena& ar = *arena_;
  const int64_t rows = int64_t{batch} * config_.action_horizon;
  const Tensor x_t = ar.x_t.Slice(0, rows);
  const Tensor a_emb = ar.a_emb.Slice(0, rows);
  const Tensor h1 = ar.h1.Slice(0, rows);
  BLURR_RETURN_IF_ERROR(
      backend_->Gemm(x_t, w_.action_in_w, w_.action_in_b, GemmEpilogue::kNone, GemmOutput::kOverwrite, a_emb));
  if (episode.shortcuts.precompute_time_proj) {
    BLURR_RETURN_IF_ERROR(backend_->Gemm(a_emb, w_.action_time_a_w, ar.time_proj.Row(step), GemmEpilogue::kSilu,
                                         GemmOutput::kOverwrite, h1));
  } else {
    // The plain computation: time_emb(t_k) broadcast to all H rows through the time half.
    const Tensor t_emb = ar.t_emb.Slice(0, rows);
    BLURR_RETURN_IF_ERROR(backend_->TimeEmbedding(ar.t_times.Row(step).Slice(0, rows), config_.time_min_period,
                                                  config_.time_max_period, t_emb));
    BLURR_RETURN_IF_ERROR(backend_->Gemm(t_emb, w_.action_time_t_w, w_.action_time_in_b, GemmEpilogue::kNone,
                                         GemmOutput::kOverwrite, h1));
    BLURR_RETURN_IF_ERROR(
        backend_->Gemm(a_emb, w_.action_time_a_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, h1));
    BLURR_RETURN_IF_ERROR(backend_->Activation(h1, GemmEpilogue::kSilu, h1));
  }
  return backend_->Gemm(h1, w_.action_time_out_w, w_.action_time_out_b, GemmEpilogue::kNone, GemmOutput::kOverwrite,
                        x_out_rows);
}

absl::StatusOr<ActResult> Pi0Model::Act(const Pi0Episode& episode, const ActRequest& request) {
  const Pi0Episode* const episodes[] = {&episode};
  BLURR_ASSIGN_OR_RETURN(std::vector<ActResult> results, ActBatch(episodes, absl::MakeConstSpan(&request, 1)));
  return std::move(results.front());
}

absl::StatusOr<std::vector<ActResult>> Pi0Model::ActBatch(absl::Span<const Pi0Episode* const> episodes,
                                                          absl::Span<const ActRequest> requests) {
  const auto start = std::chrono::steady_clock::now();
  normed_segment_ = nullptr;  // nothing carries over from an earlier pass (its segments are gone)
  normed_layer_ = -1;
  const Pi0Config& c = config_;
  const VisionConfig& vc = c.vision;
  const GemmaConfig& g = c.llm;
  const GemmaConfig& ge = c.expert;
  const int h = c.action_horizon;
  const int s = c.suffix_len();
  const int t = vc.num_tokens();
  Arena& ar = *arena_;

  // ---- validate ----------------------------------------------------------------------------
  const int nb = static_cast<int>(episodes.size());
  if (requests.size() != episodes.size()) {
    return absl::InvalidArgumentError(
        absl::StrCat("ActBatch: ", episodes.size(), " episodes but ", requests.size(), " requests"));
  }
  if (nb == 0) return std::vector<ActResult>();
  if (nb > batch_capacity_) {
    return absl::FailedPreconditionError(absl::StrCat("a batch of ", nb, " Acts is more than this model's arena holds (",
                                                      batch_capacity_, "); ReserveBatch first"));
  }
  for (int b = 0; b < nb; ++b) {
    if (episodes[b] == nullptr) return absl::InvalidArgumentError(absl::StrCat("ActBatch: episode ", b, " is null"));
  }
  const Pi0Episode& lead = *episodes[0];
  const ExactShortcuts& sc = lead.shortcuts;
  const InferenceOptions& opt = lead.options;
  for (int b = 1; b < nb; ++b) {
    if (!(episodes[b]->options == opt) || !(episodes[b]->shortcuts == sc)) {
      return absl::InvalidArgumentError(absl::StrCat("the Acts of one batch need equal inference options; batch entry ",
                                                     b, " has ", episodes[b]->options.ToString(), ", entry 0 has ",
                                                     opt.ToString()));
    }
  }
  if (nb > 1 && opt.prefix_reuse != PrefixReuse::kPerAct) {
    // The joint baseline attends each episode's prefix and suffix together: one episode at a time.
    std::vector<ActResult> results;
    for (int b = 0; b < nb; ++b) {
      BLURR_ASSIGN_OR_RETURN(std::vector<ActResult> one, ActBatch(episodes.subspan(b, 1), requests.subspan(b, 1)));
      results.push_back(std::move(one.front()));
    }
    return results;
  }
  for (int b = 0; b < nb; ++b) {
    const std::string entry = nb > 1 ? absl::StrCat("batch entry ", b, ": ") : "";
    const ActRequest& request = requests[b];
    if (static_cast<int>(request.cameras.size()) != c.max_cameras()) {
      return absl::InvalidArgumentError(
          absl::StrCat(entry, "expected ", c.max_cameras(), " camera slots, got ", request.cameras.size()));
    }
    for (size_t i = 0; i < request.cameras.size(); ++i) {
      const CameraInput& cam = request.cameras[i];
      if (cam.rgb != nullptr && (cam.width <= 0 || cam.height <= 0)) {
        return absl::InvalidArgumentError(absl::StrCat(entry, "camera ", c.camera_names[i], ": image size ", cam.width,
                                                       "x", cam.height, " is empty"));
      }
    }
    if (static_cast<int>(request.state.size()) != c.action_dim) {
      return absl::InvalidArgumentError(absl::StrCat(entry, "state must have ", c.action_dim,
                                                     " values (normalized, padded), got ", request.state.size()));
    }
    if (static_cast<int>(request.noise.size()) != h * c.action_dim) {
      return absl::InvalidArgumentError(
          absl::StrCat(entry, "noise must have ", h * c.action_dim, " values, got ", request.noise.size()));
    }
    if (static_cast<int>(episodes[b]->times.size()) != opt.num_steps ||
        static_cast<int>(episodes[b]->token_mask.size()) != c.max_token_len) {
      return absl::InvalidArgumentError(absl::StrCat(entry, "episode was not prepared by this model"));
    }
  }

  // ---- each episode's prefix layout: [images; text], or [text; images] with the instruction cache
  const bool text_first = opt.instruction_cache == InstructionCache::kOn;
  // In a batch every episode's text block has the same rows: the longest instruction's, rounded up to
  // kTextRowQuantum (at most max_token_len), the rows past an episode's own text masked (exact: no
  // query sees a masked key, and a padding row's own outputs are never read). So a batch's stage
  // shapes depend on its camera counts and one text length, and its graphs are found again when
  // the robots' instructions differ in length.
  constexpr int kTextRowQuantum = 8;
  int text_rows = 0;
  if (nb > 1) {
    for (const Pi0Episode* e : episodes) text_rows = std::max(text_rows, e->num_text_tokens);
    text_rows = std::min(c.max_token_len, (text_rows + kTextRowQuantum - 1) / kTextRowQuantum * kTextRowQuantum);
  }
  struct Member {
    int index = 0;  // in `episodes`
    std::vector<int> slots;
    std::vector<uint8_t> image_valid;
    int n_img = 0, n_txt = 0, p = 0;
    int t_rows = 0;      // its text block: n_txt rows of text, then masked padding (batches)
    int img_row0 = 0, txt_row0 = 0;
    int pq0 = 0;         // first prefix row that runs as a query (the images with the instruction cache)
    int image0 = 0;      // first of its images in the vision batch
    int embed_row0 = 0;  // first row of its prefix in prefix_embed
    int kv_row0 = 0;     // first row of its KV-cache region [prefix | state | actions]
    int x_row0 = 0;      // first row of its prefix queries in px and the joint q buffer
    std::vector<uint8_t> valid;  // key_valid of its region (P + S)
    std::vector<int32_t> pos;    // RoPE positions of its rows (P + S)
  };
  std::vector<Member> members(nb);
  for (int b = 0; b < nb; ++b) {
    Member& m = members[b];
    const Pi0Episode& episode = *episodes[b];
    const ActRequest& request = requests[b];
    m.index = b;
    for (int i = 0; i < c.max_cameras(); ++i) {
      const bool valid = request.cameras[i].rgb != nullptr && request.cameras[i].valid;
      if (valid || !sc.compact_prefix) {
        m.slots.push_back(i);
        m.image_valid.push_back(valid ? 1 : 0);
      }
    }
    m.n_img = static_cast<int>(m.slots.size()) * t;
    m.n_txt = episode.num_text_tokens;
    m.t_rows = nb > 1 ? std::max(text_rows, m.n_txt) : m.n_txt;
    m.p = m.n_img + m.t_rows;
    m.img_row0 = text_first ? m.t_rows : 0;
    m.txt_row0 = text_first ? 0 : m.n_img;
    m.pq0 = text_first ? m.t_rows : 0;
    m.valid.assign(m.p + s, 1);
    for (size_t i = 0; i < m.slots.size(); ++i) {
      std::fill_n(m.valid.begin() + m.img_row0 + i * t, t, m.image_valid[i]);
    }
    int row = m.txt_row0;
    for (int i = 0; i < c.max_token_len; ++i) {
      if (episode.token_mask[i] != 0 || !sc.compact_prefix) m.valid[row++] = episode.token_mask[i] != 0 ? 1 : 0;
    }
    std::fill_n(m.valid.begin() + m.txt_row0 + m.n_txt, m.t_rows - m.n_txt, 0);  // padding
    m.pos.resize(m.p + s);
    int pv = 0;  // valid prefix tokens: positions are cumsum(valid) − 1
    for (int i = 0; i < m.p; ++i) {
      m.pos[i] = std::max(0, m.valid[i] ? pv : pv - 1);
      pv += m.valid[i];
    }
    for (int i = 0; i < s; ++i) m.pos[m.p + i] = pv + i;
  }
  // A batch runs in a canonical order (by camera count, prefix and text length), so the same mix
  // of episodes gives the same stage shapes, and graph, whatever order its Acts came in.
  if (nb > 1) {
    std::stable_sort(members.begin(), members.end(), [](const Member& x, const Member& y) {
      return std::make_tuple(x.slots.size(), x.p, x.t_rows) < std::make_tuple(y.slots.size(), y.p, y.t_rows);
    });
  }
  // Rows: the prefix queries of all members from the first member's pq0 (so one episode keeps the
  // joint q buffer's layout [prefix P | suffix S]), then the stacked suffix [states | actions].
  const int x_base = members[0].pq0;
  int images = 0, embed_rows = 0, kv_rows = 0, x_rows = 0;
  for (Member& m : members) {
    m.image0 = images;
    m.embed_row0 = embed_rows;
    m.kv_row0 = kv_rows;
    m.x_row0 = x_base + x_rows;
    images += static_cast<int>(m.slots.size());
    embed_rows += m.p;
    kv_rows += m.p + s;
    x_rows += m.p - m.pq0;
  }
  const int q_suffix0 = x_base + x_rows;  // first suffix row of the joint q buffer
  const int bh = nb * h;
  // The joint q buffer's mask (kv_len, per query row) and positions; key_valid per cache row.
  std::vector<int32_t> kv_len(q_suffix0 + nb * s - x_base);
  std::vector<int32_t> prefix_pos(x_rows), suffix_pos(nb * s);
  std::vector<uint8_t> key_valid(kv_rows);
  // A batch's maps from segment rows to cache rows (SplitQkvRopeScatter).
  std::vector<int32_t> prefix_map(nb > 1 ? x_rows : 0), suffix_map(nb > 1 ? nb * s : 0);
  for (int b = 0; b < nb; ++b) {
    const Member& m = members[b];
    for (int i = m.pq0; i < m.p; ++i) {
      kv_len[m.x_row0 - x_base + i - m.pq0] = m.p;
      prefix_pos[m.x_row0 - x_base + i - m.pq0] = m.pos[i];
      if (nb > 1) prefix_map[m.x_row0 - x_base + i - m.pq0] = m.kv_row0 + i;
    }
    kv_len[x_rows + b] = m.p + 1;  // the state token sees the prefix and itself
    suffix_pos[b] = m.pos[m.p];
    if (nb > 1) suffix_map[b] = m.kv_row0 + m.p;
    for (int i = 0; i < h; ++i) {
      kv_len[x_rows + nb + b * h + i] = m.p + s;
      suffix_pos[nb + b * h + i] = m.pos[m.p + 1 + i];
      if (nb > 1) suffix_map[nb + b * h + i] = m.kv_row0 + m.p + 1 + i;
    }
    std::copy(m.valid.begin(), m.valid.end(), key_valid.begin() + m.kv_row0);
  }
  // An Act writes the image, prefix-query and suffix rows, never the rows that hold the episode's
  // caches (instruction K/V, text embeddings, time projections) nor its layout inputs (positions,
  // kv_len, key_valid, flow times), so after an Act of this episode with this layout they still
  // hold exactly these values (a robot's Acts come one after another): skip their copies. The key
  // is cleared until this Act has succeeded. A batch always copies them.
  std::string resident;
  if (nb == 1) {
    const Member& m = members[0];
    resident = absl::StrCat(lead.serial, "/", text_first, "/", m.n_txt, "/", opt.num_steps, "/",
                            sc.precompute_time_proj, "/", m.p);
    for (size_t i = 0; i < m.slots.size(); ++i) absl::StrAppend(&resident, "/", m.slots[i], m.image_valid[i] ? "v" : "m");
  }
  const bool caches_resident = nb == 1 && resident == resident_caches_;
  resident_caches_.clear();
  BLURR_RETURN_IF_ERROR(backend_->MarkTime(0));
  if (!caches_resident) {
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(prefix_pos.data(), ar.prefix_pos.Slice(x_base, q_suffix0)));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(suffix_pos.data(), ar.suffix_pos.Slice(0, nb * s)));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(kv_len.data(), ar.kv_len.Slice(x_base, q_suffix0 + nb * s)));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(key_valid.data(), ar.key_valid.Slice(0, kv_rows)));
    if (nb > 1) {
      BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(prefix_map.data(), ar.prefix_cache_rows.Slice(0, x_rows)));
      BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(suffix_map.data(), ar.suffix_cache_rows.Slice(0, nb * s)));
    }
    if (!sc.precompute_time_proj) {
      const int64_t cols = ar.t_times.dim(1);
      std::vector<float> times(static_cast<size_t>(opt.num_steps) * cols);
      for (int k = 0; k < opt.num_steps; ++k) std::fill_n(times.begin() + k * cols, cols, lead.times[k]);
      BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(times.data(), ar.t_times.Slice(0, opt.num_steps)));
    }
  }
  {
    std::vector<float> state, noise;
    const ActRequest* one = nb == 1 ? &requests[0] : nullptr;
    if (one == nullptr) {
      state.reserve(static_cast<size_t>(nb) * c.action_dim);
      noise.reserve(static_cast<size_t>(bh) * c.action_dim);
      for (const Member& m : members) {
        state.insert(state.end(), requests[m.index].state.begin(), requests[m.index].state.end());
        noise.insert(noise.end(), requests[m.index].noise.begin(), requests[m.index].noise.end());
      }
    }
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(one ? one->state.data() : state.data(), ar.state.Slice(0, nb)));
    BLURR_RETURN_IF_ERROR(backend_->CopyBytesFromHost(one ? one->noise.data() : noise.data(), ar.x_t.Slice(0, bh)));
  }

  // ---- per-episode caches into the arena, images resized ---------------------------------------
  // Everything from here to the chunk's download reads only arena buffers, so with the graphs
  // option each stage is recorded once per shape and replayed for every episode.
  std::vector<ActResult> results(nb);
  ActTimings tm;
  if (!caches_resident) {
    std::vector<Backend::CopyPair> copies;
    for (const Member& m : members) {
      const Pi0Episode& episode = *episodes[m.index];
      if (!text_first) {
        const int r0 = m.embed_row0 + m.txt_row0;
        if (m.n_txt > 0) copies.push_back({episode.text_embed, ar.prefix_embed.Slice(r0, r0 + m.n_txt)});
        // Padding rows run as (unread) queries: zeros, never what an earlier Act left there.
        if (m.t_rows > m.n_txt) {
          copies.push_back({ar.zero_text.Slice(0, m.t_rows - m.n_txt),
                            ar.prefix_embed.Slice(r0 + m.n_txt, r0 + m.t_rows)});
        }
        continue;
      }
      if (m.n_txt == 0) continue;
      for (int l = 0; l < g.depth; ++l) {
        copies.push_back({episode.instruction_kv.Row(l).Row(0), ar.k_cache[l].Slice(m.kv_row0, m.kv_row0 + m.n_txt)});
        copies.push_back({episode.instruction_kv.Row(l).Row(1), ar.v_cache[l].Slice(m.kv_row0, m.kv_row0 + m.n_txt)});
      }
    }
    // Equal options give every episode the same flow times, so the same projections.
    if (sc.precompute_time_proj) copies.push_back({lead.time_proj, ar.time_proj.Slice(0, opt.num_steps)});
    BLURR_RETURN_IF_ERROR(backend_->CopyMany(copies));
  }
  for (const Member& m : members) {
    BLURR_RETURN_IF_ERROR(PreprocessImages(m.slots, requests[m.index], m.image0));
  }
  // Stage times are read from the backend's marks at the end (events on a GPU: the stream is
  // never stopped between stages); mark 0 is the start of the Act's device work.
  int next_mark = 1;
  struct StageMark {
    double* seconds;
    int slot;
  };
  std::vector<StageMark> stage_marks;
  auto end_stage = [&](double* seconds) -> absl::Status {
    BLURR_RETURN_IF_ERROR(backend_->MarkTime(next_mark));
    stage_marks.push_back({seconds, next_mark++});
    return absl::OkStatus();
  };
  BLURR_RETURN_IF_ERROR(end_stage(&tm.preprocess));
  last_prefix_rows_ = members[0].p;
  last_image_rows_ = members[0].n_img;
  last_image_row0_ = members[0].img_row0;

  const bool use_graphs = opt.graphs == CudaGraphs::kOn;
  if (use_graphs && !backend_->SupportsGraphs()) {
    return absl::FailedPreconditionError(absl::StrCat("graphs=on but backend ", backend_->Name(), " has no graphs"));
  }
  int64_t graph_kernels = use_graphs ? 0 : -1;
  GraphUse graph_use = use_graphs ? GraphUse::kReplayed : GraphUse::kOff;
  // Everything a stage's recording depends on besides the arena's contents.
  std::string shape_key;
  for (const Member& m : members) {
    absl::StrAppend(&shape_key, nb > 1 ? "(" : "", m.slots.size(), "/", m.p, "/", m.t_rows, nb > 1 ? ")" : "");
  }
  absl::StrAppend(&shape_key, "/", text_first, "/", opt.num_steps, "/", static_cast<int>(opt.prefix_reuse), "/",
                  static_cast<int>(opt.attention), "/", sc.compact_prefix, sc.kv_only_last_prefix_layer,
                  sc.cache_state_kv, sc.precompute_time_proj);
  if (nb > 1) shape_key = absl::StrCat("x", nb, ":", shape_key);
  bool record = true;
  if (nb > 1 && use_graphs) {
    // A batch's graphs are recorded on the second use of its key, for at most kMaxBatchGraphKeys keys.
    constexpr int kMaxBatchGraphKeys = 32;
    if (ar.batch_key_uses.size() > 4096) ar.batch_key_uses.clear();
    const int uses = ++ar.batch_key_uses[shape_key];
    record = uses == 2 && ar.batch_graph_keys < kMaxBatchGraphKeys;
    if (record) ++ar.batch_graph_keys;
  }
  auto timed_stage = [&](const char* name, double* seconds, const std::function<absl::Status()>& body) {
    BLURR_RETURN_IF_ERROR(
        RunStage(absl::StrCat(name, ":", shape_key), use_graphs, record, body, &graph_kernels, &graph_use));
    return end_stage(seconds);
  };

  // ---- vision -----------------------------------------------------------------------------------
  if (images > 0) {
    BLURR_RETURN_IF_ERROR(timed_stage("vision", &tm.vision, [&]() -> absl::Status {
      const Member& m0 = members[0];
      if (nb == 1) {
        return RunVision(images, opt.attention, ar.prefix_embed.Slice(m0.img_row0, m0.img_row0 + m0.n_img));
      }
      BLURR_RETURN_IF_ERROR(RunVision(images, opt.attention, ar.vout.Slice(0, int64_t{images} * t)));
      std::vector<Backend::CopyPair> spread;
      for (const Member& m : members) {
        if (m.n_img == 0) continue;
        const int r0 = m.embed_row0 + m.img_row0;
        spread.push_back({ar.vout.Slice(int64_t{m.image0} * t, int64_t{m.image0} * t + m.n_img),
                          ar.prefix_embed.Slice(r0, r0 + m.n_img)});
      }
      return backend_->CopyMany(spread);
    }));
  }

  const int kv_only_layer = sc.kv_only_last_prefix_layer ? g.depth - 1 : g.depth;
  // RoPE's rotations are computed once per Act (the first op of each stage that rotates) and read
  // by every layer's split: the same positions in all 18 prefix layers and 180 expert layer-steps.
  Segment prefix{w_.llm.data(), &g, ar.px.Slice(x_base, q_suffix0), ar.ph.Slice(x_base, q_suffix0),
                 ar.pqkv.Slice(x_base, q_suffix0), ar.pmlp.Slice(x_base, q_suffix0), ar.pact.Slice(x_base, q_suffix0),
                 ar.prefix_rope.Slice(x_base, q_suffix0), x_base, kv_only_layer, members[0].pq0,
                 nb > 1 ? ar.prefix_cache_rows.Slice(0, x_rows) : Tensor()};
  std::vector<AttentionCall> prefix_attention;
  for (const Member& m : members) {
    if (nb > 1 && m.p == m.pq0) continue;  // no prefix queries (text only, from the instruction cache)
    prefix_attention.push_back({m.x_row0, m.p - m.pq0, m.kv_row0, m.p});
  }
  auto prefix_rope = [&]() {
    return backend_->RopeTable(ar.prefix_pos.Slice(x_base, q_suffix0), g.head_dim, config_.rope_max_wavelength,
                               prefix.positions);
  };
  auto suffix_rope = [&]() {
    return backend_->RopeTable(ar.suffix_pos.Slice(0, nb * s), ge.head_dim, config_.rope_max_wavelength,
                               ar.suffix_rope.Slice(0, nb * s));
  };
  auto run_prefix_input = [&]() -> absl::Status {
    if (nb == 1) return backend_->Copy(ar.prefix_embed.Slice(members[0].pq0, members[0].p), prefix.x);
    std::vector<Backend::CopyPair> copies;
    for (const Member& m : members) {
      if (m.p == m.pq0) continue;
      copies.push_back({ar.prefix_embed.Slice(m.embed_row0 + m.pq0, m.embed_row0 + m.p),
                        ar.px.Slice(m.x_row0, m.x_row0 + m.p - m.pq0)});
    }
    return backend_->CopyMany(copies);
  };
  // The suffix segment: all S tokens of every episode, stacked [states | actions]; with the state
  // token cached, all of them in the first step (which writes the state tokens' K/V into the cache:
  // they never see the actions, so they are final) and the action tokens after it. Each episode's
  // queries attend to its own region, the state's to its prefix and itself (kv_len).
  auto suffix_from = [&](bool with_state) {
    const int r0 = with_state ? 0 : nb;
    Segment seg{w_.expert.data(), &ge, ar.sx.Slice(r0, nb * s), ar.sh.Slice(r0, nb * s), ar.sqkv.Slice(r0, nb * s),
                ar.smlp.Slice(r0, nb * s), ar.sact.Slice(r0, nb * s), ar.suffix_rope.Slice(r0, nb * s),
                q_suffix0 + r0, 1 << 30, members[0].p + r0, nb > 1 ? ar.suffix_cache_rows.Slice(r0, nb * s) : Tensor()};
    std::vector<AttentionCall> calls;
    auto add_call = [&calls](AttentionCall call) {
      AttentionCall* last = calls.empty() ? nullptr : &calls.back();
      if (last != nullptr && last->q_row0 + last->q_rows == call.q_row0 && last->key_row0 == call.key_row0 &&
          last->key_rows == call.key_rows) {
        last->q_rows += call.q_rows;
      } else {
        calls.push_back(call);
      }
    };
    for (int b = 0; b < nb; ++b) {
      const Member& m = members[b];
      if (with_state) add_call({q_suffix0 + b, 1, m.kv_row0, m.p + s});
      add_call({q_suffix0 + nb + b * h, h, m.kv_row0, m.p + s});
    }
    return std::make_pair(std::move(seg), std::move(calls));
  };
  auto [suffix, suffix_attention] = suffix_from(true);
  auto [actions_only, actions_attention] = suffix_from(false);
  const Tensor action_rows = ar.sx.Slice(nb, nb * s);
  const Tensor action_normed = ar.sh.Slice(nb, nb * s);
  const float dt = -1.0f / static_cast<float>(opt.num_steps);
  // `seg`: the segment of the step's layers, whose last layer may have left the final norm of all
  // its rows in its h (RunLayer's final_norm), action_normed's rows among them.
  auto finish_step = [&](const Segment* seg) -> absl::Status {
    const bool normed = seg != nullptr && normed_segment_ == seg && normed_layer_ == ge.depth;
    normed_segment_ = nullptr;
    normed_layer_ = -1;
    if (!normed) {
      BLURR_RETURN_IF_ERROR(backend_->RmsNorm(action_rows, w_.expert_final_norm, ge.rms_norm_eps, action_normed));
    }
    BLURR_RETURN_IF_ERROR(backend_->Gemm(action_normed, w_.action_out_w, w_.action_out_b, GemmEpilogue::kNone,
                                         GemmOutput::kOverwrite, ar.v_t.Slice(0, bh)));
    return backend_->EulerUpdate(ar.x_t.Slice(0, bh), ar.v_t.Slice(0, bh), dt);
  };
  auto state_token = [&]() {
    return backend_->Gemm(ar.state.Slice(0, nb), w_.state_w, w_.state_b, GemmEpilogue::kNone, GemmOutput::kOverwrite,
                          ar.sx.Slice(0, nb));
  };

  const bool cache_state = opt.prefix_reuse == PrefixReuse::kPerAct && sc.cache_state_kv;
  if (opt.prefix_reuse == PrefixReuse::kPerAct) {
    // ---- prefix once --------------------------------------------------------------------------
    BLURR_RETURN_IF_ERROR(timed_stage("prefix", &tm.prefix, [&]() -> absl::Status {
      if (nb > 1 && x_rows == 0) return absl::OkStatus();  // every prefix row's K/V is cached
      BLURR_RETURN_IF_ERROR(prefix_rope());
      BLURR_RETURN_IF_ERROR(run_prefix_input());
      for (int l = 0; l < g.depth; ++l) {
        const bool kv_only = l >= kv_only_layer;
        BLURR_RETURN_IF_ERROR(RunLayer(l, &prefix, nullptr,
                                       kv_only ? absl::Span<const AttentionCall>() : prefix_attention, opt.attention));
      }
      return absl::OkStatus();
    }));
    BLURR_RETURN_IF_ERROR(timed_stage("denoise", &tm.denoise, [&]() -> absl::Status {
      BLURR_RETURN_IF_ERROR(suffix_rope());
      for (int k = 0; k < opt.num_steps; ++k) {
        // With the state cached, its tokens run only in the first step (exact: their K/V never
        // depend on the actions); later steps reuse their K/V from the cache rows.
        const bool state_row = !cache_state || k == 0;
        Segment* seg = state_row ? &suffix : &actions_only;
        if (state_row) BLURR_RETURN_IF_ERROR(state_token());
        BLURR_RETURN_IF_ERROR(DenoiseStepHeads(lead, k, nb, action_rows));
        for (int l = 0; l < ge.depth; ++l) {
          BLURR_RETURN_IF_ERROR(RunLayer(l, nullptr, seg, state_row ? suffix_attention : actions_attention,
                                         opt.attention, w_.expert_final_norm));
        }
        BLURR_RETURN_IF_ERROR(finish_step(seg));
      }
      return absl::OkStatus();
    }));
  } else {
    // ---- the naive baseline: prefix and suffix in one joint pass at every step (one episode) -----
    const Member& m = members[0];
    BLURR_RETURN_IF_ERROR(timed_stage("joint", &tm.denoise, [&]() -> absl::Status {
      BLURR_RETURN_IF_ERROR(prefix_rope());
      BLURR_RETURN_IF_ERROR(suffix_rope());
      for (int k = 0; k < opt.num_steps; ++k) {
        BLURR_RETURN_IF_ERROR(run_prefix_input());
        BLURR_RETURN_IF_ERROR(state_token());
        BLURR_RETURN_IF_ERROR(DenoiseStepHeads(lead, k, nb, action_rows));
        for (int l = 0; l < g.depth; ++l) {
          const int q0 = l >= kv_only_layer ? m.p : m.pq0;
          const AttentionCall call{q0, m.p + s - q0, 0, m.p + s};
          BLURR_RETURN_IF_ERROR(RunLayer(l, &prefix, &suffix, absl::MakeConstSpan(&call, 1), opt.attention));
        }
        BLURR_RETURN_IF_ERROR(finish_step(nullptr));
      }
      return absl::OkStatus();
    }));
  }

  BLURR_ASSIGN_OR_RETURN(Tensor host_x, Tensor::Host(DType::kF32, {bh, c.action_dim}));
  BLURR_RETURN_IF_ERROR(backend_->CopyToHost(ar.x_t.Slice(0, bh), host_x));
  BLURR_RETURN_IF_ERROR(end_stage(&tm.postprocess));
  int from = 0;
  for (const StageMark& mark : stage_marks) {
    BLURR_ASSIGN_OR_RETURN(const double seconds, backend_->SecondsBetween(from, mark.slot));
    *mark.seconds += seconds;
    from = mark.slot;
  }
  tm.total = Seconds(start, std::chrono::steady_clock::now());
  const int64_t chunk = int64_t{h} * c.action_dim;
  for (int b = 0; b < nb; ++b) {
    const Member& m = members[b];
    ActResult& result = results[m.index];
    const float* x = host_x.data<float>() + b * chunk;
    result.actions.assign(x, x + chunk);
    result.timings = tm;
    result.graph_kernels = graph_kernels;
    result.graph_use = graph_use;
    result.episode_caches_resident = caches_resident;
    result.work = ActWork{static_cast<int>(m.slots.size()), m.p, m.p - m.pq0, opt.num_steps, opt.prefix_reuse, sc};
    result.flops = CountActFlops(c, result.work);
  }
  double pass_flops = 0;
  for (const ActResult& r : results) pass_flops += r.flops.total();
  for (ActResult& r : results) r.pass_flops = pass_flops;
  resident_caches_ = resident;
  return results;
}

absl::StatusOr<Tensor> Pi0Model::DebugPrefixKv(int layer, int which) const {
  if (layer < 0 || layer >= config_.llm.depth || which < 0 || which > 1) {
    return absl::InvalidArgumentError("DebugPrefixKv: layer or which out of range");
  }
  const Tensor& src = (which == 0 ? arena_->k_cache : arena_->v_cache)[layer].Slice(0, last_prefix_rows_);
  BLURR_ASSIGN_OR_RETURN(Tensor out, Tensor::Host(DType::kF32, src.shape()));
  BLURR_RETURN_IF_ERROR(backend_->CopyToHost(src, out));
  return out;
}

absl::StatusOr<Tensor> Pi0Model::DebugImageTokens() const {
  const Tensor src = arena_->prefix_embed.Slice(last_image_row0_, last_image_row0_ + last_image_rows_);
  BLURR_ASSIGN_OR_RETURN(Tensor out, Tensor::Host(DType::kF32, src.shape()));
  BLURR_RETURN_IF_ERROR(backend_->CopyToHost(src, out));
  return out;
}

}  // namespace blurr
