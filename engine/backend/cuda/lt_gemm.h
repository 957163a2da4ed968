// LtGemm: every GEMM of the CUDA backend, through cuBLASLt, with its plans cached.
//
// Row-major y [M, N] = x [M, K] · w [N, K]ᵀ is the column-major product yᵀ [N, M] = w · xᵀ where
// w, stored row-major [N, K], is the column-major K x N matrix A (used transposed, lda = K) and x
// is the column-major K x M matrix B (ldb = K); D = C = yᵀ with ldd = N. This "TN" form is the
// layout cuBLASLt's Hopper kernels prefer, and the bias vector (length N = rows of D) broadcasts
// over the output features as the row-major contract wants.
//
// Numerics: CUBLAS_COMPUTE_32F with fp32 scale for both bf16 and f32 operands (never TF32), so f32
// GEMMs match an fp32 sgemm to ~1e-6. A/B are the activation dtype (the backend converts an f32 x
// first); C/D (and the bias) are y's dtype, bf16 or f32: bf16 x bf16 -> f32 is a native cuBLASLt
// combination, used for v_t.
//
// Plans: one per (M, N, K, dtypes, bias?, gelu?, accumulate?, pointer alignments), holding the
// matmul descriptor, the three layouts and the chosen algorithm, created on first use and reused
// for the life of the backend (never re-created per call). With autotuning (the default) the
// algorithm is the fastest of the heuristic's first kCandidates, each timed on the plan's own shape
// on a private stream (its output in a temporary buffer, the L2 flushed before every timed run, as
// the weights of an Act come from HBM). For M up to kSplitKMaxM (every GEMM of a batch-1 pi0 Act:
// the expert's 51 rows, SigLIP's 256 per camera, the prefix's ~300-820) the timed set also holds
// split-K variants of the heuristic's first kSplitKBases candidates (K split 2, 4, 8 or 16 ways,
// slices of at least kSplitKMinSlice, reduced in fp32 in the workspace, else in order in place:
// both deterministic), each validated by cublasLtMatmulAlgoCheck and within the workspace: at these
// M the output has too few tiles for 132 SMs (M = 51: 10-35% of HBM bandwidth measured; the
// prefix's o projection at M = 304 is ~48 tiles of 128 x 128), and splitting K is how the library
// fills them. Without autotuning, or while the caller's stream is capturing (a capture enqueues
// nothing that runs), it is the heuristic's first, and a plan made during a
// capture is timed at its first use outside one. Timing synchronizes the caller's stream first
// (once per plan: at a model's first Act), so the timed runs have the GPU to themselves. Timing
// happens once per M bucket (TuneBucket: M rounded up to 1/8 of its power of two, at least 8), not
// once per M: a plan whose bucket was timed before takes the algorithm chosen there, once
// cublasLtMatmulAlgoCheck accepts it for the new M, untimed. Why: the M of a prefix is the number
// of image and instruction tokens, and of a batched pass the sum over its robots, so a server meets
// new Ms as long as it runs (a new instruction length, a new mix of robots); each would stop the
// stream for the timing (~0.5 s per pass shape) in the middle of serving. The
// alignments are part of the key because the heuristic only offers algorithms valid for the
// alignment it was told (cuBLASLt assumes 256-byte pointers otherwise; row views of a tensor are
// less aligned). Per call only the bias pointer is written into the cached descriptor. A fused
// GELU (CUBLASLT_EPILOGUE_GELU[_BIAS]) that the heuristic cannot serve falls back to a plain
// plan, and Run() reports that the caller must apply the activation itself; a problem with no
// algorithm at all is cached as unsupported and reported so, and the caller runs its own kernel
// (the heuristic is asked once per key either way).
//
// Not thread-safe: the backend serializes its ops.
#pragma once

#include <cublasLt.h>
#include <cuda_runtime.h>

#include <cstddef>
#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace blurr::cuda_internal {

struct LtGemmArgs {
  int64_t m = 0, n = 0, k = 0;               // all > 0
  cudaDataType_t ab_type = CUDA_R_32F;       // x and w
  cudaDataType_t cd_type = CUDA_R_32F;       // y and bias
  const void* w = nullptr;                   // [N, K]
  const void* x = nullptr;                   // [M, K]
  void* y = nullptr;                         // [M, N]
  const void* bias = nullptr;                // [N] in cd_type, or null
  bool accumulate = false;                   // y += ... (beta = 1)
  bool gelu = false;                         // ask for the fused gelu-tanh epilogue
  // K split into this many equal slices, each product into its own [M, N] of y (y is then
  // [k_splits, M, N], slice s at y + s·M·N; no bias, gelu or accumulate): one strided-batched
  // matmul whose reduction the caller fuses into its next kernel (CudaBackend's ResidualNorm).
  int k_splits = 1;
};

class LtGemm {
 public:
  // The workspace (device memory of `workspace_bytes`) stays owned by the caller and must outlive
  // this object and every graph that captured a Run().
  // `autotune`: time the heuristic's candidates per plan (above) instead of taking its first;
  // `split_k`: add the split-K variants to the timed candidates of plans of M <= kSplitKMaxM.
  // The candidates are timed after an L2 flush (the weights are cold in an Act).
  static absl::StatusOr<std::unique_ptr<LtGemm>> Create(void* workspace, size_t workspace_bytes, bool autotune,
                                                        bool split_k = true);
  ~LtGemm();
  LtGemm(const LtGemm&) = delete;
  LtGemm& operator=(const LtGemm&) = delete;

  enum class Outcome {
    kDone,                 // enqueued, epilogue complete (the gelu fused when asked)
    kDoneApplyActivation,  // enqueued without the asked-for gelu: the caller applies it
    kUnsupported,          // nothing enqueued: cuBLASLt has no algorithm for this problem
  };
  // Enqueues the GEMM on `stream`.
  absl::StatusOr<Outcome> Run(const LtGemmArgs& args, cudaStream_t stream);

  size_t num_plans() const { return plans_.size(); }
  // Plans whose algorithm was chosen by timing, and of those, how many are not the heuristic's first.
  size_t num_tuned_plans() const { return tuned_plans_; }
  // Plans that took the algorithm timed for another M of their bucket instead of timing their own.
  size_t num_bucket_plans() const { return bucket_plans_; }
  // The M bucket whose timing a plan of `m` rows shares: m rounded up to a multiple of
  // max(8, 2^floor(log2 m) / 8) (51 -> 56, 304 -> 320, 816 -> 832, 4864 -> 5120).
  static int64_t TuneBucket(int64_t m);
  size_t num_retuned_plans() const { return retuned_plans_; }
  // Split-K variants added to plans' candidates, and tuned plans that chose one.
  size_t num_split_k_candidates() const { return split_k_candidates_; }
  size_t num_split_k_plans() const { return split_k_plans_; }

  static constexpr int kCandidates = 16;  // heuristic results timed per plan
  static constexpr int64_t kSplitKMaxM = 1024;
  static constexpr int kSplitKBases = 4;
  static constexpr int64_t kSplitKMinSlice = 256;

 private:
  struct Key {
    int64_t m, n, k;
    int ab_type, cd_type;
    bool has_bias, gelu, accumulate;
    uint16_t align_w, align_x, align_y, align_bias;
    int k_splits;
    friend bool operator==(const Key&, const Key&) = default;
    template <typename H>
    friend H AbslHashValue(H h, const Key& key) {
      return H::combine(std::move(h), key.m, key.n, key.k, key.ab_type, key.cd_type, key.has_bias, key.gelu,
                        key.accumulate, key.align_w, key.align_x, key.align_y, key.align_bias, key.k_splits);
    }
  };
  // A cached problem: the matmul descriptor, the three layouts and the chosen algorithm.
  struct Plan {
    cublasLtMatmulDesc_t desc = nullptr;
    // With k_splits S > 1 each layout is a batch of S: A and B of K/S rows (ld K, batch stride
    // K/S elements), C = D of batch stride M·N.
    cublasLtMatrixLayout_t w_layout = nullptr;  // A: K x N, ld K
    cublasLtMatrixLayout_t x_layout = nullptr;  // B: K x M, ld K
    cublasLtMatrixLayout_t y_layout = nullptr;  // C = D: N x M, ld N
    cublasLtMatmulAlgo_t algo = {};
    // The heuristic's candidates (algo = candidates[0] until timed) and whether they were timed.
    std::vector<cublasLtMatmulHeuristicResult_t> candidates;
    size_t first_split_k = SIZE_MAX;  // candidates from here on are our split-K variants
    bool tuned = false;
    bool has_bias = false;
    bool gelu_fused = false;
    bool supported = true;  // false: the heuristic found nothing (desc and layouts may be null)
    Plan() = default;
    Plan(const Plan&) = delete;
    Plan& operator=(const Plan&) = delete;
    ~Plan();
  };

  LtGemm(cublasLtHandle_t handle, void* workspace, size_t workspace_bytes, bool autotune, bool split_k)
      : handle_(handle),
        workspace_(workspace),
        workspace_bytes_(workspace_bytes),
        autotune_(autotune),
        split_k_(split_k) {}
  // Builds a plan; NOT_FOUND when the heuristic offers no algorithm.
  absl::StatusOr<std::unique_ptr<Plan>> MakePlan(const Key& key, const void* bias, bool gelu);
  // Appends the split-K variants of plan's first candidates that cuBLASLt accepts for `k`.
  void AddSplitKCandidates(Plan& plan, int64_t k);
  // One cublasLtMatmul of `plan` with `algo` on args' operands into y (C = D = y), on `stream`.
  cublasStatus_t Enqueue(const Plan& plan, const cublasLtMatmulAlgo_t& algo, const LtGemmArgs& args, void* y,
                         cudaStream_t stream);
  // Times plan's candidates on args' operands (outputs to a temporary buffer) and keeps the fastest.
  absl::Status Tune(Plan& plan, const LtGemmArgs& args, cudaStream_t stream);

  cublasLtHandle_t handle_;
  void* workspace_;
  size_t workspace_bytes_;
  bool autotune_;
  bool split_k_;
  cudaStream_t tune_stream_ = nullptr;  // created at the first Tune
  size_t tuned_plans_ = 0;
  size_t retuned_plans_ = 0;
  size_t split_k_candidates_ = 0;
  size_t split_k_plans_ = 0;
  absl::flat_hash_map<Key, std::unique_ptr<Plan>> plans_;
  // The timed choice per M bucket: keys with m = TuneBucket(m).
  absl::flat_hash_map<Key, cublasLtMatmulAlgo_t> bucket_algos_;
  size_t bucket_plans_ = 0;
};

}  // namespace blurr::cuda_internal
