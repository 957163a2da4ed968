// Launchers of the CUDA backend's kernels: free functions over raw device pointers that enqueue
// work on `stream` and return the launch's cudaError_t. They know nothing of Tensor, Status or
// absl; CudaBackend (cuda_backend.cc) validates shapes and dtypes, turns errors into absl::Status,
// and dispatches the element type T (float or __nv_bfloat16) to these templates, whose explicit
// instantiations live in the .cu files next to this header.
//
// Shared rules:
//   * Arrays are contiguous row-major; shape letters as in backend.h (M rows, C width, T tokens,
//     NH / NKV heads, HD head dim, F MLP width, S image side, p patch side, D embedding width).
//   * Statistics, softmax and accumulation are fp32; RoPE angles and rotations, the time embedding
//     and the resize taps are computed in double, exactly as the CPU reference does.
//   * A launcher with no work (a zero dimension) enqueues nothing and returns cudaSuccess.
//   * No launcher allocates or synchronizes: all are safe inside CUDA graph capture.
//   * Each kernel writes every element of its outputs exactly once and nothing outside them.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cstddef>
#include <cstdint>
#include <initializer_list>

namespace blurr::gpu {

using bf16 = __nv_bfloat16;

// The elementwise activation applied by Activation and by the GEMM post-pass.
enum class Act : uint8_t { kNone, kGeluTanh, kSilu };

// Whether `p` may be read and written in 16-byte vectors.
inline bool Aligned16(const void* p) { return reinterpret_cast<uintptr_t>(p) % 16 == 0; }

// ---- elementwise (elementwise.cu) -----------------------------------------------------------
// out[i] = TOut(in[i]) for i < n (float <-> bf16, round to nearest even).
template <typename TIn, typename TOut>
cudaError_t Convert(const TIn* in, int64_t n, TOut* out, cudaStream_t stream);
// out [M, C] = a [M, C] + b, with b [C] broadcast over rows when broadcast_b, else b [M, C].
// out may alias a or b.
template <typename T>
cudaError_t Add(const T* a, const T* b, int64_t m, int64_t c, bool broadcast_b, T* out, cudaStream_t stream);
// out[i] = act(x[i]) for i < n (kNone copies). out may alias x.
template <typename T>
cudaError_t Activation(const T* x, int64_t n, Act act, T* out, cudaStream_t stream);
// out [M, F] = gelu_tanh(gate_up[:, :F]) * gate_up[:, F:]  for gate_up [M, 2F].
template <typename T>
cudaError_t GeluTanhGate(const T* gate_up, int64_t m, int64_t f, T* out, cudaStream_t stream);
// x[i] += dt * v[i] (no fused multiply-add, as the CPU reference).
cudaError_t EulerUpdate(float* x, const float* v, int64_t n, float dt, cudaStream_t stream);
// Up to kMaxCopyRegions device-to-device copies in one launch (an Act's per-episode caches: ~40
// small copies that would otherwise each be a cudaMemcpyAsync). No region's dst may overlap another
// region. 16-byte words where a region's src, dst and size allow, single bytes otherwise.
struct CopyRegion {
  const void* src;
  void* dst;
  int64_t bytes;
};
constexpr int kMaxCopyRegions = 64;
cudaError_t CopyRegions(const CopyRegion* regions, int count, cudaStream_t stream);

// ---- GEMM fallback (gemm_fallback.cu) ------------------------------------------------------
// y [M, N] = act(x [M, K] . w [N, K]^T + bias), or y += x w^T + bias when accumulate (act kNone);
// bias [N] may be null; K may be 0. A plain SIMT kernel for what cuBLASLt declines.
// Instantiated for (TAB, TY) = (float, float), (bf16, bf16), (bf16, float).
template <typename TAB, typename TY>
cudaError_t GemmFallback(const TAB* x, const TAB* w, const TY* bias, int64_t m, int64_t n, int64_t k,
                         bool accumulate, Act act, TY* y, cudaStream_t stream);

// ---- norms (norm.cu) -------------------------------------------------------------------------
// out [M, C] = x * rsqrt(mean(x^2) + eps) * (1 + w). out may alias x.
template <typename T>
cudaError_t RmsNorm(const T* x, const T* w, float eps, int64_t m, int64_t c, T* out, cudaStream_t stream);
// The residual add of a K-split projection and the norm after it, one block per row (bf16):
// x [M, C] += partials[0] + ... + partials[splits - 1] (fp32 partials [splits, M, C] summed in
// split order, rounded to bf16 once, as a GEMM's beta = 1 epilogue rounds); then, when w is set,
// out [M, C] = RmsNorm(new x, w) as RmsNorm below computes it from the stored bf16 x. Takes
// C % 8 == 0, C <= 8192 and 16-byte aligned pointers (ResidualNormTakes); out may not alias x.
struct ResidualNormArgs {
  const float* partials = nullptr;
  int splits = 1;
  bf16* x = nullptr;
  const bf16* w = nullptr;
  float eps = 0.0f;
  int64_t m = 0, c = 0;
  bf16* out = nullptr;
};
bool ResidualNormTakes(int64_t c, std::initializer_list<const void*> ptrs);
cudaError_t ResidualNorm(const ResidualNormArgs& args, cudaStream_t stream);
// out [M, C] = (x - mean) * rsqrt(var + eps) * w + b, two-pass variance. out may alias x.
template <typename T>
cudaError_t LayerNorm(const T* x, const T* w, const T* b, float eps, int64_t m, int64_t c, T* out, cudaStream_t stream);

// ---- RoPE (rope.cu) --------------------------------------------------------------------------
// qkv [T, (NH + 2 NKV) HD] -> q [T, NH HD], k, v [T, NKV HD]; half-split RoPE on q and k at
// positions [T] unless positions is null (HD even then), or with the rotations of `table`
// (RopeTable's, [T][HD/2] (cos, sin)) when it is not null: bit-identical results. NH may be 0.
// With kv_rows (i32 [T], device) row r's K and V go to rows kv_rows[r] of k and v (kv_cap rows;
// a row outside [0, kv_cap) is dropped) instead of row r.
template <typename T>
cudaError_t SplitQkvRope(const T* qkv, const int32_t* positions, const double2* table, int64_t t, int num_heads,
                         int num_kv_heads, int head_dim, float max_wavelength, T* q, T* k, T* v, cudaStream_t stream,
                         const int32_t* kv_rows = nullptr, int64_t kv_cap = 0);
// table [T][HD/2] = (cos, sin) of positions[r] / max_wavelength^(2i/HD), computed as SplitQkvRope
// computes them (one thread per pair).
cudaError_t RopeTable(const int32_t* positions, int64_t t, int head_dim, float max_wavelength, double2* table,
                      cudaStream_t stream);

// ---- softmax (softmax.cu) --------------------------------------------------------------------
// Row-wise softmax of x [R, N] into out (may alias x); a row that is all -inf becomes zeros.
cudaError_t SoftmaxRows(const float* x, int64_t rows, int64_t n, float* out, cudaStream_t stream);

// ---- attention (attention_naive.cu, attention_fused*.cu) ------------------------------------
// q [Tq, NH HD], k, v [Tk, NKV HD], out [Tq, NH HD]; query head h reads KV head h / (NH / NKV).
// Query i sees key j iff j < clamp(kv_len[i], 0, Tk) and (key_valid == null or key_valid[j] != 0);
// a query that sees no key gets zeros. Keys no query of a tile can see are never read into the
// arithmetic (a NaN there does not leak).
template <typename T>
struct AttentionArgs {
  const T* q = nullptr;
  const T* k = nullptr;
  const T* v = nullptr;
  T* out = nullptr;
  const int32_t* kv_len = nullptr;     // [Tq]
  const uint8_t* key_valid = nullptr;  // [Tk] or null
  int64_t tq = 0;
  int64_t tk = 0;
  int num_heads = 0;
  int num_kv_heads = 0;
  int head_dim = 0;
  float scale = 1.0f;
  // Elements from one row of q to the next, and of k and v (one stride for both); 0 means dense
  // (NH·HD, NKV·HD). Larger strides read q, k and v as column views of a fused q|k|v projection
  // [T, (NH + 2·NKV)·HD] without splitting it. out is always dense [Tq, NH·HD].
  int64_t q_row_stride = 0;
  int64_t kv_row_stride = 0;
  // AttentionFused may run the tensor-core kernel (bf16, any grouping of heads, head dim 64, 72,
  // 128 or 256, 16-byte aligned operands and row strides); false keeps the SIMT kernel for every
  // problem.
  bool tensor_cores = true;
};

// args with its zero row strides replaced by the dense ones (what the kernels read).
template <typename T>
AttentionArgs<T> WithRowStrides(AttentionArgs<T> args) {
  if (args.q_row_stride == 0) args.q_row_stride = int64_t{args.num_heads} * args.head_dim;
  if (args.kv_row_stride == 0) args.kv_row_stride = int64_t{args.num_kv_heads} * args.head_dim;
  return args;
}

// Scratch the naive attention needs: the F32 scores [NH, Tq, Tk].
size_t AttentionNaiveScratchBytes(int64_t tq, int64_t tk, int num_heads);
// Materialized scores (scale q k^T, masked to -inf) -> row softmax -> P v. Any head_dim.
template <typename T>
cudaError_t AttentionNaive(const AttentionArgs<T>& args, float* scores, cudaStream_t stream);

// The fused (flash-style, online softmax) kernel exists for these head dims only.
bool FusedAttentionSupportsHeadDim(int head_dim);
inline constexpr int kFusedQueryTile = 64;  // query rows per block
inline constexpr int kFusedKeyTile = 32;    // keys per inner iteration
// How a fused attention call is split over the keys (split-KV, for short query blocks).
struct FusedAttentionPlan {
  int num_splits = 1;        // >1: partial results go to scratch and a combine kernel merges them
  int tiles_per_split = 0;   // key tiles of kFusedKeyTile keys per split
  size_t scratch_bytes = 0;  // needed when num_splits > 1 without the cluster combine
  // The tensor-core kernel's splits of a row block run as one thread-block cluster and merge in
  // distributed shared memory: one kernel, no scratch, at most kMaxClusterSplits splits.
  bool cluster_combine = false;
};
inline constexpr int kMaxClusterSplits = 8;  // the portable cluster size
// Problems of fewer row blocks (before splitting) keep the combine kernel.
inline constexpr int kClusterCombineMinBlocks = 16;
// The choices PlanFusedAttention may make (the backend's switches).
struct FusedAttentionPlanOptions {
  // Every split at least this many key tiles deep (1: as many splits as fill the GPU; more trades
  // parallelism for less split-KV partial traffic: every split writes an fp32 [rows, HD] partial).
  int min_tiles_per_split = 1;
  // A split tensor-core problem of at least `cluster_min_blocks` row blocks merges its splits
  // inside the kernel (FusedAttentionPlan::cluster_combine): at most kMaxClusterSplits splits and
  // no scratch.
  bool cluster_combine = false;
  int cluster_min_blocks = kClusterCombineMinBlocks;
};
// Chooses the split for a device of `num_sms` multiprocessors, never needing more scratch than
// `max_scratch_bytes` (falls back to fewer splits, down to 1 which needs none). bf16 problems of
// head dim 64, 72, 128 or 256 with q/k/v/out 16-byte aligned and row strides of whole 16-byte
// units (`bf16_operands` says bf16 and both alignments: MqaOperandsAligned, MqaRowStridesAligned)
// run the tensor-core kernel, whose blocks are 64 of the Tq·G folded rows of one KV head: the plan
// counts those.
FusedAttentionPlan PlanFusedAttention(int64_t tq, int64_t tk, int num_heads, int num_kv_heads, int head_dim,
                                      bool bf16_operands, int num_sms, size_t max_scratch_bytes,
                                      const FusedAttentionPlanOptions& options = {});
// Runs the fused kernel with `plan`; `scratch` holds plan.scratch_bytes (may be null when 1 split).
template <typename T>
cudaError_t AttentionFused(const AttentionArgs<T>& args, const FusedAttentionPlan& plan, float* scratch,
                           cudaStream_t stream);
// Raises the dynamic shared-memory limit of every fused-kernel instantiation on the current
// device; fails (cudaErrorInvalidValue) when the device cannot give one of them enough.
cudaError_t InitFusedAttention();

// ---- batched attention (attention_mqa_tc.cu) ------------------------------------------------------
// Several independent problems of one head layout, each as AttentionArgs (its own q, k, v, out,
// kv_len, key_valid, Tq and Tk), in one launch of the bf16 tensor-core kernel: the row blocks of
// all problems side by side along the grid's x, one split-KV depth for all (a problem with fewer
// key tiles leaves its later splits empty), the splits of a row block merged inside its
// thread-block cluster (no scratch, no combine kernel). The attention of a batch of robots, each
// over its own region of the KV cache, per layer.
inline constexpr int kMaxAttentionBatch = 32;
struct AttentionBatchProblem {
  const bf16* q = nullptr;
  const bf16* k = nullptr;
  const bf16* v = nullptr;
  bf16* out = nullptr;
  const int32_t* kv_len = nullptr;     // [tq]
  const uint8_t* key_valid = nullptr;  // [tk] or null
  int64_t tq = 0;
  int64_t tk = 0;
  int64_t q_row_stride = 0;  // as AttentionArgs': 0 means dense
  int64_t kv_row_stride = 0;
};
// Whether the batch kernel takes these problems: a head layout and head dim of the tensor-core
// kernel, 1..kMaxAttentionBatch problems each of at least one query, operands 16-byte aligned and
// row strides whole 16-byte units, counts within the kernels' int arithmetic and the grid.
bool AttentionBatchSupported(const AttentionBatchProblem* problems, int count, int num_heads, int num_kv_heads,
                             int head_dim);
struct AttentionBatchPlan {
  int num_splits = 1;       // 1..kMaxClusterSplits
  int tiles_per_split = 0;  // key tiles (kFusedKeyTile keys) per split
};
// Splits the longest problem's keys so the batch's row blocks fill `num_sms` multiprocessors, at
// most kMaxClusterSplits splits of at least `min_tiles_per_split` tiles each. The splits merge only
// in a cluster: without `cluster_combine`, one split over every key.
AttentionBatchPlan PlanAttentionBatch(const AttentionBatchProblem* problems, int count, int num_heads,
                                      int num_kv_heads, int head_dim, int num_sms, int min_tiles_per_split,
                                      bool cluster_combine);
// Runs the batch (AttentionBatchSupported must hold) with `plan`.
cudaError_t AttentionFusedBatch(const AttentionBatchProblem* problems, int count, int num_heads, int num_kv_heads,
                                int head_dim, float scale, const AttentionBatchPlan& plan, cudaStream_t stream);

// ---- images (image.cu) ------------------------------------------------------------------------
// rgb u8 [h, w, 3] -> out [3, S, S]: bilinear (half-pixel centres, edge clamp) into the
// resized_h x resized_w box at (pad_top, pad_left), -1 elsewhere, values x/255*2-1. The
// geometry comes from the host (ratio and int() truncation as the CPU reference computes them).
struct ResizeGeometry {
  int64_t h = 0, w = 0, size = 0;
  int64_t resized_h = 0, resized_w = 0, pad_top = 0, pad_left = 0;
};
cudaError_t ResizeWithPad(const uint8_t* rgb, const ResizeGeometry& g, float* out, cudaStream_t stream);
// images f32 [N, 3, S, S] -> patches [N (S/p)^2, 3 p p] (channel-major within a patch).
template <typename T>
cudaError_t Im2Col(const float* images, int64_t n, int64_t s, int64_t p, T* patches, cudaStream_t stream);
// out [rows, D] = b [D] + pos [rows % tokens, D].
template <typename T>
cudaError_t BiasPlusPositions(const T* b, const T* pos, int64_t rows, int64_t tokens, int64_t d, T* out,
                              cudaStream_t stream);

// ---- time embedding (time_embedding.cu) -----------------------------------------------------
// out [K, dim] = [sin theta | cos theta], theta_i = 2 pi t / (min_p (max_p/min_p)^(i/(dim/2-1))),
// computed in double.
template <typename T>
cudaError_t TimeEmbedding(const float* times, int64_t count, int64_t dim, float min_period, float max_period,
                          T* out, cudaStream_t stream);

// ---- device checks ----------------------------------------------------------------------------
// cudaSuccess when this binary has machine code for the current device (a trivial kernel's
// attributes can be read), else the error (cudaErrorNoKernelImageForDevice, ...).
cudaError_t CheckKernelImage();

}  // namespace blurr::gpu
