// SplitQkvRope: split a fused q|k|v projection row into q, k, v and apply half-split RoPE to q, k.
//
// Design: one block per (token row, head), each thread owning rotation pairs i (i < HD/2).
// Precision follows the CPU reference exactly: timescale_i = max_wavelength^(2i/HD),
// angle = pos / timescale_i, cos, sin and the rotation itself in double, rounded once to the element type; the double products and sums use
// the _rn intrinsics so nvcc cannot contract them into FMAs the reference does not do. Those
// double pow / cos / sin made this the slowest kernel of an expert layer (ncu, H100, session 7:
// 8.45 us of ~77, for 51 rows), and the expert rotates the same positions in all ~200 of its
// splits per Act: RopeTable computes the (cos, sin) once, with the same code (RopeAngle), and
// the split then reads them, for bit-identical results. k and v may be row views of a KV cache
// (contiguous rows of NKV*HD), q may be empty (NH = 0).
//
// A split that rotates nothing where every row and head starts on 16 bytes runs as a grid-stride
// loop over 16-byte units instead (SigLIP's layers split this way until session 22; on CUDA they
// now read the projection in place, AttentionOfQkv, and the path serves other callers). The block per (row, head) moved 2-byte elements
// with one thread each and a block of 128 threads per 72-element SigLIP head: ncu (H100, one whole
// Act, session 16) put it at 10.7 us per layer for one camera and 122 us for a 16-robot pass (28 MB
// at ~230 GB/s, 3.3 ms of the pass); in 16-byte units, 4.8 and 22 us. The same units for the
// rotated splits (16 bytes of a first half and their partners, 8 pairs a thread) measured slower
// for the expert (3.97 -> 5.08 us for 51 rows, 9.8 -> 10.2 us for 800) and the one-robot prefix
// (5.9 -> 6.2 us) and faster only for the 16-robot prefix (41 -> 33 us): the rotated splits keep
// the block per (row, head), whose 64 threads of one pair each spread a few rows over every SM.
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kThreads = 128;

__global__ void RopeTableKernel(const int32_t* positions, int64_t pairs, int half, int head_dim, double max_wavelength,
                                double2* table) {
  for (int64_t e = GlobalThread(); e < pairs; e += GridStride()) {
    const int64_t r = e / half;
    table[e] = RopeAngle(static_cast<double>(positions[r]), static_cast<int>(e - r * half), head_dim, max_wavelength);
  }
}

// One block per (row, head): blockIdx.y < NH is a q head, then NKV k heads, then NKV v heads. A
// rotated head's threads each own pairs i (one load of x1, x2 and the table entry, one store of
// each half: a single round trip); v heads and unrotated splits copy. (The block per row with every
// head in turn measured 6.1 us for the expert's 51 rows on an H100, session 8: its later heads'
// loads waited behind the earlier heads' stores, which the compiler could not move past them.)
template <typename T>
__global__ void SplitQkvRopeKernel(const T* __restrict__ qkv, const int32_t* __restrict__ positions,
                                   const double2* __restrict__ table, int num_heads, int num_kv_heads, int head_dim,
                                   double max_wavelength, T* __restrict__ q, T* __restrict__ k, T* __restrict__ v,
                                   const int32_t* __restrict__ kv_rows, int64_t kv_cap) {
  const int64_t r = blockIdx.x;
  const int h = static_cast<int>(blockIdx.y);
  // K and V of row r go to row kv_rows[r] (r without a map); a row outside the cache is dropped.
  const int64_t kr = kv_rows != nullptr ? static_cast<int64_t>(kv_rows[r]) : r;
  if (h >= num_heads && (kr < 0 || kr >= kv_cap)) return;
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  const T* src = qkv + r * (q_width + 2 * kv_width) + int64_t{h} * head_dim;  // q | k | v heads in order
  T* dst = h < num_heads ? q + r * q_width + int64_t{h} * head_dim
           : h < num_heads + num_kv_heads ? k + kr * kv_width + int64_t{h - num_heads} * head_dim
                                          : v + kr * kv_width + int64_t{h - num_heads - num_kv_heads} * head_dim;
  const bool rotate = h < num_heads + num_kv_heads && (positions != nullptr || table != nullptr);
  if (!rotate) {
    for (int j = threadIdx.x; j < head_dim; j += blockDim.x) dst[j] = src[j];
    return;
  }
  const int half = head_dim / 2;
  for (int i = threadIdx.x; i < half; i += blockDim.x) {
    const double x1 = ToFloat(src[i]);
    const double x2 = ToFloat(src[i + half]);
    RotatePair(x1, x2, RopeCosSin(table, positions, r, i, head_dim, max_wavelength), &dst[i], &dst[i + half]);
  }
}

// The copy-only split in 16-byte units (header comment): a row's NH + 2·NKV heads of HD / kVec
// units each, in order.
template <typename T>
__global__ void SplitQkvCopyVecKernel(const T* __restrict__ qkv, int64_t t, int num_heads, int num_kv_heads,
                                      int head_dim, T* __restrict__ q, T* __restrict__ k, T* __restrict__ v,
                                      const int32_t* __restrict__ kv_rows, int64_t kv_cap) {
  constexpr int kVec = 16 / sizeof(T);
  const int head_units = head_dim / kVec;
  const int64_t row_units = int64_t{num_heads + 2 * num_kv_heads} * head_units;
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  const int64_t width = q_width + 2 * kv_width;
  for (int64_t e = GlobalThread(); e < t * row_units; e += GridStride()) {
    const int64_t r = e / row_units;
    const int64_t u = e - r * row_units;
    const int h = static_cast<int>(u / head_units);
    const int off = static_cast<int>(u - int64_t{h} * head_units) * kVec;
    const int64_t kr = kv_rows != nullptr ? static_cast<int64_t>(kv_rows[r]) : r;
    if (h >= num_heads && (kr < 0 || kr >= kv_cap)) continue;  // a K / V row outside the cache is dropped
    T* dst = h < num_heads ? q + r * q_width + int64_t{h} * head_dim
             : h < num_heads + num_kv_heads ? k + kr * kv_width + int64_t{h - num_heads} * head_dim
                                            : v + kr * kv_width + int64_t{h - num_heads - num_kv_heads} * head_dim;
    const T* src = qkv + r * width + int64_t{h} * head_dim;
    *reinterpret_cast<uint4*>(dst + off) = *reinterpret_cast<const uint4*>(src + off);
  }
}

}  // namespace

template <typename T>
cudaError_t SplitQkvRope(const T* qkv, const int32_t* positions, const double2* table, int64_t t, int num_heads,
                         int num_kv_heads, int head_dim, float max_wavelength, T* q, T* k, T* v, cudaStream_t stream,
                         const int32_t* kv_rows, int64_t kv_cap) {
  if (t <= 0) return cudaSuccess;
  if (kv_rows == nullptr) kv_cap = t;
  const int heads = num_heads + 2 * num_kv_heads;
  if (t > INT32_MAX || heads > 65535) return cudaErrorInvalidValue;
  const bool rotate = positions != nullptr || table != nullptr;
  constexpr int kVec = 16 / sizeof(T);
  // 16-byte units fit when every head is whole units and the bases are 16-byte aligned (rows are
  // whole heads, so every row then is too).
  if (!rotate && head_dim % kVec == 0 && Aligned16(qkv) && Aligned16(k) && Aligned16(v) &&
      (num_heads == 0 || Aligned16(q))) {
    constexpr int kVecThreads = 128;
    const int64_t units = t * heads * (head_dim / kVec);
    SplitQkvCopyVecKernel<<<GridFor(units, kVecThreads), kVecThreads, 0, stream>>>(
        qkv, t, num_heads, num_kv_heads, head_dim, q, k, v, kv_rows, kv_cap);
    return cudaGetLastError();
  }
  const int pairs = (positions != nullptr || table != nullptr) ? head_dim / 2 : head_dim;
  const int threads = pairs <= 32 ? 32 : (pairs <= 64 ? 64 : kThreads);
  SplitQkvRopeKernel<<<dim3(static_cast<unsigned>(t), static_cast<unsigned>(heads)), threads, 0, stream>>>(
      qkv, positions, table, num_heads, num_kv_heads, head_dim, static_cast<double>(max_wavelength), q, k, v, kv_rows,
      kv_cap);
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
                                         float*, float*, float*, cudaStream_t, const int32_t*, int64_t);
template cudaError_t SplitQkvRope<bf16>(const bf16*, const int32_t*, const double2*, int64_t, int, int, int, float,
                                        bf16*, bf16*, bf16*, cudaStream_t, const int32_t*, int64_t);

}  // namespace blurr::gpu
