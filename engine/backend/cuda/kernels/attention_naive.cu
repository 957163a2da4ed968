// Naive attention: materialized F32 scores [NH, Tq, Tk], a row softmax, then P v.
//
// Design: the reference formulation, kept deliberately plain (it is the `naive` baseline the fused
// kernel is measured against). Three launches:
//   1. scores[h, i, j] = visible(i, j) ? scale * q_i.k_j : -inf, a 32x32 output tile per block of
//      256 threads (4 outputs each), q and k staged through shared memory in 32-wide chunks of the
//      head dim and converted to float there; any head dim.
//   2. SoftmaxRows over the NH*Tq rows (all -inf rows -> zeros, so a query that sees no key ends as
//      zeros).
//   3. out[i, h] = sum_j P[h, i, j] v_j, a 32 (queries) x 32 (head-dim columns) tile per block,
//      looping over keys in chunks of 32 up to the largest kv_len of the tile's queries.
// Masked keys never feed a product with a nonzero weight: their scores are replaced (not
// multiplied) by -inf and their V rows are staged as zeros, so NaN in unused cache rows cannot leak.
// Shared tiles are padded to 33 columns: the 32 lanes of a warp read 32 consecutive rows of one
// column (k tile, stage 1) or one row broadcast, both bank-conflict free.
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kTile = 32;
constexpr int kThreads = 256;
constexpr int kRowsPerThread = kTile / (kThreads / kTile);  // 4

template <typename T>
__global__ void __launch_bounds__(kThreads) NaiveScoresKernel(AttentionArgs<T> a, float* scores) {
  __shared__ float qs[kTile][kTile + 1];
  __shared__ float ks[kTile][kTile + 1];
  __shared__ int kv_len_s[kTile];
  const int h = blockIdx.z;
  const int g = h / (a.num_heads / a.num_kv_heads);
  const int hd = a.head_dim;
  const int64_t q_stride = a.q_row_stride;
  const int64_t kv_stride = a.kv_row_stride;
  const int64_t i0 = static_cast<int64_t>(blockIdx.y) * kTile;
  const int64_t j0 = static_cast<int64_t>(blockIdx.x) * kTile;
  const int tx = threadIdx.x % kTile;  // key within the tile
  const int ty = threadIdx.x / kTile;  // first query row; rows ty + 8 r
  if (threadIdx.x < kTile) {
    const int64_t i = i0 + threadIdx.x;
    kv_len_s[threadIdx.x] = i < a.tq ? ClampKvLen(a.kv_len[i], a.tk) : 0;
  }
  float acc[kRowsPerThread] = {0.0f, 0.0f, 0.0f, 0.0f};
  for (int d0 = 0; d0 < hd; d0 += kTile) {
    for (int e = threadIdx.x; e < kTile * kTile; e += kThreads) {
      const int r = e / kTile;
      const int c = e % kTile;
      const int d = d0 + c;
      const int64_t i = i0 + r;
      const int64_t j = j0 + r;
      qs[r][c] = (i < a.tq && d < hd) ? ToFloat(a.q[i * q_stride + int64_t{h} * hd + d]) : 0.0f;
      ks[r][c] = (j < a.tk && d < hd) ? ToFloat(a.k[j * kv_stride + int64_t{g} * hd + d]) : 0.0f;
    }
    __syncthreads();
#pragma unroll 8
    for (int c = 0; c < kTile; ++c) {
      const float kv = ks[tx][c];
#pragma unroll
      for (int r = 0; r < kRowsPerThread; ++r) acc[r] += qs[ty + 8 * r][c] * kv;
    }
    __syncthreads();
  }
  const int64_t j = j0 + tx;
  if (j >= a.tk) return;
  const bool key_ok = a.key_valid == nullptr || a.key_valid[j] != 0;
#pragma unroll
  for (int r = 0; r < kRowsPerThread; ++r) {
    const int li = ty + 8 * r;
    const int64_t i = i0 + li;
    if (i >= a.tq) continue;
    const bool visible = key_ok && j < kv_len_s[li];
    scores[(int64_t{h} * a.tq + i) * a.tk + j] = visible ? acc[r] * a.scale : -INFINITY;
  }
}

template <typename T>
__global__ void __launch_bounds__(kThreads) NaivePvKernel(AttentionArgs<T> a, const float* probs) {
  __shared__ float ps[kTile][kTile + 1];  // [query][key]
  __shared__ float vs[kTile][kTile + 1];  // [key][head-dim column]
  __shared__ int kv_max_s;
  const int h = blockIdx.z;
  const int g = h / (a.num_heads / a.num_kv_heads);
  const int hd = a.head_dim;
  const int64_t out_stride = int64_t{a.num_heads} * hd;
  const int64_t kv_stride = a.kv_row_stride;
  const int64_t i0 = static_cast<int64_t>(blockIdx.y) * kTile;
  const int d0 = blockIdx.x * kTile;
  const int tx = threadIdx.x % kTile;  // head-dim column within the tile
  const int ty = threadIdx.x / kTile;
  if (threadIdx.x < kTile) {  // warp 0: the largest kv_len of the tile's queries
    const int64_t i = i0 + threadIdx.x;
    int len = i < a.tq ? ClampKvLen(a.kv_len[i], a.tk) : 0;
#pragma unroll
    for (int offset = 16; offset > 0; offset >>= 1) len = max(len, __shfl_xor_sync(0xffffffffu, len, offset));
    if (threadIdx.x == 0) kv_max_s = len;
  }
  __syncthreads();
  const int kv_max = kv_max_s;
  float acc[kRowsPerThread] = {0.0f, 0.0f, 0.0f, 0.0f};
  for (int64_t j0 = 0; j0 < kv_max; j0 += kTile) {
    for (int e = threadIdx.x; e < kTile * kTile; e += kThreads) {
      const int r = e / kTile;
      const int c = e % kTile;
      const int64_t i = i0 + r;
      const int64_t jp = j0 + c;
      ps[r][c] = (i < a.tq && jp < kv_max) ? probs[(int64_t{h} * a.tq + i) * a.tk + jp] : 0.0f;
      const int64_t jv = j0 + r;
      const int d = d0 + c;
      const bool ok = jv < kv_max && d < hd && (a.key_valid == nullptr || a.key_valid[jv] != 0);
      vs[r][c] = ok ? ToFloat(a.v[jv * kv_stride + int64_t{g} * hd + d]) : 0.0f;
    }
    __syncthreads();
#pragma unroll 8
    for (int c = 0; c < kTile; ++c) {
      const float vv = vs[c][tx];
#pragma unroll
      for (int r = 0; r < kRowsPerThread; ++r) acc[r] += ps[ty + 8 * r][c] * vv;
    }
    __syncthreads();
  }
  const int d = d0 + tx;
  if (d >= hd) return;
#pragma unroll
  for (int r = 0; r < kRowsPerThread; ++r) {
    const int64_t i = i0 + ty + 8 * r;
    if (i < a.tq) a.out[i * out_stride + int64_t{h} * hd + d] = FromFloat<T>(acc[r]);
  }
}

}  // namespace

size_t AttentionNaiveScratchBytes(int64_t tq, int64_t tk, int num_heads) {
  return static_cast<size_t>(num_heads) * static_cast<size_t>(tq) * static_cast<size_t>(tk) * sizeof(float);
}

template <typename T>
cudaError_t AttentionNaive(const AttentionArgs<T>& dense_or_strided, float* scores, cudaStream_t stream) {
  const AttentionArgs<T> args = WithRowStrides(dense_or_strided);
  if (args.tq <= 0 || args.num_heads <= 0 || args.head_dim <= 0) return cudaSuccess;
  if (args.num_kv_heads <= 0 || args.num_heads % args.num_kv_heads != 0) return cudaErrorInvalidValue;
  const int64_t q_tiles = (args.tq + kTile - 1) / kTile;
  const int64_t k_tiles = (args.tk + kTile - 1) / kTile;
  if (q_tiles > 65535 || k_tiles > INT32_MAX || args.num_heads > 65535) return cudaErrorInvalidValue;
  if (args.tk > 0) {
    const dim3 grid(static_cast<unsigned>(k_tiles), static_cast<unsigned>(q_tiles),
                    static_cast<unsigned>(args.num_heads));
    NaiveScoresKernel<T><<<grid, kThreads, 0, stream>>>(args, scores);
    if (cudaError_t e = cudaGetLastError(); e != cudaSuccess) return e;
    if (cudaError_t e = SoftmaxRows(scores, int64_t{args.num_heads} * args.tq, args.tk, scores, stream);
        e != cudaSuccess) {
      return e;
    }
  }
  const dim3 grid((args.head_dim + kTile - 1) / kTile, static_cast<unsigned>(q_tiles),
                  static_cast<unsigned>(args.num_heads));
  NaivePvKernel<T><<<grid, kThreads, 0, stream>>>(args, scores);
  return cudaGetLastError();
}

template cudaError_t AttentionNaive<float>(const AttentionArgs<float>&, float*, cudaStream_t);
template cudaError_t AttentionNaive<bf16>(const AttentionArgs<bf16>&, float*, cudaStream_t);

}  // namespace blurr::gpu
