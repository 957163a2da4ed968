// The CUDA backend: every Backend op (backend.h) on one NVIDIA GPU, in F32 or BF16 activations.
//
// Beyond the Backend contract, this backend:
//   * computes in the activation dtype given at creation (F32 or BF16; weights and activations in
//     that dtype) with fp32 accumulation and statistics everywhere; GEMMs are cuBLASLt with
//     CUBLAS_COMPUTE_32F (never TF32), so F32 results match the CPU reference to ~1e-6;
//   * enqueues every op on one non-default stream it owns; ops return once enqueued (no host
//     synchronization, no allocation inside an op), Synchronize() waits for the stream, and
//     CopyToHost returns once the data is on the host;
//   * allocates from a private stream-ordered memory pool that keeps freed memory, so repeated
//     small allocations are cheap; MemoryStats counts exactly the bytes requested through
//     AllocateStorage (the backend's own cuBLASLt workspace and op scratch are not counted);
//   * supports graphs: between BeginCapture() and EndCapture() ops are recorded into a CUDA graph;
//     allocation, host copies, Synchronize() and Replay() then fail with FAILED_PRECONDITION, and so
//     does an op whose scratch would have to grow (run it once before capturing);
//   * cannot read mask.kv_len on the host without synchronizing, so kv_len entries are clamped to
//     [0, Tk] on the device instead of rejected (the CPU reference rejects them);
//   * offers the fused attention for head dims 16, 64, 72, 128 and 256 (InvalidArgument otherwise;
//     the naive attention takes any head dim);
//   * reports every CUDA / cuBLASLt failure as INTERNAL naming the call; a sticky CUDA error
//     (illegal address, launch failure, ...) poisons the context, and every later call returns it.
// Not thread-safe: calls on one backend must not overlap (Storage release is the exception: a
// tensor may be dropped on any thread, and may outlive the backend).
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>

#include "absl/status/statusor.h"
#include "engine/backend/backend.h"
#include "engine/core/dtype.h"

namespace blurr {

// The backend for GPU `device_index` (0-based) computing in `activation_dtype` (F32 or BF16).
// UNAVAILABLE without a usable CUDA device, INVALID_ARGUMENT for a bad index or dtype.
absl::StatusOr<std::unique_ptr<Backend>> CreateCudaBackend(int device_index, DType activation_dtype = DType::kBF16);

// Introspection of a CUDA backend, for tests and diagnostics.
struct CudaBackendInfo {
  int device_index = 0;
  int multiprocessors = 0;
  size_t gemm_plans = 0;          // cached cuBLASLt plans
  bool gemm_autotune = true;      // plans time the heuristic's candidates (BLURR_CUDA_LT_AUTOTUNE)
  size_t gemm_tuned_plans = 0;    // plans whose algorithm was chosen by timing
  size_t gemm_retuned_plans = 0;  // of those, plans not on the heuristic's first choice
  size_t gemm_bucket_plans = 0;   // plans that took the choice timed for another M of their bucket
  bool gemm_split_k = true;       // plans of M <= 1024 also time split-K variants (BLURR_CUDA_LT_SPLIT_K)
  size_t gemm_split_k_candidates = 0;  // split-K variants cuBLASLt accepted, over all plans
  size_t gemm_split_k_plans = 0;       // tuned plans that chose one
  size_t scratch_bytes = 0;       // op scratch reserved now (grows outside capture only)
  size_t workspace_bytes = 0;     // cuBLASLt workspace
  bool tc_attention = true;       // the fused attention may use the tensor-core MQA kernel (BLURR_CUDA_TC_ATTENTION)
  int attention_min_tiles_per_split = 2;  // split-KV depth floor (BLURR_CUDA_ATTN_MIN_TILES_PER_SPLIT)
  bool attention_cluster_combine = true;  // split-KV merged in a cluster (BLURR_CUDA_ATTN_CLUSTER_COMBINE)
  bool attention_batch = true;    // AttentionBatch runs as one tensor-core launch in bf16 (BLURR_CUDA_ATTN_BATCH)
  int64_t attention_batch_launches = 0;  // batches it ran so (graph replays not counted)
  int split_residual = 4;         // K slices of DecoderLayer's o / down, into ResidualNorm (BLURR_CUDA_SPLIT_RESIDUAL)
};
// INVALID_ARGUMENT when `backend` is not a CUDA backend.
absl::StatusOr<CudaBackendInfo> GetCudaBackendInfo(const Backend& backend);

}  // namespace blurr
