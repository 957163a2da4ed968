// Elementwise kernels: dtype conversion, Add, activations, the gated GELU of the Gemma MLP, the
// Euler step, and batched device-to-device copies.
//
// Design: memory-bound one-pass grid-stride loops with int64 indices, one element per thread per
// iteration, fp32 arithmetic. They are cheap next to the GEMMs around them; when they show up in a
// profile the next step is fusing them into those GEMMs' epilogues, not vectorizing them here.
#include <algorithm>

#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kThreads = 256;

template <typename TIn, typename TOut>
__global__ void ConvertKernel(const TIn* in, int64_t n, TOut* out) {
  for (int64_t i = GlobalThread(); i < n; i += GridStride()) out[i] = FromFloat<TOut>(ToFloat(in[i]));
}

template <typename T>
__global__ void AddKernel(const T* a, const T* b, int64_t n, int64_t c, bool broadcast_b, T* out) {
  for (int64_t i = GlobalThread(); i < n; i += GridStride()) {
    const float bv = ToFloat(b[broadcast_b ? i % c : i]);
    out[i] = FromFloat<T>(ToFloat(a[i]) + bv);
  }
}

template <typename T>
__global__ void ActivationKernel(const T* x, int64_t n, Act act, T* out) {
  for (int64_t i = GlobalThread(); i < n; i += GridStride()) {
    out[i] = FromFloat<T>(ApplyAct(ToFloat(x[i]), act));
  }
}

template <typename T>
__global__ void GeluTanhGateKernel(const T* gate_up, int64_t m, int64_t f, T* out) {
  const int64_t n = m * f;
  for (int64_t i = GlobalThread(); i < n; i += GridStride()) {
    const int64_t row = i / f;
    const int64_t col = i - row * f;
    const T* g = gate_up + row * 2 * f;
    out[i] = FromFloat<T>(GeluTanh(ToFloat(g[col])) * ToFloat(g[f + col]));
  }
}

// The same function over 16-byte vectors: thread (x, row) takes columns [kVec·x, kVec·x + kVec) of
// one row, so there is no division and every load and store is one 16-byte access (the prefix's
// [P, 2·16384] gate|up per layer moved as 2-byte scalars behind an int64 divide each). Needs
// f % kVec == 0 and 16-byte aligned rows.
template <typename T>
__global__ void GeluTanhGateVecKernel(const T* gate_up, int64_t f, T* out) {
  constexpr int kVec = 16 / sizeof(T);
  const int64_t col = (static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x) * kVec;
  if (col >= f) return;
  const int64_t row = blockIdx.y;
  union Pack {
    uint4 u;
    T v[kVec];
  };
  Pack g, u, o;
  g.u = *reinterpret_cast<const uint4*>(gate_up + row * 2 * f + col);
  u.u = *reinterpret_cast<const uint4*>(gate_up + row * 2 * f + f + col);
#pragma unroll
  for (int j = 0; j < kVec; ++j) o.v[j] = FromFloat<T>(GeluTanh(ToFloat(g.v[j])) * ToFloat(u.v[j]));
  *reinterpret_cast<uint4*>(out + row * f + col) = o.u;
}

__global__ void EulerUpdateKernel(float* x, const float* v, int64_t n, float dt) {
  for (int64_t i = GlobalThread(); i < n; i += GridStride()) x[i] = __fadd_rn(x[i], __fmul_rn(dt, v[i]));
}

// The regions travel in the kernel's parameters (1.5 KB), so the launch needs no upload.
struct CopyBatch {
  CopyRegion region[kMaxCopyRegions];
};

// blockIdx.y picks the region; the blocks of x stride over its words.
__global__ void CopyRegionsKernel(const __grid_constant__ CopyBatch batch) {
  const CopyRegion& r = batch.region[blockIdx.y];
  const int64_t first = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  const int64_t stride = static_cast<int64_t>(gridDim.x) * blockDim.x;
  const bool wide = ((reinterpret_cast<uintptr_t>(r.src) | reinterpret_cast<uintptr_t>(r.dst) |
                      static_cast<uintptr_t>(r.bytes)) & 15) == 0;
  if (wide) {
    const uint4* src = static_cast<const uint4*>(r.src);
    uint4* dst = static_cast<uint4*>(r.dst);
    for (int64_t i = first; i < r.bytes / 16; i += stride) dst[i] = src[i];
  } else {
    const unsigned char* src = static_cast<const unsigned char*>(r.src);
    unsigned char* dst = static_cast<unsigned char*>(r.dst);
    for (int64_t i = first; i < r.bytes; i += stride) dst[i] = src[i];
  }
}

}  // namespace

template <typename TIn, typename TOut>
cudaError_t Convert(const TIn* in, int64_t n, TOut* out, cudaStream_t stream) {
  if (n <= 0) return cudaSuccess;
  ConvertKernel<<<GridFor(n, kThreads), kThreads, 0, stream>>>(in, n, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t Add(const T* a, const T* b, int64_t m, int64_t c, bool broadcast_b, T* out, cudaStream_t stream) {
  const int64_t n = m * c;
  if (n <= 0) return cudaSuccess;
  AddKernel<<<GridFor(n, kThreads), kThreads, 0, stream>>>(a, b, n, c, broadcast_b, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t Activation(const T* x, int64_t n, Act act, T* out, cudaStream_t stream) {
  if (n <= 0) return cudaSuccess;
  if (act == Act::kNone && x == out) return cudaSuccess;
  ActivationKernel<<<GridFor(n, kThreads), kThreads, 0, stream>>>(x, n, act, out);
  return cudaGetLastError();
}

template <typename T>
cudaError_t GeluTanhGate(const T* gate_up, int64_t m, int64_t f, T* out, cudaStream_t stream) {
  if (m <= 0 || f <= 0) return cudaSuccess;
  constexpr int kVec = 16 / sizeof(T);
  const bool aligned = ((reinterpret_cast<uintptr_t>(gate_up) | reinterpret_cast<uintptr_t>(out)) & 15) == 0;
  if (aligned && f % kVec == 0 && m <= 65535) {
    const int64_t groups = f / kVec;
    const dim3 grid(static_cast<unsigned>((groups + kThreads - 1) / kThreads), static_cast<unsigned>(m));
    GeluTanhGateVecKernel<<<grid, kThreads, 0, stream>>>(gate_up, f, out);
  } else {
    GeluTanhGateKernel<<<GridFor(m * f, kThreads), kThreads, 0, stream>>>(gate_up, m, f, out);
  }
  return cudaGetLastError();
}

cudaError_t EulerUpdate(float* x, const float* v, int64_t n, float dt, cudaStream_t stream) {
  if (n <= 0) return cudaSuccess;
  EulerUpdateKernel<<<GridFor(n, kThreads), kThreads, 0, stream>>>(x, v, n, dt);
  return cudaGetLastError();
}

cudaError_t CopyRegions(const CopyRegion* regions, int count, cudaStream_t stream) {
  if (count < 0 || count > kMaxCopyRegions) return cudaErrorInvalidValue;
  CopyBatch batch{};
  int64_t widest = 0;  // the most threads' worth of work a region needs (words or bytes)
  int used = 0;
  for (int i = 0; i < count; ++i) {
    if (regions[i].bytes <= 0) continue;
    batch.region[used++] = regions[i];
    widest = std::max(widest, regions[i].bytes % 16 == 0 ? regions[i].bytes / 16 : regions[i].bytes);
  }
  if (used == 0) return cudaSuccess;
  // Two words a thread on the widest region, at most 32 blocks per region.
  const int64_t blocks = std::min<int64_t>(32, std::max<int64_t>(1, (widest + 2 * kThreads - 1) / (2 * kThreads)));
  CopyRegionsKernel<<<dim3(static_cast<unsigned>(blocks), static_cast<unsigned>(used)), kThreads, 0, stream>>>(batch);
  return cudaGetLastError();
}

namespace {
__global__ void NoopKernel() {}
}  // namespace

cudaError_t CheckKernelImage() {
  cudaFuncAttributes attributes;
  return cudaFuncGetAttributes(&attributes, NoopKernel);
}

template cudaError_t Convert<float, bf16>(const float*, int64_t, bf16*, cudaStream_t);
template cudaError_t Convert<bf16, float>(const bf16*, int64_t, float*, cudaStream_t);
template cudaError_t Add<float>(const float*, const float*, int64_t, int64_t, bool, float*, cudaStream_t);
template cudaError_t Add<bf16>(const bf16*, const bf16*, int64_t, int64_t, bool, bf16*, cudaStream_t);
template cudaError_t Activation<float>(const float*, int64_t, Act, float*, cudaStream_t);
template cudaError_t Activation<bf16>(const bf16*, int64_t, Act, bf16*, cudaStream_t);
template cudaError_t GeluTanhGate<float>(const float*, int64_t, int64_t, float*, cudaStream_t);
template cudaError_t GeluTanhGate<bf16>(const bf16*, int64_t, int64_t, bf16*, cudaStream_t);

}  // namespace blurr::gpu
