// Backend: the ops the pi0 forward pass is written against, implemented once per device.
//
// Contract for every op:
//   * Tensors live on the backend's device and are contiguous row-major; "x [M, K]" names the
//     shape the op expects. Floating tensors are in the backend's activation dtype unless an op
//     says otherwise (noise, x_t and velocities are always F32).
//   * Shapes and dtypes are validated; a mismatch returns InvalidArgument naming the op, the
//     argument and both shapes. An op never allocates inside an Act and never writes outside its
//     output tensors.
//   * Ops are asynchronous on devices that allow it; Synchronize() waits for all of them.
// The CPU backend (engine/backend/cpu) is the FP32 reference every other backend is tested against.
#pragma once

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/types/span.h"
#include "engine/core/tensor.h"

namespace blurr {

// What a GEMM applies to x·Wᵀ + b before storing.
enum class GemmEpilogue : uint8_t {
  kNone,
  kGeluTanh,  // gelu with the tanh approximation
  kSilu,      // x·sigmoid(x)
  // The gated MLP in one op: w is [gate; up] (N = 2F) and y [M, F] = gelu_tanh(h[:, :F]) ⊙ h[:, F:]
  // for h = x·Wᵀ + b (y is half as wide as w is tall; GemmOutput::kOverwrite only).
  kGeluTanhGate,
};

// Whether a GEMM overwrites its output or adds to it (a residual fused into the projection).
enum class GemmOutput : uint8_t {
  kOverwrite,   // y = epilogue(x·Wᵀ + b)
  kAccumulate,  // y = y + x·Wᵀ + b   (epilogue must be kNone)
};

// Which attention implementation runs (the `attention` inference option). Both compute the same
// function; the CPU reference implements both as materialized scores.
enum class AttentionImpl : uint8_t {
  kNaive,  // scores = q·kᵀ materialized, softmax, then P·v
  kFused,  // one flash-style kernel with an online softmax
};

// Which keys each query sees: query i attends key j iff j < kv_len[i] and key_valid[j] != 0.
// For pi0 with the suffix after the prefix, this expresses the block mask of spec section 2.3:
// prefix rows see the prefix, the state row sees prefix + state, action rows see everything.
// A query that sees no key gets an all-zero output (never NaN).
struct AttentionMask {
  Tensor kv_len;     // i32 [Tq]
  Tensor key_valid;  // u8 [Tk]; undefined means every key is valid
};

// One Gemma decoder layer for the rows of a single segment, all of which attend (the action
// expert's suffix rows): Backend::DecoderLayer. T rows, width W, NH query heads and NKV KV heads
// of HD, MLP width F.
struct DecoderLayerOp {
  // Weights: norms [W]; qkv_w [(NH + 2·NKV)·HD, W] (rows q | k | v); o_w [W, NH·HD];
  // gate_up_w [2F, W] (rows gate | up); down_w [W, F].
  Tensor attn_norm, qkv_w, o_w, ffw_norm, gate_up_w, down_w;
  float eps = 1e-6f;
  int num_heads = 0, num_kv_heads = 0, head_dim = 0;
  float max_wavelength = 10000.0f;
  float scale = 1.0f;  // attention scores = scale · q·kᵀ
  AttentionImpl attention = AttentionImpl::kFused;
  Tensor x;          // [T, W], the residual stream: read and updated
  Tensor positions;  // RoPE positions i32 [T] or a RopeTable of them
  // The layer's K/V caches [Tk, NKV·HD]: these rows' K/V are written to rows
  // [cache_row0, cache_row0 + T), the attention reads rows [0, key_rows).
  Tensor k_cache, v_cache;
  int64_t cache_row0 = 0;
  int64_t key_rows = 0;
  AttentionMask mask;  // kv_len i32 [T] (these rows), key_valid u8 [key_rows] or undefined
  // Working buffers (a backend may use fewer): q, attn [T, NH·HD]; act [T, F]. Their contents
  // afterwards are unspecified.
  Tensor q, attn, act;
  // Optional, the attention norm's output carried from one layer to the next, h [T, W]:
  // - with `next_attn_norm` [W] defined, the layer leaves RmsNorm(x after the layer, next_attn_norm,
  //   eps) in h (a backend that fuses the norm into the residual add saves a kernel per layer);
  // - with `h_ready`, h holds RmsNorm(x, attn_norm, eps) on entry (the previous layer's
  //   next_attn_norm), and a backend may project it instead of normalizing x again.
  Tensor h, next_attn_norm;
  bool h_ready = false;
};

// A recorded sequence of ops (a CUDA graph) that Replay() runs again with the same buffers.
class CapturedGraph {
 public:
  virtual ~CapturedGraph() = default;
  // Kernel launches in the recording (what one Replay() runs), or -1 when the backend cannot say.
  virtual int64_t kernel_nodes() const { return -1; }
};

struct BackendMemoryStats {
  size_t current_bytes = 0;  // live device allocations made through this backend
  size_t peak_bytes = 0;     // high-water mark of current_bytes
};

class Backend {
 public:
  virtual ~Backend() = default;

  virtual std::string Name() const = 0;        // "cpu", "cuda:0 (NVIDIA H100 80GB HBM3)"
  virtual Device device() const = 0;
  virtual DType activation_dtype() const = 0;  // dtype of weights and activations

  // ---- memory -------------------------------------------------------------------------------
  // One block of device memory; weights and the activation arena are each carved from one.
  virtual absl::StatusOr<std::shared_ptr<Storage>> AllocateStorage(size_t bytes) = 0;
  // A fresh device tensor (its own storage). Zero-filled.
  absl::StatusOr<Tensor> Allocate(DType dtype, Shape shape);
  virtual BackendMemoryStats MemoryStats() const = 0;

  // Copies a host tensor of any floating dtype into `dst` (same shape), converting to dst's dtype.
  // Integer tensors are copied as they are (dtypes must match).
  virtual absl::Status CopyFromHost(const Tensor& host_src, const Tensor& dst) = 0;
  // Copies `dst.nbytes()` raw bytes from host memory into dst (dtype as-is).
  virtual absl::Status CopyBytesFromHost(const void* src, const Tensor& dst) = 0;
  // Copies a device tensor into a host tensor of the same shape, converting to host_dst's dtype.
  virtual absl::Status CopyToHost(const Tensor& src, const Tensor& host_dst) = 0;
  // Device-to-device copy of equal shapes and dtypes.
  virtual absl::Status Copy(const Tensor& src, const Tensor& dst) = 0;
  // Several device-to-device copies, each as Copy(src, dst), in one call: a backend may run them
  // together (the CUDA backend: one kernel per 64 copies instead of a cudaMemcpyAsync each). No
  // copy's dst may overlap another copy's src or dst (INVALID_ARGUMENT, nothing copied).
  struct CopyPair {
    Tensor src;
    Tensor dst;
  };
  absl::Status CopyMany(absl::Span<const CopyPair> copies);
  virtual absl::Status Synchronize() = 0;

  // ---- graphs (the `graphs` inference option) ---------------------------------------------------
  // Between BeginCapture() and EndCapture() ops are recorded, not run: only ops on device tensors,
  // no host copies, no allocation. Replay() runs the recording; it reads and writes the same
  // device buffers it was recorded with. Backends without graphs return false / Unimplemented.
  virtual bool SupportsGraphs() const { return false; }
  virtual absl::Status BeginCapture() { return absl::UnimplementedError(Name() + " has no graphs"); }
  virtual absl::StatusOr<std::unique_ptr<CapturedGraph>> EndCapture() {
    return absl::UnimplementedError(Name() + " has no graphs");
  }
  virtual absl::Status Replay(const CapturedGraph& /*graph*/) {
    return absl::UnimplementedError(Name() + " has no graphs");
  }

  // ---- stage timing -------------------------------------------------------------------------------
  // MarkTime(slot) marks a point in the op stream; SecondsBetween(a, b) is the time from mark a to
  // mark b, read once the device has passed both (after Synchronize() or a CopyToHost). On a device
  // with its own clock (CUDA events) marking costs no host wait, so an Act's stages are timed
  // without stopping the stream between them. The default waits for the device (Synchronize) and
  // reads the host's steady clock. Not during a capture. Slots are checked here; a backend with
  // its own clock overrides RecordMark / MarkSeconds.
  static constexpr int kTimeSlots = 8;
  absl::Status MarkTime(int slot);
  absl::StatusOr<double> SecondsBetween(int from_slot, int to_slot);

  // ---- ops --------------------------------------------------------------------------------
  // Dtypes: weights and most activations are in activation_dtype(). These may be F32 whatever the
  // activation dtype: the x and y of a Gemm (state, x_t in; v_t out), TimeEmbedding's times,
  // ResizeWithPad's and PatchEmbed's images, EulerUpdate's tensors. Integer tensors are I32 / U8.
  // y [M, N] = epilogue(x [M, K] · w [N, K]ᵀ + bias [N])   (bias may be undefined), or
  // y += x·wᵀ + bias with GemmOutput::kAccumulate; with kGeluTanhGate y is [M, N/2] (see the enum).
  virtual absl::Status Gemm(const Tensor& x, const Tensor& w, const Tensor& bias, GemmEpilogue epilogue,
                            GemmOutput output, const Tensor& y) = 0;

  // y = epilogue(RmsNorm(x, norm_w, eps) · wᵀ + bias): Gemma's pre-attention / pre-MLP norm fused
  // into the projection that consumes it; the same contract as RmsNorm into [M, K] then Gemm
  // (GemmOutput::kOverwrite; kGeluTanhGate allowed). The normalized x is never stored.
  virtual absl::Status RmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                                   const Tensor& bias, GemmEpilogue epilogue, const Tensor& y) = 0;

  // A residual projection and the norm after it: x [M, N] += in [M, K] · w [N, K]ᵀ + bias [N] (bias
  // may be undefined); then, with norm_w [N] defined, out [M, N] = RmsNorm(x, norm_w, eps), or with
  // norm_b [N] also defined, LayerNorm(x, norm_w, norm_b, eps) (out may not alias x). The same
  // contract as Gemm with GemmOutput::kAccumulate followed by that norm, which the default runs; a
  // backend may reduce the projection and normalize in one kernel.
  virtual absl::Status GemmResidualNorm(const Tensor& in, const Tensor& w, const Tensor& bias, const Tensor& x,
                                        const Tensor& norm_w, const Tensor& norm_b, float eps, const Tensor& out);

  // out [M, C] = x · rsqrt(mean(x²) + eps) · (1 + w [C])    (Gemma's offset-form RMSNorm)
  virtual absl::Status RmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& out) = 0;
  // out [M, C] = (x − mean) · rsqrt(var + eps) · w [C] + b [C]
  virtual absl::Status LayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps,
                                 const Tensor& out) = 0;
  // out = a + b, same shapes; or b [C] broadcast over the rows of a [M, C].
  virtual absl::Status Add(const Tensor& a, const Tensor& b, const Tensor& out) = 0;

  // Splits a fused projection qkv [T, (NH + 2·NKV)·HD] (columns q | k | v) into
  // q [T, NH·HD], k [T, NKV·HD], v [T, NKV·HD]. num_heads may be 0 (a K/V-only projection, q is
  // [T, 0]). When `positions` (i32 [T]) is defined, q and k get
  // half-split RoPE at those positions: x = [x1 | x2] → [x1·cos − x2·sin | x2·cos + x1·sin],
  // angle_i = pos / max_wavelength^(2i/HD). k and v may be row views of a KV cache.
  // `positions` may instead be a table from RopeTable (u8 [T, RopeTableBytes(HD)]) of the same
  // head_dim and max_wavelength: the same result, without computing the angles.
  virtual absl::Status SplitQkvRope(const Tensor& qkv, const Tensor& positions, int num_heads,
                                    int num_kv_heads, int head_dim, float max_wavelength, const Tensor& q,
                                    const Tensor& k, const Tensor& v) = 0;

  // SplitQkvRope with each row's K and V scattered into cache rows: row r's k and v go to rows
  // kv_rows[r] of k_cache, v_cache [Tk, NKV·HD] (kv_rows i32 [T], distinct, each in [0, Tk)); q is
  // written in row order. The stacked projection of a batch of episodes, each with its own region
  // of the KV cache, split in one op. A row whose kv_rows entry lies outside [0, Tk) has its K/V
  // dropped (INVALID_ARGUMENT where the backend can read the rows before running).
  virtual absl::Status SplitQkvRopeScatter(const Tensor& qkv, const Tensor& positions, int num_heads,
                                           int num_kv_heads, int head_dim, float max_wavelength, const Tensor& q,
                                           const Tensor& k_cache, const Tensor& v_cache, const Tensor& kv_rows) = 0;

  // The rotations of RoPE at positions i32 [T], for SplitQkvRope and RmsNormQkvRope to reuse:
  // table u8 [T, RopeTableBytes(head_dim)], per row and pair i < HD/2 the (cos, sin) of
  // angle_i as two doubles, computed exactly as those ops compute them from positions, so both
  // give bit-identical results either way (the action expert rotates the same 51 positions in
  // each of its ~200 RoPE splits per Act). An even head_dim and a positive finite max_wavelength.
  virtual absl::Status RopeTable(const Tensor& positions, int head_dim, float max_wavelength, const Tensor& table) = 0;
  static constexpr int64_t RopeTableBytes(int head_dim) { return int64_t{head_dim} / 2 * 2 * 8; }

  // RmsNorm(x) · wᵀ then SplitQkvRope, in one op (the attention input of a Gemma layer):
  // x [T, K], norm_w [K], w [(NH + 2·NKV)·HD, K] (rows q | k | v), positions i32 [T] or a RopeTable
  // (RoPE always),
  // q [T, NH·HD], k, v [T, NKV·HD] (may be KV-cache row views). num_heads may be 0.
  virtual absl::Status RmsNormQkvRope(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                                      const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                                      float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) = 0;

  // out [M, F] = gelu_tanh(gate_up[:, :F]) ⊙ gate_up[:, F:]    for gate_up [M, 2F]
  virtual absl::Status GeluTanhGate(const Tensor& gate_up, const Tensor& out) = 0;

  // out = act(x) elementwise, same shapes (out may be x): act is GemmEpilogue's activation
  // (kNone copies).
  virtual absl::Status Activation(const Tensor& x, GemmEpilogue act, const Tensor& out) = 0;

  // Row-wise softmax of x [R, N] (F32) into out [R, N] (F32).
  virtual absl::Status Softmax(const Tensor& x, const Tensor& out) = 0;

  // Multi-query / grouped-query attention with the mask above:
  // q [Tq, NH·HD], k, v [Tk, NKV·HD], out [Tq, NH·HD]; query head h uses KV head h / (NH / NKV);
  // scores = scale · q·kᵀ, softmax in F32.
  virtual absl::Status Attention(const Tensor& q, const Tensor& k, const Tensor& v, const AttentionMask& mask,
                                 int num_heads, int num_kv_heads, int head_dim, float scale, AttentionImpl impl,
                                 const Tensor& out) = 0;

  // Several independent attention problems of one head layout, each exactly Attention over its own
  // q, k, v, mask and out (lengths may differ): a batch of episodes, each attending to its own region
  // of the KV cache. A backend may run them as one kernel (the CUDA backend: bf16, kFused); the
  // default runs Attention on each in order. No problem's out may overlap another's operands.
  struct AttentionProblem {
    Tensor q, k, v;
    AttentionMask mask;
    Tensor out;
  };
  virtual absl::Status AttentionBatch(absl::Span<const AttentionProblem> problems, int num_heads, int num_kv_heads,
                                      int head_dim, float scale, AttentionImpl impl);

  // Attention straight from a fused projection without RoPE (SigLIP's layers): qkv
  // [n·T, (NH + 2·NKV)·HD] (columns q | k | v, as the q|k|v Gemm leaves them) holds `problems` = n
  // independent problems of T rows each; problem i attends its rows' q to its rows' k and v with
  // `mask` (kv_len [T], key_valid [T] or undefined, the same for all) into rows [i·T, (i+1)·T) of
  // out [n·T, NH·HD]. Exactly SplitQkvRope(qkv, no positions) into the workspace q [n·T, NH·HD],
  // k, v [n·T, NKV·HD], then AttentionBatch of the n problems over those rows: what the default
  // runs. A backend that reads qkv in place (the CUDA backend) need not write q, k and v, so their
  // contents afterwards are unspecified. out may not overlap qkv, q, k or v.
  virtual absl::Status AttentionOfQkv(const Tensor& qkv, int64_t problems, const AttentionMask& mask, int num_heads,
                                      int num_kv_heads, int head_dim, float scale, AttentionImpl impl,
                                      const Tensor& q, const Tensor& k, const Tensor& v, const Tensor& out);

  // Patch embedding of images [N, 3, S, S] (F32, values in [−1, 1]) with conv weight w [D, 3, p, p],
  // bias b [D], stride p, then + pos [T, D] with T = (S/p)²: out [N·T, D], patches row-major.
  virtual absl::Status PatchEmbed(const Tensor& images, const Tensor& w, const Tensor& b, const Tensor& pos,
                                  const Tensor& out) = 0;

  // Image preprocessing: rgb u8 [h, w, 3] of any size → resize-with-pad to out [3, S, S] (F32):
  // scale by 1/max(w/S, h/S), new size int(dim/ratio), bilinear (half-pixel centres, edge clamp),
  // centered black padding (pad0 = (S − new)/2, the remainder bottom/right), mapped x/255·2 − 1.
  virtual absl::Status ResizeWithPad(const Tensor& rgb, const Tensor& out) = 0;

  // Sinusoidal time embedding (spec section 3.2): times F32 [K] → out [K, dim],
  // out = [sin θ_0..θ_{dim/2−1} | cos θ...], θ_i = 2π·t / (min_period·(max_period/min_period)^(i/(dim/2−1))).
  virtual absl::Status TimeEmbedding(const Tensor& times, float min_period, float max_period,
                                     const Tensor& out) = 0;

  // x [H, A] += dt · v [H, A]    (both F32)
  virtual absl::Status EulerUpdate(const Tensor& x, const Tensor& v, float dt) = 0;

  // The whole layer of `op` (backend.h's DecoderLayerOp):
  //   q, k, v = RmsNormQkvRope(x, attn_norm, qkv_w, positions) (k, v into the cache rows);
  //   x += Attention(q, k_cache[:key_rows], v_cache[:key_rows], mask) · o_wᵀ;
  //   x += GeluTanhGate(RmsNorm(x, ffw_norm) · gate_up_wᵀ) · down_wᵀ.
  // The default runs exactly those ops (RmsNormQkvRope, Attention, Gemm accumulate, RmsNormGemm
  // with kGeluTanhGate, Gemm accumulate); a backend may run the layer as one kernel instead.
  virtual absl::Status DecoderLayer(const DecoderLayerOp& op);

 protected:
  // CopyMany past its overlap check; the default runs Copy on each pair in order.
  virtual absl::Status CopyManyChecked(absl::Span<const CopyPair> copies);
  // MarkTime / SecondsBetween past their checks (valid slots; both marked for MarkSeconds).
  virtual absl::Status RecordMark(int slot);
  virtual absl::StatusOr<double> MarkSeconds(int from_slot, int to_slot);

 private:
  std::array<std::chrono::steady_clock::time_point, kTimeSlots> host_marks_{};
  std::array<bool, kTimeSlots> marked_{};
};

// Creates the backend for `device` with weights and activations in `activation_dtype`: the CPU
// reference (F32 only), or the CUDA backend (F32 or BF16) when it was built.
absl::StatusOr<std::unique_ptr<Backend>> CreateBackend(Device device, DType activation_dtype = DType::kF32);

}  // namespace blurr
