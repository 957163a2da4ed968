// RMSNorm (Gemma's offset form, gain 1 + w) and LayerNorm (SigLIP).
//
// Design: one block per row; the statistics are fp32 block reductions (the CPU reference
// accumulates in double: over rows of <= 4304 elements the fp32 tree sum stays within a few ulp of
// it). LayerNorm takes two passes, mean then sum of squared deviations, so rows with a large mean
// do not cancel. A row of up to kCached values per thread (4096 at 256 threads: every row of π0)
// is read once into registers, all its loads issued together (a strided loop that consumes each
// load before the next waits one L2 round trip per iteration; measured 2026-12-13: LayerNorm at
// 5.3 us a launch for a 256 x 1152 block), and the passes run over the registers; longer rows are
// re-read from global memory (L1/L2) per pass. Both forms sum in the same order (thread t: columns
// t, t + blockDim, ...), so they agree bitwise. bf16 rows of a multiple of 8 columns take the
// 16-byte vector kernel (NormVecKernel) instead. Each thread reads and writes only its own columns,
// after the barriers of the reductions, so out may alias x.
#include <initializer_list>
#include <type_traits>

#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kCached = 16;  // values per thread held in registers

// The column of a thread's i-th cached value.
__device__ __forceinline__ int64_t CachedColumn(int i) { return threadIdx.x + static_cast<int64_t>(i) * blockDim.x; }

// Row values of thread threadIdx.x: v[i] = row[CachedColumn(i)] (0 past c). The
// loads are unconditional (past c they re-read column c - 1) and all issued before any is
// converted: a load and its use inside one `if` would wait for each load in turn.
template <typename T>
__device__ __forceinline__ void LoadRow(const T* row, int64_t c, float (&v)[kCached]) {
  T raw[kCached];
#pragma unroll
  for (int i = 0; i < kCached; ++i) {
    const int64_t j = CachedColumn(i);
    raw[i] = row[j < c ? j : c - 1];
  }
#pragma unroll
  for (int i = 0; i < kCached; ++i) {
    const int64_t j = CachedColumn(i);
    v[i] = j < c ? ToFloat(raw[i]) : 0.0f;
  }
}

template <typename T>
__global__ void RmsNormKernel(const T* x, const T* w, float eps, int64_t c, T* out) {
  __shared__ float shared[33];
  const int64_t row = blockIdx.x;
  const T* xr = x + row * c;
  T* orow = out + row * c;
  if (c <= static_cast<int64_t>(kCached) * blockDim.x) {
    float v[kCached], g[kCached];
    LoadRow(xr, c, v);
    LoadRow(w, c, g);
    float sum_sq = 0.0f;
#pragma unroll
    for (int i = 0; i < kCached; ++i) sum_sq += v[i] * v[i];
    sum_sq = BlockSum(sum_sq, shared);
    const float inv_rms = 1.0f / sqrtf(sum_sq / static_cast<float>(c) + eps);
#pragma unroll
    for (int i = 0; i < kCached; ++i) {
      const int64_t j = CachedColumn(i);
      if (j < c) orow[j] = FromFloat<T>(v[i] * inv_rms * (1.0f + g[i]));
    }
    return;
  }
  float sum_sq = 0.0f;
  for (int64_t j = threadIdx.x; j < c; j += blockDim.x) {
    const float v = ToFloat(xr[j]);
    sum_sq += v * v;
  }
  sum_sq = BlockSum(sum_sq, shared);
  const float inv_rms = 1.0f / sqrtf(sum_sq / static_cast<float>(c) + eps);
  for (int64_t j = threadIdx.x; j < c; j += blockDim.x) {
    orow[j] = FromFloat<T>(ToFloat(xr[j]) * inv_rms * (1.0f + ToFloat(w[j])));
  }
}

template <typename T>
__global__ void LayerNormKernel(const T* x, const T* w, const T* b, float eps, int64_t c, T* out) {
  __shared__ float shared[33];
  const int64_t row = blockIdx.x;
  const T* xr = x + row * c;
  T* orow = out + row * c;
  if (c <= static_cast<int64_t>(kCached) * blockDim.x) {
    float v[kCached], g[kCached], o[kCached];
    LoadRow(xr, c, v);
    LoadRow(w, c, g);
    LoadRow(b, c, o);
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < kCached; ++i) sum += v[i];
    const float mean = BlockSum(sum, shared) / static_cast<float>(c);
    float sum_sq = 0.0f;
#pragma unroll
    for (int i = 0; i < kCached; ++i) {
      const int64_t j = CachedColumn(i);
      const float d = v[i] - mean;
      sum_sq += j < c ? d * d : 0.0f;
    }
    sum_sq = BlockSum(sum_sq, shared);
    const float inv_std = 1.0f / sqrtf(sum_sq / static_cast<float>(c) + eps);
#pragma unroll
    for (int i = 0; i < kCached; ++i) {
      const int64_t j = CachedColumn(i);
      if (j < c) orow[j] = FromFloat<T>((v[i] - mean) * inv_std * g[i] + o[i]);
    }
    return;
  }
  float sum = 0.0f;
  for (int64_t j = threadIdx.x; j < c; j += blockDim.x) sum += ToFloat(xr[j]);
  const float mean = BlockSum(sum, shared) / static_cast<float>(c);
  float sum_sq = 0.0f;
  for (int64_t j = threadIdx.x; j < c; j += blockDim.x) {
    const float d = ToFloat(xr[j]) - mean;
    sum_sq += d * d;
  }
  sum_sq = BlockSum(sum_sq, shared);
  const float inv_std = 1.0f / sqrtf(sum_sq / static_cast<float>(c) + eps);
  for (int64_t j = threadIdx.x; j < c; j += blockDim.x) {
    orow[j] = FromFloat<T>((ToFloat(xr[j]) - mean) * inv_std * ToFloat(w[j]) + ToFloat(b[j]));
  }
}

// bf16 rows of c % 8 == 0 columns (c <= 8192), 16-byte aligned: thread t owns the 8 columns
// [8t, 8t + 8) as one 16-byte load of x and of each weight, all issued before the first reduction,
// and one 16-byte store (the scalar kernels above load 16 values per thread whatever c is: at
// c = 1024 three quarters of them re-read the last column; measured 4.1 us a launch for the
// expert's 51 rows, H100, session 8). The same formulas as the kernels above; sums in a different
// order (fp32 tree over 8-column partials).
constexpr int kVec = 8;
constexpr int kMaxVecColumns = kVec * 1024;

struct Bf16x8 {
  float v[kVec];
};
__device__ __forceinline__ Bf16x8 Unpack(uint4 u) {
  Bf16x8 r;
  const bf16* e = reinterpret_cast<const bf16*>(&u);
#pragma unroll
  for (int i = 0; i < kVec; ++i) r.v[i] = __bfloat162float(e[i]);
  return r;
}

// Eight bf16 values rounded from o, as one 16-byte word.
__device__ __forceinline__ uint4 PackBf16x8(const float (&o)[kVec]) {
  uint4 packed;
  uint32_t* p = reinterpret_cast<uint32_t*>(&packed);
#pragma unroll
  for (int i = 0; i < kVec / 2; ++i) {
    const __nv_bfloat162 pair = __floats2bfloat162_rn(o[2 * i], o[2 * i + 1]);
    p[i] = *reinterpret_cast<const uint32_t*>(&pair);
  }
  return packed;
}

// The norm of a row of c columns whose thread owns the 8 values v (zeros where `in` is false):
// LayerNorm (gain g, shift b) or Gemma's RMSNorm (gain 1 + g), statistics as block sums. Every
// thread of the block calls it (the sums have barriers).
template <bool kLayerNorm>
__device__ __forceinline__ void VecRowNorm(const float (&v)[kVec], const Bf16x8& g, const Bf16x8& b, bool in, int c,
                                           float eps, float* shared, float (&o)[kVec]) {
  if constexpr (kLayerNorm) {
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < kVec; ++i) sum += v[i];
    const float mean = BlockSum(sum, shared) / static_cast<float>(c);
    float sum_sq = 0.0f;
#pragma unroll
    for (int i = 0; i < kVec; ++i) {
      const float d = v[i] - mean;
      sum_sq += in ? d * d : 0.0f;
    }
    sum_sq = BlockSum(sum_sq, shared);
    const float inv_std = 1.0f / sqrtf(sum_sq / static_cast<float>(c) + eps);
#pragma unroll
    for (int i = 0; i < kVec; ++i) o[i] = (v[i] - mean) * inv_std * g.v[i] + b.v[i];
  } else {
    float sum_sq = 0.0f;
#pragma unroll
    for (int i = 0; i < kVec; ++i) sum_sq += v[i] * v[i];
    sum_sq = BlockSum(sum_sq, shared);
    const float inv_rms = 1.0f / sqrtf(sum_sq / static_cast<float>(c) + eps);
#pragma unroll
    for (int i = 0; i < kVec; ++i) o[i] = v[i] * inv_rms * (1.0f + g.v[i]);
  }
}

template <bool kLayerNorm>
__global__ void NormVecKernel(const bf16* x, const bf16* __restrict__ w, const bf16* __restrict__ b, float eps, int c,
                              bf16* out) {
  __shared__ float shared[33];
  const int64_t row = blockIdx.x;
  const int col = threadIdx.x * kVec;
  const bool in = col < c;
  const uint4 zero = make_uint4(0, 0, 0, 0);
  const uint4 xu = in ? *reinterpret_cast<const uint4*>(x + row * c + col) : zero;
  const uint4 wu = in ? __ldg(reinterpret_cast<const uint4*>(w + col)) : zero;
  const uint4 bu = kLayerNorm && in ? __ldg(reinterpret_cast<const uint4*>(b + col)) : zero;
  const Bf16x8 v = Unpack(xu);
  float o[kVec];
  VecRowNorm<kLayerNorm>(v.v, Unpack(wu), Unpack(bu), in, c, eps, shared, o);
  if (!in) return;
  *reinterpret_cast<uint4*>(out + row * c + col) = PackBf16x8(o);
}

// The residual of a K-split projection, then the norm after it (ResidualNorm in kernels.h). Thread
// t owns columns [8t, 8t + 8): two float4 loads per split (up to eight splits' loads in flight
// together, with the norm's gain), the bf16 x load, the sum in split order, x stored rounded, and
// NormVecKernel's RMSNorm over the rounded values, so out is what RmsNorm computes from the stored
// x (the same per-thread partial sums and tree).
__global__ void ResidualNormKernel(const ResidualNormArgs a) {
  __shared__ float shared[33];
  const int64_t row = blockIdx.x;
  const int c = static_cast<int>(a.c);
  const int col = threadIdx.x * kVec;
  const bool in = col < c;
  float acc[kVec] = {};
  // The norm's gain loads with the row's values, not after the residual (one L2 round trip fewer).
  const uint4 zero = make_uint4(0, 0, 0, 0);
  const uint4 gu = a.w != nullptr && in ? __ldg(reinterpret_cast<const uint4*>(a.w + col)) : zero;
  if (in) {
    const uint4 xu = *reinterpret_cast<const uint4*>(a.x + row * c + col);
    const size_t split_stride = static_cast<size_t>(a.m) * static_cast<size_t>(c);
    const float* p = a.partials + row * c + col;
    // The loads of up to 8 slices go out before any is added (adding each as it lands would wait one
    // L2 round trip per slice): up to 8 slices, the default 4 included, take one round trip.
    constexpr int kBatch = 8;
    for (int s0 = 0; s0 < a.splits; s0 += kBatch) {
      float4 lo[kBatch], hi[kBatch];
#pragma unroll
      for (int i = 0; i < kBatch; ++i) {
        if (s0 + i < a.splits) {
          const float4* q = reinterpret_cast<const float4*>(p + static_cast<size_t>(s0 + i) * split_stride);
          lo[i] = __ldcs(q);
          hi[i] = __ldcs(q + 1);
        }
      }
#pragma unroll
      for (int i = 0; i < kBatch; ++i) {
        if (s0 + i < a.splits) {
          acc[0] += lo[i].x, acc[1] += lo[i].y, acc[2] += lo[i].z, acc[3] += lo[i].w;
          acc[4] += hi[i].x, acc[5] += hi[i].y, acc[6] += hi[i].z, acc[7] += hi[i].w;
        }
      }
    }
    const Bf16x8 v = Unpack(xu);
#pragma unroll
    for (int i = 0; i < kVec; ++i) acc[i] += v.v[i];
    const uint4 packed = PackBf16x8(acc);
    *reinterpret_cast<uint4*>(a.x + row * c + col) = packed;
    const Bf16x8 stored = Unpack(packed);  // the rounded values, from here on
#pragma unroll
    for (int i = 0; i < kVec; ++i) acc[i] = stored.v[i];
  }
  if (a.w == nullptr) return;  // uniform over the grid: no barrier is skipped by part of a block
  float o[kVec];
  VecRowNorm<false>(acc, Unpack(gu), Unpack(zero), in, c, a.eps, shared, o);
  if (!in) return;
  *reinterpret_cast<uint4*>(a.out + row * c + col) = PackBf16x8(o);
}

// Does the vector kernel take bf16 rows of c columns at these pointers (16-byte aligned)?
bool VecNormTakes(int64_t c, std::initializer_list<const void*> ptrs) {
  if (c % kVec != 0 || c > kMaxVecColumns) return false;
  for (const void* q : ptrs) {
    if (q != nullptr && reinterpret_cast<uintptr_t>(q) % 16 != 0) return false;
  }
  return true;
}

inline int VecNormThreads(int64_t c) { return static_cast<int>((c / kVec + 31) / 32 * 32); }

}  // namespace

template <typename T>
cudaError_t RmsNorm(const T* x, const T* w, float eps, int64_t m, int64_t c, T* out, cudaStream_t stream) {
  if (m <= 0 || c <= 0) return cudaSuccess;
  if (m > INT32_MAX) return cudaErrorInvalidValue;
  if constexpr (std::is_same_v<T, bf16>) {
    if (VecNormTakes(c, {x, w, out})) {
      NormVecKernel<false><<<static_cast<unsigned>(m), VecNormThreads(c), 0, stream>>>(x, w, nullptr, eps,
                                                                                     static_cast<int>(c), out);
      return cudaGetLastError();
    }
  }
  RmsNormKernel<<<static_cast<unsigned>(m), RowThreads(c), 0, stream>>>(x, w, eps, c, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t LayerNorm(const T* x, const T* w, const T* b, float eps, int64_t m, int64_t c, T* out,
                      cudaStream_t stream) {
  if (m <= 0 || c <= 0) return cudaSuccess;
  if (m > INT32_MAX) return cudaErrorInvalidValue;
  if constexpr (std::is_same_v<T, bf16>) {
    if (VecNormTakes(c, {x, w, b, out})) {
      NormVecKernel<true><<<static_cast<unsigned>(m), VecNormThreads(c), 0, stream>>>(x, w, b, eps,
                                                                                    static_cast<int>(c), out);
      return cudaGetLastError();
    }
  }
  LayerNormKernel<<<static_cast<unsigned>(m), RowThreads(c), 0, stream>>>(x, w, b, eps, c, out);
  return cudaGetLastError();
}

bool ResidualNormTakes(int64_t c, std::initializer_list<const void*> ptrs) { return VecNormTakes(c, ptrs); }

cudaError_t ResidualNorm(const ResidualNormArgs& a, cudaStream_t stream) {
  if (a.m <= 0 || a.c <= 0) return cudaSuccess;
  if (a.m > INT32_MAX || a.splits < 1 || a.partials == nullptr || a.x == nullptr ||
      (a.w != nullptr && a.out == nullptr) || !ResidualNormTakes(a.c, {a.partials, a.x, a.w, a.out})) {
    return cudaErrorInvalidValue;
  }
  ResidualNormKernel<<<static_cast<unsigned>(a.m), VecNormThreads(a.c), 0, stream>>>(a);
  return cudaGetLastError();
}

template cudaError_t RmsNorm<float>(const float*, const float*, float, int64_t, int64_t, float*, cudaStream_t);
template cudaError_t RmsNorm<bf16>(const bf16*, const bf16*, float, int64_t, int64_t, bf16*, cudaStream_t);
template cudaError_t LayerNorm<float>(const float*, const float*, const float*, float, int64_t, int64_t, float*,
                                      cudaStream_t);
template cudaError_t LayerNorm<bf16>(const bf16*, const bf16*, const bf16*, float, int64_t, int64_t, bf16*,
                                     cudaStream_t);

}  // namespace blurr::gpu
