// Internals of the fused attention shared by attention_fused.cu (plan, dispatch, combine) and the
// per-head-dim instantiation files attention_fused_hd*.cu (which include attention_fused.cuh, the
// kernel itself). Only declarations and compile-time shapes here, so the dispatcher does not
// instantiate the kernel.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>

#include "engine/backend/cuda/kernels/kernels.h"

namespace blurr::gpu {

// Tile geometry of the fused kernel for head dim HD. Shared memory, in floats:
//   q tile [BM][HD+1] | k tile [BN][HD+1] | v tile [BN][HD] | p tile [BM][BN+4] |
//   row max, row sum, row rescale [BM] each | row kv_len [BM] (int) | key ok [BN] (int)
// The odd q/k strides and the BN+4 p stride keep every shared access of the thread layouts in
// attention_fused.cuh free of bank conflicts.
template <int HD>
struct FlashShape {
  static constexpr int kBM = kFusedQueryTile;  // 64 query rows
  static constexpr int kBN = kFusedKeyTile;    // 32 keys
  static constexpr int kThreads = 256;
  static constexpr int kCols = (HD + 15) / 16;  // output columns per thread (16 column lanes)
  static constexpr int kQS = HD + 1;            // q and k tile stride
  static constexpr int kVS = HD;                // v tile stride
  static constexpr int kPS = kBN + 4;           // p tile stride
  static constexpr size_t kSmemFloats = size_t{kBM} * kQS + size_t{kBN} * kQS + size_t{kBN} * kVS +
                                        size_t{kBM} * kPS + 4 * size_t{kBM} + kBN;
  static constexpr size_t kSmemBytes = kSmemFloats * sizeof(float);
  static_assert(HD % 2 == 0, "odd q/k strides need an even head dim");
  static_assert(kThreads == 256 && kBM == 64 && kBN == 32, "the thread layouts assume 256 threads, 64 x 32 tiles");
};

// Split-KV partials in scratch: o [splits][NH][Tq][HD] then (max, sum) [splits][NH][Tq][2], F32.
inline size_t FlashPartialFloats(int splits, int num_heads, long long tq, int head_dim) {
  return static_cast<size_t>(splits) * static_cast<size_t>(num_heads) * static_cast<size_t>(tq) *
         static_cast<size_t>(head_dim + 2);
}

// Defined in attention_fused.cuh, instantiated in attention_fused_hd<HD>.cu.
template <typename T, int HD>
cudaError_t LaunchFlash(const AttentionArgs<T>& args, const FusedAttentionPlan& plan, float* scratch,
                        cudaStream_t stream);
template <typename T, int HD>
cudaError_t SetFlashSharedMemory();

}  // namespace blurr::gpu
