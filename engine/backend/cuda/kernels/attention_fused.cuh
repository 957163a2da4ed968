// The fused attention kernel: flash-style, one pass over the keys with an online softmax, fp32
// throughout (SIMT FMAs; elements are converted to float when staged in shared memory).
//
// Design. A block of 256 threads owns BM = 64 query rows of one query head h (grid.x query tiles,
// grid.y heads, grid.z key splits) and walks key tiles of BN = 32 keys from its split's first tile
// up to the largest kv_len of its rows. For MQA / GQA the block reads KV head h / (NH / NKV); the
// KV tile is re-read by each query head of the group (from L2). Per key tile:
//   1. stage k, v [32][HD] (keys no row of the tile may see are staged as zeros, so unused cache
//      rows, NaN or not, never enter a product);
//   2. s = scale * q.k for the 64 x 32 tile, 8 per thread (2 rows x 4 keys), masked entries set
//      (not multiplied) to -inf, written to the p tile;
//   3. online softmax, 4 threads per row: new max m' = max(m, tile max), p = exp(s - m'),
//      l = l * exp(m - m') + sum p. While a row has seen nothing visible m' is -inf and exp is
//      taken against 0 instead, so p = 0 and the rescale is exp(-inf) = 0: never NaN;
//   4. o = o * rescale + p.v, each thread owning 4 rows x HD/16 columns in registers.
// At the end o / l is stored (0 for a row with l = 0: a query that sees no key gets zeros), or with
// several splits the unnormalized o and (m, l) go to scratch and a combine kernel (in
// attention_fused.cu) merges the splits: splitting the keys gives short query blocks (the 51 suffix
// rows of pi0) enough blocks to fill the GPU.
//
// This is the correct-first version (issue 5 replaces its bf16 instantiations with tensor-core
// mma.sync tiles; the f32 ones stay SIMT so fp32 results match the CPU reference to ~1e-6).
#pragma once

#include <climits>

#include "engine/backend/cuda/kernels/attention_fused_impl.h"
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {

template <typename T>
struct FlashParams {
  AttentionArgs<T> a;
  int num_splits;
  int tiles_per_split;
  float* partial_o;   // [splits][NH][Tq][HD], when num_splits > 1
  float* partial_ml;  // [splits][NH][Tq][2]
};

// Stages a [kRows, HD] tile into shared memory as float: row r of the tile is row row0 + r of src
// (row stride `stride`, the head's columns at src), stored at dst + r * ld, or zeros where
// keep(r) is false. The loads go out in batches of 16 per thread before any store (out-of-range
// rows read row rows - 1 instead): a loop that stores each load before issuing the next waits one
// round trip per element (measured 2026-12-13: this kernel at 3% of its floor).
template <int kRows, int HD, int kThreads, typename T, typename Keep>
__device__ __forceinline__ void StageTile(const T* src, int64_t stride, int64_t row0, int64_t rows, float* dst,
                                          int ld, Keep keep) {
  constexpr int kBatch = 16;  // loads in flight per thread (bounds the registers)
  constexpr int kIters = (kRows * HD + kThreads - 1) / kThreads;
  const int tid = threadIdx.x;
#pragma unroll 1
  for (int b0 = 0; b0 < kIters; b0 += kBatch) {
    float v[kBatch];
#pragma unroll
    for (int u = 0; u < kBatch; ++u) {
      const int e = min(tid + (b0 + u) * kThreads, kRows * HD - 1);
      const int r = e / HD;
      const int64_t row = row0 + r < rows ? row0 + r : rows - 1;
      v[u] = b0 + u < kIters ? ToFloat(src[row * stride + (e - r * HD)]) : 0.0f;
    }
#pragma unroll
    for (int u = 0; u < kBatch; ++u) {
      const int e = tid + (b0 + u) * kThreads;
      if (b0 + u < kIters && e < kRows * HD) {
        const int r = e / HD;
        dst[r * ld + (e - r * HD)] = keep(r) ? v[u] : 0.0f;
      }
    }
  }
}

template <typename T, int HD>
__global__ void __launch_bounds__(256) FlashAttentionKernel(const __grid_constant__ FlashParams<T> p) {
  using S = FlashShape<HD>;
  constexpr int kBM = S::kBM, kBN = S::kBN, kQS = S::kQS, kVS = S::kVS, kPS = S::kPS, kCols = S::kCols;
  constexpr bool kFullCols = HD % 16 == 0;
  extern __shared__ float smem[];
  float* qs = smem;                  // [kBM][kQS]
  float* ks = qs + kBM * kQS;        // [kBN][kQS]
  float* vs = ks + kBN * kQS;        // [kBN][kVS]
  float* ps = vs + kBN * kVS;        // [kBM][kPS]
  float* row_m = ps + kBM * kPS;     // [kBM]
  float* row_l = row_m + kBM;        // [kBM]
  float* row_alpha = row_l + kBM;    // [kBM]
  int* row_len = reinterpret_cast<int*>(row_alpha + kBM);  // [kBM]
  int* key_ok = row_len + kBM;                              // [kBN]
  __shared__ int kv_max_s;

  const AttentionArgs<T>& a = p.a;
  const int tid = threadIdx.x;
  const int h = blockIdx.y;
  const int g = h / (a.num_heads / a.num_kv_heads);
  const int64_t q_stride = a.q_row_stride;
  const int64_t kv_stride = a.kv_row_stride;
  const int64_t out_stride = int64_t{a.num_heads} * HD;
  const int64_t i0 = static_cast<int64_t>(blockIdx.x) * kBM;

  if (tid < kBM) {
    const int64_t i = i0 + tid;
    row_len[tid] = i < a.tq ? ClampKvLen(a.kv_len[i], a.tk) : 0;
    row_m[tid] = -INFINITY;
    row_l[tid] = 0.0f;
  }
  StageTile<kBM, HD, S::kThreads>(a.q + int64_t{h} * HD, q_stride, i0, a.tq, qs, kQS,
                                  [&](int r) { return i0 + r < a.tq; });
  __syncthreads();
  const KeyTileRange range = BlockKeyTiles(row_len, &kv_max_s, kBN, p.tiles_per_split);
  const int kv_max = range.kv_max;
  const int tile_begin = range.begin;
  const int tile_end = range.end;

  // Thread layouts: scores (2 rows x 4 keys), softmax (4 threads a row), output (4 rows x kCols).
  const int s_row = 2 * (tid / 8);
  const int s_key = tid % 8;  // keys s_key + 8 c
  const int m_row = tid / 4;
  const int m_part = tid % 4;  // keys m_part + 4 c
  const int o_row = 4 * (tid / 16);
  const int o_col = tid % 16;  // columns o_col + 16 c

  float acc[4][kCols];
#pragma unroll
  for (int r = 0; r < 4; ++r) {
#pragma unroll
    for (int c = 0; c < kCols; ++c) acc[r][c] = 0.0f;
  }

  for (int tile = tile_begin; tile < tile_end; ++tile) {
    const int j0 = tile * kBN;
    // 1. stage k and v: the tile's key flags first, then k and v
    if (tid < kBN) {
      const int j = j0 + tid;
      key_ok[tid] = (j < kv_max && (a.key_valid == nullptr || a.key_valid[j] != 0)) ? 1 : 0;
    }
    __syncthreads();
    // Keys no row may see are staged as zeros (their cache rows may hold anything, NaN included).
    auto key_kept = [&](int r) { return key_ok[r] != 0; };
    StageTile<kBN, HD, S::kThreads>(a.k + int64_t{g} * HD, kv_stride, j0, a.tk, ks, kQS, key_kept);
    StageTile<kBN, HD, S::kThreads>(a.v + int64_t{g} * HD, kv_stride, j0, a.tk, vs, kVS, key_kept);
    __syncthreads();
    // 2. masked, scaled scores into the p tile
    {
      float s[2][4];
#pragma unroll
      for (int c = 0; c < 4; ++c) s[0][c] = s[1][c] = 0.0f;
      const float* qa = qs + s_row * kQS;
      const float* qb = qa + kQS;
      const float* kb = ks + s_key * kQS;
#pragma unroll 4
      for (int d = 0; d < HD; ++d) {
        const float q0 = qa[d];
        const float q1 = qb[d];
#pragma unroll
        for (int c = 0; c < 4; ++c) {
          const float kv = kb[c * 8 * kQS + d];
          s[0][c] += q0 * kv;
          s[1][c] += q1 * kv;
        }
      }
#pragma unroll
      for (int r = 0; r < 2; ++r) {
        const int row = s_row + r;
#pragma unroll
        for (int c = 0; c < 4; ++c) {
          const int key = s_key + 8 * c;
          const bool visible = key_ok[key] != 0 && j0 + key < row_len[row];
          ps[row * kPS + key] = visible ? s[r][c] * a.scale : -INFINITY;
        }
      }
    }
    __syncthreads();
    // 3. online softmax: p = exp(s - m'), running max and sum per row
    {
      float* prow = ps + m_row * kPS;
      float mx = -INFINITY;
#pragma unroll
      for (int c = 0; c < kBN / 4; ++c) mx = fmaxf(mx, prow[m_part + 4 * c]);
      mx = fmaxf(mx, __shfl_xor_sync(0xffffffffu, mx, 1));
      mx = fmaxf(mx, __shfl_xor_sync(0xffffffffu, mx, 2));
      const float m_old = row_m[m_row];
      const float m_new = fmaxf(m_old, mx);
      const float m_use = m_new == -INFINITY ? 0.0f : m_new;
      float sum = 0.0f;
#pragma unroll
      for (int c = 0; c < kBN / 4; ++c) {
        const float e = expf(prow[m_part + 4 * c] - m_use);
        prow[m_part + 4 * c] = e;
        sum += e;
      }
      sum += __shfl_xor_sync(0xffffffffu, sum, 1);
      sum += __shfl_xor_sync(0xffffffffu, sum, 2);
      __syncwarp();  // the row's 4 threads have read row_m before part 0 overwrites it
      if (m_part == 0) {
        const float alpha = expf(m_old - m_use);
        row_alpha[m_row] = alpha;
        row_l[m_row] = row_l[m_row] * alpha + sum;
        row_m[m_row] = m_new;
      }
    }
    __syncthreads();
    // 4. o = o * rescale + p v
    {
#pragma unroll
      for (int r = 0; r < 4; ++r) {
        const float alpha = row_alpha[o_row + r];
#pragma unroll
        for (int c = 0; c < kCols; ++c) acc[r][c] *= alpha;
      }
#pragma unroll 4
      for (int j = 0; j < kBN; ++j) {
        float pr[4];
#pragma unroll
        for (int r = 0; r < 4; ++r) pr[r] = ps[(o_row + r) * kPS + j];
#pragma unroll
        for (int c = 0; c < kCols; ++c) {
          const int col = o_col + 16 * c;
          if (kFullCols || col < HD) {
            const float vv = vs[j * kVS + col];
#pragma unroll
            for (int r = 0; r < 4; ++r) acc[r][c] += pr[r] * vv;
          }
        }
      }
    }
    __syncthreads();
  }

#pragma unroll
  for (int r = 0; r < 4; ++r) {
    const int row = o_row + r;
    const int64_t i = i0 + row;
    if (i >= a.tq) continue;
    if (p.num_splits == 1) {
      const float l = row_l[row];
      const float inv = l > 0.0f ? 1.0f / l : 0.0f;
      T* out = a.out + i * out_stride + int64_t{h} * HD;
#pragma unroll
      for (int c = 0; c < kCols; ++c) {
        const int col = o_col + 16 * c;
        if (kFullCols || col < HD) out[col] = FromFloat<T>(acc[r][c] * inv);
      }
    } else {
      const int64_t prow = (static_cast<int64_t>(blockIdx.z) * a.num_heads + h) * a.tq + i;
      float* po = p.partial_o + prow * HD;
#pragma unroll
      for (int c = 0; c < kCols; ++c) {
        const int col = o_col + 16 * c;
        if (kFullCols || col < HD) po[col] = acc[r][c];
      }
      if (o_col == 0) {
        p.partial_ml[prow * 2] = row_m[row];
        p.partial_ml[prow * 2 + 1] = row_l[row];
      }
    }
  }
}

template <typename T, int HD>
cudaError_t LaunchFlash(const AttentionArgs<T>& args, const FusedAttentionPlan& plan, float* scratch,
                        cudaStream_t stream) {
  using S = FlashShape<HD>;
  const int64_t q_tiles = (args.tq + S::kBM - 1) / S::kBM;
  const int64_t k_tiles = (args.tk + S::kBN - 1) / S::kBN;
  if (q_tiles > INT_MAX || args.num_heads > 65535 || plan.num_splits < 1 || plan.num_splits > 65535) {
    return cudaErrorInvalidValue;
  }
  FlashParams<T> p;
  p.a = WithRowStrides(args);
  p.num_splits = plan.num_splits;
  p.tiles_per_split = plan.num_splits > 1 ? plan.tiles_per_split : static_cast<int>(k_tiles);
  p.partial_o = nullptr;
  p.partial_ml = nullptr;
  if (plan.num_splits > 1) {
    if (scratch == nullptr || plan.tiles_per_split < 1) return cudaErrorInvalidValue;
    p.partial_o = scratch;
    p.partial_ml = scratch + static_cast<size_t>(plan.num_splits) * args.num_heads * args.tq * HD;
  }
  const dim3 grid(static_cast<unsigned>(q_tiles), static_cast<unsigned>(args.num_heads),
                  static_cast<unsigned>(plan.num_splits));
  FlashAttentionKernel<T, HD><<<grid, S::kThreads, S::kSmemBytes, stream>>>(p);
  return cudaGetLastError();
}

template <typename T, int HD>
cudaError_t SetFlashSharedMemory() {
  return cudaFuncSetAttribute(FlashAttentionKernel<T, HD>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                              static_cast<int>(FlashShape<HD>::kSmemBytes));
}

// Explicit instantiations for one head dim, both element types (one attention_fused_hd<HD>.cu each).
#define BLURR_INSTANTIATE_FLASH(HD)                                                                             \
  template cudaError_t LaunchFlash<float, HD>(const AttentionArgs<float>&, const FusedAttentionPlan&, float*,   \
                                              cudaStream_t);                                                    \
  template cudaError_t LaunchFlash<bf16, HD>(const AttentionArgs<bf16>&, const FusedAttentionPlan&, float*,     \
                                             cudaStream_t);                                                     \
  template cudaError_t SetFlashSharedMemory<float, HD>();                                                       \
  template cudaError_t SetFlashSharedMemory<bf16, HD>();

}  // namespace blurr::gpu
