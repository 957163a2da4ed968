// RMSNorm (Gemma's offset form, gain 1 + w) and LayerNorm (SigLIP).
//
// Design: one block per row; the statistics are fp32 block reductions over a strided pass (the CPU
// reference accumulates in double: over rows of <= 4304 elements the fp32 tree sum stays within a
// few ulp of it). LayerNorm takes two passes, mean then sum of squared deviations, so rows with a
// large mean do not cancel. The row is re-read from global memory for each pass (it sits in L1/L2;
// rows are at most a few KB). Each thread reads and writes only its own columns, after the
// barriers of the reductions, so out may alias x.
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

template <typename T>
__global__ void RmsNormKernel(const T* x, const T* w, float eps, int64_t c, T* out) {
  __shared__ float shared[33];
  const int64_t row = blockIdx.x;
  const T* xr = x + row * c;
  T* orow = out + row * c;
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

}  // namespace

template <typename T>
cudaError_t RmsNorm(const T* x, const T* w, float eps, int64_t m, int64_t c, T* out, cudaStream_t stream) {
  if (m <= 0 || c <= 0) return cudaSuccess;
  if (m > INT32_MAX) return cudaErrorInvalidValue;
  RmsNormKernel<<<static_cast<unsigned>(m), RowThreads(c), 0, stream>>>(x, w, eps, c, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t LayerNorm(const T* x, const T* w, const T* b, float eps, int64_t m, int64_t c, T* out,
                      cudaStream_t stream) {
  if (m <= 0 || c <= 0) return cudaSuccess;
  if (m > INT32_MAX) return cudaErrorInvalidValue;
  LayerNormKernel<<<static_cast<unsigned>(m), RowThreads(c), 0, stream>>>(x, w, b, eps, c, out);
  return cudaGetLastError();
}

template cudaError_t RmsNorm<float>(const float*, const float*, float, int64_t, int64_t, float*, cudaStream_t);
template cudaError_t RmsNorm<bf16>(const bf16*, const bf16*, float, int64_t, int64_t, bf16*, cudaStream_t);
template cudaError_t LayerNorm<float>(const float*, const float*, const float*, float, int64_t, int64_t, float*,
                                      cudaStream_t);
template cudaError_t LayerNorm<bf16>(const bf16*, const bf16*, const bf16*, float, int64_t, int64_t, bf16*,
                                     cudaStream_t);

}  // namespace blurr::gpu
