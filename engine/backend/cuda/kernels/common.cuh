// Device helpers shared by the kernel files: element conversion, warp/block reductions, launch
// geometry. Included by .cu files only (no framework headers here, no absl).
//
// Every kernel loads its element type T (float or __nv_bfloat16) through ToFloat, computes in
// float (double where the CPU reference does, see the kernel files) and stores through
// FromFloat<T>, which rounds to nearest even for bf16.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cstdint>

#include "engine/backend/cuda/kernels/kernels.h"

namespace blurr::gpu {

__device__ __forceinline__ float ToFloat(float v) { return v; }
__device__ __forceinline__ float ToFloat(__nv_bfloat16 v) { return __bfloat162float(v); }

template <typename T>
__device__ __forceinline__ T FromFloat(float v);
template <>
__device__ __forceinline__ float FromFloat<float>(float v) {
  return v;
}
template <>
__device__ __forceinline__ __nv_bfloat16 FromFloat<__nv_bfloat16>(float v) {
  return __float2bfloat16_rn(v);
}

// gelu with the tanh approximation and silu, written as the CPU reference writes them (accurate
// tanhf / expf: this code is never built with --use_fast_math).
__device__ __forceinline__ float GeluTanh(float x) {
  constexpr float kSqrt2OverPi = 0.7978845608028654f;
  return 0.5f * x * (1.0f + tanhf(kSqrt2OverPi * (x + 0.044715f * x * x * x)));
}
__device__ __forceinline__ float Silu(float x) { return x / (1.0f + expf(-x)); }

// act(v) for the elementwise activations (Activation, the GEMM epilogues).
__device__ __forceinline__ float ApplyAct(float v, Act act) {
  switch (act) {
    case Act::kNone:
      return v;
    case Act::kGeluTanh:
      return GeluTanh(v);
    case Act::kSilu:
      return Silu(v);
  }
  return v;
}

__device__ __forceinline__ float WarpSum(float v) {
#pragma unroll
  for (int offset = 16; offset > 0; offset >>= 1) v += __shfl_xor_sync(0xffffffffu, v, offset);
  return v;
}
__device__ __forceinline__ float WarpMax(float v) {
#pragma unroll
  for (int offset = 16; offset > 0; offset >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, offset));
  return v;
}

// Block-wide reductions for blockDim.x a multiple of 32 (at most 1024). `shared` holds >= 33
// floats. Every thread gets the result. Safe to call back to back with the same `shared`: the
// leading barrier keeps a call from overwriting what the previous call's readers still need.
__device__ __forceinline__ float BlockSum(float v, float* shared) {
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  v = WarpSum(v);
  __syncthreads();
  if (lane == 0) shared[warp] = v;
  __syncthreads();
  if (warp == 0) {
    const int warps = static_cast<int>(blockDim.x >> 5);
    float r = lane < warps ? shared[lane] : 0.0f;
    r = WarpSum(r);
    if (lane == 0) shared[32] = r;
  }
  __syncthreads();
  return shared[32];
}
__device__ __forceinline__ float BlockMax(float v, float* shared) {
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  v = WarpMax(v);
  __syncthreads();
  if (lane == 0) shared[warp] = v;
  __syncthreads();
  if (warp == 0) {
    const int warps = static_cast<int>(blockDim.x >> 5);
    float r = lane < warps ? shared[lane] : -INFINITY;
    r = WarpMax(r);
    if (lane == 0) shared[32] = r;
  }
  __syncthreads();
  return shared[32];
}

// An attention row's visible key count kv_len clamped to [0, tk] (shared by the attention kernels).
__device__ __forceinline__ int ClampKvLen(int32_t len, int64_t tk) {
  const int64_t l = len < 0 ? 0 : (len > tk ? tk : len);
  return static_cast<int>(l);
}

// The largest of 64 values in shared memory, computed by warp 0 (the other warps' result is
// meaningless); the caller shares it and synchronizes.
__device__ __forceinline__ int WarpMax64(const int* v) {
  int m = max(v[threadIdx.x & 31], v[(threadIdx.x & 31) + 32]);
#pragma unroll
  for (int offset = 16; offset > 0; offset >>= 1) m = max(m, __shfl_xor_sync(0xffffffffu, m, offset));
  return m;
}

// The key tiles an attention block walks: those of its split (blockIdx.z, `tiles_per_split` each)
// up to the longest of its 64 row lengths in shared memory (reduced by warp 0 through `kv_max_s`).
// Every thread calls it (it synchronizes) after the row lengths are stored and synchronized.
struct KeyTileRange {
  int kv_max;      // the block's longest row
  int begin, end;  // [begin, end) of its split's tiles
};
__device__ __forceinline__ KeyTileRange BlockKeyTiles(const int* row_len, int* kv_max_s, int tile_keys,
                                                      int tiles_per_split) {
  if (threadIdx.x < 32) {
    const int len = WarpMax64(row_len);
    if (threadIdx.x == 0) *kv_max_s = len;
  }
  __syncthreads();
  KeyTileRange range;
  range.kv_max = *kv_max_s;
  const int tiles = (range.kv_max + tile_keys - 1) / tile_keys;
  range.begin = static_cast<int>(blockIdx.z) * tiles_per_split;
  range.end = min(tiles, range.begin + tiles_per_split);
  return range;
}

__device__ __forceinline__ uint32_t SmemAddr(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

// 16 bytes global -> shared without registers (cp.async, L2 only); `fill` false writes 16 zero
// bytes instead (src-size 0: nothing is read). Loads stay in flight together until CpAsyncWait:
// a staging loop of plain loads waits one round trip per iteration (measured 2026-12-13: the
// MQA attention at 2-3% of its floor).
__device__ __forceinline__ void CpAsync16(void* smem, const void* gmem, bool fill) {
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;" ::"r"(SmemAddr(smem)), "l"(gmem), "r"(fill ? 16 : 0)
               : "memory");
}

// D [16 x 8] += A [16 x 16] · B [16 x 8], bf16 operands in mma.sync m16n8k16's fragment layout
// (A row-major, B column-major), fp32 accumulators.
__device__ __forceinline__ void Mma16816(float (&d)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, {%8, %9}, "
      "{%0, %1, %2, %3};"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

// (lo, hi) rounded to bf16 in one 32-bit word, lo in the low half (the first of two consecutive
// elements in memory, the low half of an mma fragment register).
__device__ __forceinline__ uint32_t PackBf16(float lo, float hi) {
  const __nv_bfloat162 v = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<const uint32_t*>(&v);
}

// Closes this thread's current group of cp.async copies (a group with no copies is legal: it keeps
// the count of a pipeline uniform).
__device__ __forceinline__ void CpAsyncCommit() { asm volatile("cp.async.commit_group;" ::: "memory"); }

// Waits until at most `kPending` of this thread's committed groups are still in flight.
template <int kPending>
__device__ __forceinline__ void CpAsyncWait() {
  asm volatile("cp.async.wait_group %0;" ::"n"(kPending) : "memory");
}

// Grid for a grid-stride loop over n items (n > 0).
inline unsigned GridFor(int64_t n, int threads) {
  constexpr int64_t kMaxBlocks = int64_t{1} << 16;
  const int64_t blocks = (n + threads - 1) / threads;
  return static_cast<unsigned>(blocks < kMaxBlocks ? blocks : kMaxBlocks);
}

// Threads for a one-block-per-row kernel over rows of c elements.
inline int RowThreads(int64_t c) { return c <= 64 ? 64 : (c <= 512 ? 128 : 256); }

__device__ __forceinline__ int64_t GlobalThread() {
  return static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
}
__device__ __forceinline__ int64_t GridStride() { return static_cast<int64_t>(gridDim.x) * blockDim.x; }

// RoPE's (cos, sin) of pair i (i < head_dim / 2) at `pos`, as the CPU reference computes them: in
// double, the products and quotients by the _rn intrinsics so that nvcc contracts nothing into an
// FMA the reference does not do (SplitQkvRope and RopeTable).
__device__ __forceinline__ double2 RopeAngle(double pos, int i, int head_dim, double max_wavelength) {
  const double exponent = __ddiv_rn(__dmul_rn(2.0, static_cast<double>(i)), static_cast<double>(head_dim));
  const double timescale = pow(max_wavelength, exponent);
  const double angle = __ddiv_rn(pos, timescale);
  return make_double2(cos(angle), sin(angle));
}

// RoPE's (cos, sin) of pair i of row r: from a RopeTable ([rows][head_dim / 2]) when there is one,
// else computed from the row's position.
__device__ __forceinline__ double2 RopeCosSin(const double2* table, const int32_t* positions, int64_t r, int i,
                                              int head_dim, double max_wavelength) {
  return table != nullptr ? table[r * (head_dim / 2) + i]
                          : RopeAngle(static_cast<double>(positions[r]), i, head_dim, max_wavelength);
}

// The half-split rotation of the pair (x1, x2) by cs = (cos, sin), in double, each half rounded
// through float to T as SplitQkvRope stores it.
template <typename T>
__device__ __forceinline__ void RotatePair(double x1, double x2, double2 cs, T* out1, T* out2) {
  *out1 = FromFloat<T>(static_cast<float>(__dsub_rn(__dmul_rn(x1, cs.x), __dmul_rn(x2, cs.y))));
  *out2 = FromFloat<T>(static_cast<float>(__dadd_rn(__dmul_rn(x2, cs.x), __dmul_rn(x1, cs.y))));
}

}  // namespace blurr::gpu
