// Internals of the fused attention shared by attention_fused.cu (plan, dispatch, combine) and the
// per-head-dim instantiation files attention_fused_hd*.cu (which include attention_fused.cuh, the
// kernel itself). Only declarations and compile-time shapes here, so the dispatcher does not
// instantiate the kernel.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>
#include <cstdint>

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

// The tensor-core kernel in bf16 (attention_mqa_tc.cu): multi-query, grouped-query and multi-head
// attention, head dims 64, 72, 128 and 256. It folds the query heads of each KV head into rows
// (blocks of 64 of the Tq·G rows, one grid row per KV head) and writes split-KV partials in the
// layout above, so the combine kernel serves both.
bool MqaTensorCoreAttention(bool bf16_operands, int num_heads, int num_kv_heads, int head_dim);
// Its 16-byte loads need q, k, v and out 16-byte aligned (row views of the arena are).
inline bool MqaOperandsAligned(const void* q, const void* k, const void* v, const void* out) {
  return ((reinterpret_cast<uintptr_t>(q) | reinterpret_cast<uintptr_t>(k) | reinterpret_cast<uintptr_t>(v) |
           reinterpret_cast<uintptr_t>(out)) %
          16) == 0;
}
// ... and row strides (AttentionArgs', 0 for dense) of whole 16-byte units.
inline bool MqaRowStridesAligned(int64_t q_row_stride, int64_t kv_row_stride) {
  return q_row_stride % 8 == 0 && kv_row_stride % 8 == 0;
}
int64_t MqaAttentionBlocks(int64_t tq, int num_heads, int num_kv_heads);
size_t MqaAttentionSmemBytes(int head_dim);
cudaError_t LaunchMqaAttention(const AttentionArgs<bf16>& args, const FusedAttentionPlan& plan, float* scratch,
                               cudaStream_t stream);
cudaError_t InitMqaAttention();

// Defined in attention_fused.cuh, instantiated in attention_fused_hd<HD>.cu.
template <typename T, int HD>
cudaError_t LaunchFlash(const AttentionArgs<T>& args, const FusedAttentionPlan& plan, float* scratch,
                        cudaStream_t stream);
template <typename T, int HD>
cudaError_t SetFlashSharedMemory();

}  // namespace blurr::gpu
