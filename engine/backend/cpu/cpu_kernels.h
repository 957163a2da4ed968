// Kernels of the CPU reference backend: free functions over raw, contiguous, row-major arrays.
//
// They trust their arguments: CpuBackend (cpu_backend.cc) validates shapes, dtypes and values and
// turns problems into absl::Status before calling here. Every kernel writes each output element
// exactly once and nothing outside its outputs, and its result does not depend on how rows are
// split over threads (each row is computed by one thread with a fixed order of operations).
//
// Shape letters: M rows, K inner dim, N output features, C width, T tokens, NH query heads,
// NKV key/value heads, HD head dim, F MLP width, S image side, p patch side, D embedding width.
//
// Precision choices (this backend is the reference the others are checked against):
//   * GEMMs are OpenBLAS sgemm (FP32 accumulation).
//   * Attention is plain loops in F32 (scores per head, softmax sums in double) that read only the
//     keys a query sees, in a fixed order: a query row's output is bit-for-bit independent of the
//     other rows, of Tq and Tk, of the thread split and of whatever masked keys hold. So a prefix
//     computed alone equals the same prefix computed jointly with a suffix, exactly.
//   * Norm statistics, softmax sums, RoPE angles and rotations and the time embedding are computed
//     in double and rounded once to float.
//   * Image resizing interpolates in float on the uint8 values and is NOT rounded back to uint8
//     (PIL would round): the result is the exact bilinear value mapped to [-1, 1].
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>

#include "engine/backend/backend.h"

namespace blurr::cpu {

// Calls fn(begin, end) over contiguous chunks covering [0, n), on up to a few threads when the total
// work (n * cost_per_item, in rough element-operations) pays for starting them; otherwise inline.
void ParallelFor(int64_t n, int64_t cost_per_item, const std::function<void(int64_t, int64_t)>& fn);

// y [M, N] = epilogue(x [M, K] · w [N, K]ᵀ + bias [N]), or y += x·wᵀ + bias (kAccumulate, kNone).
// bias may be null. Any of M, N, K may be 0. The epilogue is elementwise (kGeluTanhGate is the
// backend's: Gemm kNone into [M, 2F], then GeluTanhGate).
void Gemm(const float* x, const float* w, const float* bias, int64_t m, int64_t n, int64_t k, GemmEpilogue epilogue,
          GemmOutput output, float* y);

// out [M, C] = x · rsqrt(mean(x²) + eps) · (1 + w). out may alias x.
void RmsNorm(const float* x, const float* w, float eps, int64_t m, int64_t c, float* out);
// out [M, C] = (x − mean) · rsqrt(var + eps) · w + b (biased variance). out may alias x.
void LayerNorm(const float* x, const float* w, const float* b, float eps, int64_t m, int64_t c, float* out);
// out [M, C] = a [M, C] + b, where b is [C] broadcast over the rows (b_rows == 1) or [M, C]
// (b_rows == M). out may alias a or b.
void Add(const float* a, const float* b, int64_t m, int64_t c, int64_t b_rows, float* out);

// qkv [T, (NH + 2·NKV)·HD] → q [T, NH·HD], k, v [T, NKV·HD]; half-split RoPE on q and k at
// positions [T] unless positions is null, or with the rotations of `table` ([T][HD/2] pairs of
// (cos, sin), RopeTable's) when it is not null. NH may be 0 (q is empty). Requires HD even when
// RoPE is on.
// kv_rows (may be null: row r) names the row of k and v that row r's K and V go to.
void SplitQkvRope(const float* qkv, const int32_t* positions, const double* table, int64_t t, int num_heads,
                  int num_kv_heads, int head_dim, float max_wavelength, float* q, float* k, float* v,
                  const int32_t* kv_rows = nullptr);

// table [T][HD/2][2] = (cos, sin) of pos_r / max_wavelength^(2i/HD), as SplitQkvRope computes them.
void RopeTable(const int32_t* positions, int64_t t, int head_dim, float max_wavelength, double* table);

// out [M, F] = gelu_tanh(gate_up[:, :F]) ⊙ gate_up[:, F:].
void GeluTanhGate(const float* gate_up, int64_t m, int64_t f, float* out);

// out[i] = act(x[i]) for i in [0, n); kNone copies. out may alias x.
void Activation(const float* x, int64_t n, GemmEpilogue act, float* out);

// Row-wise softmax of x [R, N]. A row whose maximum is −inf (every logit −inf) becomes all zeros.
void Softmax(const float* x, int64_t rows, int64_t n, float* out);

// out [Tq, NH·HD] = softmax(scale · q·kᵀ, masked) · v with q [Tq, NH·HD], k, v [Tk, NKV·HD].
// Query i sees key j iff j < kv_len[i] (each in [0, Tk]) and (key_valid == null or key_valid[j] != 0);
// a query that sees no key gets zeros. NH must be a multiple of NKV.
void Attention(const float* q, const float* k, const float* v, const int32_t* kv_len, const uint8_t* key_valid,
               int64_t tq, int64_t tk, int num_heads, int num_kv_heads, int head_dim, float scale, float* out);

// out [N·T, D] = conv(images [N, 3, S, S], w [D, 3, p, p], stride p) + b [D] + pos [T, D],
// T = (S/p)², patches row-major over the grid. Requires S % p == 0.
void PatchEmbed(const float* images, const float* w, const float* b, const float* pos, int64_t n, int64_t s, int64_t p,
                int64_t d, float* out);

// Where the resized image lands in the S×S output of ResizeWithPad.
struct ResizePadGeometry {
  int64_t resized_h = 0;  // int(h / ratio), at least 1
  int64_t resized_w = 0;  // int(w / ratio), at least 1
  int64_t pad_top = 0;    // (S − resized_h) / 2; the remainder goes to the bottom
  int64_t pad_left = 0;   // (S − resized_w) / 2; the remainder goes to the right
};
// ratio = max(w/S, h/S) in double, as Python computes it. h, w, S >= 1.
ResizePadGeometry ComputeResizePadGeometry(int64_t h, int64_t w, int64_t size);

// rgb u8 [h, w, 3] → out [3, S, S]: bilinear resize (half-pixel centres, edge clamp) to the geometry
// above, black padding, values x/255·2 − 1 (padding −1). An S×S input maps exactly to x/255·2 − 1.
void ResizeWithPad(const uint8_t* rgb, int64_t h, int64_t w, int64_t size, float* out);

// out [K, dim] = [sin θ | cos θ], θ_i = 2π·t / (min_period·(max_period/min_period)^(i/(dim/2 − 1))).
// dim even, >= 2 (dim == 2 uses the fraction 0, as linspace(0, 1, 1) does).
void TimeEmbedding(const float* times, int64_t count, int64_t dim, float min_period, float max_period, float* out);

// x[i] += dt · v[i] for i in [0, n), in float (as the reference does).
void EulerUpdate(float* x, const float* v, int64_t n, float dt);

}  // namespace blurr::cpu
