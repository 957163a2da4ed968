// SplitQkvRope: split a fused q|k|v projection row into q, k, v and apply half-split RoPE to q, k.
//
// Design: one block per token row. Each thread owns rotation pairs i (i < HD/2) and computes the
// angle of pair i once for all NH + NKV heads of the row. Precision follows the CPU reference
// exactly: timescale_i = max_wavelength^(2i/HD), angle = pos / timescale_i, cos, sin and the
// rotation itself in double, rounded once to the element type; the double products and sums use
// the _rn intrinsics so nvcc cannot contract them into FMAs the reference does not do. Those
// double pow / cos / sin made this the slowest kernel of an expert layer (ncu, H100, session 7:
// 8.45 us of ~77, for 51 rows), and the expert rotates the same positions in all ~200 of its
// splits per Act: RopeTable computes the (cos, sin) once, with the same code (RopeAngle), and
// the split then reads them, for bit-identical results. k and v may be row views of a KV cache
// (contiguous rows of NKV*HD), q may be empty (NH = 0).
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kThreads = 128;
constexpr int kHeadGroup = 8;  // heads whose pairs a thread loads together

// The (cos, sin) of pair i at `pos`, as the CPU reference computes them.
__device__ __forceinline__ double2 RopeAngle(double pos, int i, int head_dim, double max_wavelength) {
  const double exponent = __ddiv_rn(__dmul_rn(2.0, static_cast<double>(i)), static_cast<double>(head_dim));
  const double timescale = pow(max_wavelength, exponent);
  const double angle = __ddiv_rn(pos, timescale);
  return make_double2(cos(angle), sin(angle));
}

__global__ void RopeTableKernel(const int32_t* positions, int64_t pairs, int half, int head_dim, double max_wavelength,
                                double2* table) {
  for (int64_t e = GlobalThread(); e < pairs; e += GridStride()) {
    const int64_t r = e / half;
    table[e] = RopeAngle(static_cast<double>(positions[r]), static_cast<int>(e - r * half), head_dim, max_wavelength);
  }
}

template <typename T>
__global__ void SplitQkvRopeKernel(const T* qkv, const int32_t* positions, const double2* table, int num_heads,
                                   int num_kv_heads, int head_dim, double max_wavelength, T* q, T* k, T* v) {
  const int64_t r = blockIdx.x;
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  const T* src = qkv + r * (q_width + 2 * kv_width);
  T* q_row = q + r * q_width;
  T* k_row = k + r * kv_width;
  T* v_row = v + r * kv_width;
  for (int64_t j = threadIdx.x; j < kv_width; j += blockDim.x) v_row[j] = src[q_width + kv_width + j];
  if (positions == nullptr && table == nullptr) {
    for (int64_t j = threadIdx.x; j < q_width; j += blockDim.x) q_row[j] = src[j];
    for (int64_t j = threadIdx.x; j < kv_width; j += blockDim.x) k_row[j] = src[q_width + j];
    return;
  }
  const int half = head_dim / 2;
  for (int i = threadIdx.x; i < half; i += blockDim.x) {
    const double2 cs = table != nullptr ? table[r * half + i]
                                        : RopeAngle(static_cast<double>(positions[r]), i, head_dim, max_wavelength);
    const double c = cs.x;
    const double s = cs.y;
    // The heads' pairs in groups of kHeadGroup, every load of a group issued before any is used
    // (heads past the last re-read it and are not stored): one load and use per head waited one
    // L2 round trip per head.
    const int heads = num_heads + num_kv_heads;
    for (int h0 = 0; h0 < heads; h0 += kHeadGroup) {
      double x1[kHeadGroup], x2[kHeadGroup];
#pragma unroll
      for (int u = 0; u < kHeadGroup; ++u) {
        const int h = min(h0 + u, heads - 1);
        const T* hs = h < num_heads ? src + int64_t{h} * head_dim : src + q_width + int64_t{h - num_heads} * head_dim;
        x1[u] = ToFloat(hs[i]);
        x2[u] = ToFloat(hs[i + half]);
      }
#pragma unroll
      for (int u = 0; u < kHeadGroup; ++u) {
        const int h = h0 + u;
        if (h >= heads) break;
        T* hd = h < num_heads ? q_row + int64_t{h} * head_dim : k_row + int64_t{h - num_heads} * head_dim;
        hd[i] = FromFloat<T>(static_cast<float>(__dsub_rn(__dmul_rn(x1[u], c), __dmul_rn(x2[u], s))));
        hd[i + half] = FromFloat<T>(static_cast<float>(__dadd_rn(__dmul_rn(x2[u], c), __dmul_rn(x1[u], s))));
      }
    }
  }
}

}  // namespace

template <typename T>
cudaError_t SplitQkvRope(const T* qkv, const int32_t* positions, const double2* table, int64_t t, int num_heads,
                         int num_kv_heads, int head_dim, float max_wavelength, T* q, T* k, T* v, cudaStream_t stream) {
  if (t <= 0) return cudaSuccess;
  if (t > INT32_MAX) return cudaErrorInvalidValue;
  SplitQkvRopeKernel<<<static_cast<unsigned>(t), kThreads, 0, stream>>>(
      qkv, positions, table, num_heads, num_kv_heads, head_dim, static_cast<double>(max_wavelength), q, k, v);
  return cudaGetLastError();
}

cudaError_t RopeTable(const int32_t* positions, int64_t t, int head_dim, float max_wavelength, double2* table,
                      cudaStream_t stream) {
  const int half = head_dim / 2;
  const int64_t pairs = t * half;
  if (pairs <= 0) return cudaSuccess;
  RopeTableKernel<<<GridFor(pairs, kThreads), kThreads, 0, stream>>>(positions, pairs, half, head_dim,
                                                                      static_cast<double>(max_wavelength), table);
  return cudaGetLastError();
}

template cudaError_t SplitQkvRope<float>(const float*, const int32_t*, const double2*, int64_t, int, int, int, float,
                                         float*, float*, float*, cudaStream_t);
template cudaError_t SplitQkvRope<bf16>(const bf16*, const int32_t*, const double2*, int64_t, int, int, int, float,
                                        bf16*, bf16*, bf16*, cudaStream_t);

}  // namespace blurr::gpu
