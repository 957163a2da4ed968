// Elementwise kernels: dtype conversion, Add, activations, the gated GELU of the Gemma MLP and the
// Euler step.
//
// Design: memory-bound one-pass grid-stride loops with int64 indices, one element per thread per
// iteration, fp32 arithmetic. They are cheap next to the GEMMs around them; when they show up in a
// profile the next step is fusing them into those GEMMs' epilogues, not vectorizing them here.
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
    const float v = ToFloat(x[i]);
    float r = v;
    switch (act) {
      case Act::kNone:
        break;
      case Act::kGeluTanh:
        r = GeluTanh(v);
        break;
      case Act::kSilu:
        r = Silu(v);
        break;
    }
    out[i] = FromFloat<T>(r);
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

__global__ void EulerUpdateKernel(float* x, const float* v, int64_t n, float dt) {
  for (int64_t i = GlobalThread(); i < n; i += GridStride()) x[i] = __fadd_rn(x[i], __fmul_rn(dt, v[i]));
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
  GeluTanhGateKernel<<<GridFor(m * f, kThreads), kThreads, 0, stream>>>(gate_up, m, f, out);
  return cudaGetLastError();
}

cudaError_t EulerUpdate(float* x, const float* v, int64_t n, float dt, cudaStream_t stream) {
  if (n <= 0) return cudaSuccess;
  EulerUpdateKernel<<<GridFor(n, kThreads), kThreads, 0, stream>>>(x, v, n, dt);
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
