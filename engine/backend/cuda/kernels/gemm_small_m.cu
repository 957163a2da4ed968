// The small-M GEMM: y [M, N] = x [M, K] · w [N, K]ᵀ for M ≤ 64 in bf16 (fp32 accumulation), the
// shape of every action-expert projection (M = 51 suffix rows) and of the time MLP.
//
// Why our own kernel: at M ≤ 64 the GEMM is a stream over w (each weight is used M times, far
// below the ~260 FLOP/byte where an H100 turns compute-bound), so its speed is the fraction of
// HBM bandwidth it reaches; cuBLASLt's heuristic picks tiles built for large M that leave most
// SMs idle or wait on one K loop. Here every SM streams a disjoint part of w at full width.
//
// Design:
//   * CTA = 4 warps = 128 output features (32 per warp, two m16 tiles of mma.sync m16n8k16 with
//     w as the row-major A operand and x as the column-major B operand: D[n][m]); all of M (up to
//     eight n8 tiles) per warp, so every weight is loaded exactly once in the whole grid.
//   * The K loop is split over CTAs (grid.y = splits) until the grid covers about two waves;
//     each CTA first stages its K-slice of x in shared memory (zero rows above M), which all four
//     warps read (x is small and stays in L2; w is not staged at all).
//   * w is loaded straight from global memory into mma fragments with 16-byte loads: the dot
//     product does not care in which order k is summed, so both operands use the same
//     permutation of k within a 32-wide chunk: thread (group g, lane-in-group t) loads the 8
//     contiguous values k = 8t..8t+7 of its rows and feeds words 0,1 to the first mma k16 step
//     and words 2,3 to the second. A and B agree on the permutation, so D is exact.
//   * A ring of kRing chunks of w per warp is in flight (loads for chunk c + kRing are issued as
//     chunk c is consumed), enough bytes in flight per SM to cover HBM latency.
//   * Split-K is reduced deterministically: each CTA writes its fp32 partial to the workspace,
//     the last CTA of a column tile (a per-tile arrival counter) sums the splits in split order,
//     applies the epilogue, and resets the counter for the next launch (graph replays included).
//   * Optional fused RMSNorm of x (Gemma's (1 + w) form): x·(1 + w) is staged, each row's sum of
//     squares travels with the split-K partials, and the sums are scaled by rsqrt(mean + eps)
//     before the epilogue (the bf16 rounding falls on x·(1 + w) instead of the normalized row).
//   * RoPE mode (SmallMQkvRope): for a fused q|k|v projection with head_dim % 128 == 0, a CTA takes
//     64 first-half rows of one head (warps 0, 1) and their second-half partners (warps 2, 3), and
//     writes q, k (rotated at the row's position) and v straight to their destinations (a K/V cache).
//   * Epilogues: + bias, then act (gelu-tanh, silu) or + the old y (accumulate); or the gated
//     form: w is [gate; up] (N = 2F), a CTA takes 64 gate rows (warps 0, 1) and the same 64 up
//     rows (warps 2, 3), and writes y [M, F] = gelu_tanh(gate + b) ⊙ (up + b) (the up halves pass
//     through shared memory).
#include <algorithm>

#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kWarps = 4;
constexpr int kThreads = kWarps * 32;
constexpr int kWarpRows = 32;                 // output features per warp
constexpr int kCtaRows = kWarps * kWarpRows;  // 128
constexpr int kChunk = 32;                    // k per ring slot
constexpr int kRing = 4;                      // chunks of w in flight per warp
constexpr int kMinSplitK = 128;               // smallest K-slice a CTA takes
constexpr int kMaxSplitK = 1024;              // largest K-slice (bounds the x stage)
constexpr int kMaxSplits = 64;
constexpr int kMaxM = 64;

// x stage row stride in elements: 16-byte reads of two rows by a quarter warp hit disjoint banks
// when the row stride is an odd multiple of 64 bytes.
__host__ __device__ constexpr int StageStride(int ks) { return (ks % 64 == 0) ? ks + 32 : ks; }

__host__ __device__ constexpr size_t StageBytes(int m_tiles, int ks) {
  return static_cast<size_t>(m_tiles) * 8 * StageStride(ks) * sizeof(bf16);
}

struct SmallMParams {
  const bf16* x;
  const bf16* w;
  const void* bias;  // TY [N] or null
  void* y;           // TY [M, N] (gated: [M, N / 2])
  float* partials;   // [splits][M][N] when splits > 1
  unsigned* counters;  // [tiles] when splits > 1, zero between launches
  const bf16* norm_w;  // [K]: x is RMS-normalized with (1 + norm_w) first; null: no norm
  float eps;
  float* row_sq;       // [tiles][splits][kMaxM] sum-of-squares partials (norm with splits > 1)
  // RoPE mode (rope_half > 0): w is a fused q|k|v projection of heads of 2·rope_half rows; the
  // result goes to q [M, q_width], k, v [M, kv_width] with half-split RoPE on q and k.
  int rope_half;
  int q_width, kv_width;
  const int32_t* positions;  // [M]
  double max_wavelength;
  void* q_out;
  void* k_out;
  void* v_out;
  int m, n, k;
  int split_k;  // K-slice per CTA (multiple of kChunk)
  int splits;
  bool accumulate;
  bool gated;
  Act act;
};

__device__ __forceinline__ uint4 LoadStreaming(const bf16* p) {
  uint4 v;
  asm volatile("ld.global.nc.L1::no_allocate.v4.u32 {%0, %1, %2, %3}, [%4];"
               : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w)
               : "l"(p));
  return v;
}

__device__ __forceinline__ void Mma(float (&d)[4], uint32_t a0, uint32_t a1, uint32_t a2, uint32_t a3, uint32_t b0,
                                    uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0, %1, %2, %3}, {%4, %5, %6, %7}, {%8, %9}, "
      "{%0, %1, %2, %3};"
      : "+f"(d[0]), "+f"(d[1]), "+f"(d[2]), "+f"(d[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}

__device__ __forceinline__ float Activate(float v, Act act) {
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

// The weight row (output feature) of warp `warp`'s local row r (0..31) in CTA tile `tile`. In the
// paired modes warps 2, 3 take the partners of warps 0, 1's rows: the up rows of their gate rows
// (gated), the second-half rows of their first-half rows within a head (RoPE).
__device__ __forceinline__ int WeightRow(const SmallMParams& p, int tile, int warp, int r) {
  if (p.rope_half > 0) {
    const int tiles_per_head = p.rope_half / (kCtaRows / 2);
    const int head = tile / tiles_per_head;
    const int sub = tile % tiles_per_head;
    return head * 2 * p.rope_half + sub * (kCtaRows / 2) + (warp & 1) * kWarpRows + r + (warp >= 2 ? p.rope_half : 0);
  }
  if (!p.gated) return tile * kCtaRows + warp * kWarpRows + r;
  const int half = p.n / 2;  // F
  const int f = tile * (kCtaRows / 2) + (warp & 1) * kWarpRows + r;
  return warp < 2 ? f : half + f;
}

// RoPE epilogue of a first-half warp: its sums a (rows nrow) and the partner sums b (rows n + half,
// `partner` in the exchange layout), rotated for q and k heads, copied for v, to q / k / v. The
// angle pos / max_wavelength^(2i/HD) is formed in double (as the reference), reduced to [−π, π]
// in double, and its cos / sin taken in float: ~1e-7 from the reference's double cos / sin, far
// below the bf16 result's rounding. `pos` holds the positions of the thread's rows (read up front:
// a global load inside these branches would be one serialized round trip per element).
template <int MT, typename TY>
__device__ __forceinline__ void RopeEpilogue(const SmallMParams& p, const int (&nrow)[2][2], const int (&pos)[MT][2],
                                             int t, int lane, const float (&acc)[2][MT][4], const float* partner) {
  const int head_dim = 2 * p.rope_half;
  const int rotated = p.q_width + p.kv_width;  // q and k columns get RoPE, v does not
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int hr = 0; hr < 2; ++hr) {
      const int n = nrow[i][hr];  // a first-half row
      const int d = n % head_dim;  // < rope_half
      double timescale = 0.0;
      if (n < rotated) {
        const double exponent = __ddiv_rn(__dmul_rn(2.0, static_cast<double>(d)), static_cast<double>(head_dim));
        timescale = pow(p.max_wavelength, exponent);
      }
      TY* dst;
      int64_t stride;
      int col;
      if (n < p.q_width) {
        dst = static_cast<TY*>(p.q_out);
        stride = p.q_width;
        col = n;
      } else if (n < rotated) {
        dst = static_cast<TY*>(p.k_out);
        stride = p.kv_width;
        col = n - p.q_width;
      } else {
        dst = static_cast<TY*>(p.v_out);
        stride = p.kv_width;
        col = n - rotated;
      }
#pragma unroll
      for (int j = 0; j < MT; ++j)
#pragma unroll
        for (int lo = 0; lo < 2; ++lo) {
          const int e = 2 * hr + lo;
          const int m = 8 * j + 2 * t + lo;
          if (m >= p.m) continue;
          float a = acc[i][j][e];
          float b = partner[((i * MT + j) * 4 + e) * 32 + lane];
          if (n < rotated) {
            const double angle = __ddiv_rn(static_cast<double>(pos[j][lo]), timescale);
            const double reduced = angle - 6.283185307179586 * rint(angle * 0.15915494309189535);
            float sn, cs;
            sincosf(static_cast<float>(reduced), &sn, &cs);
            const float ra = a * cs - b * sn;
            const float rb = b * cs + a * sn;
            a = ra;
            b = rb;
          }
          TY* row = dst + static_cast<int64_t>(m) * stride;
          row[col] = FromFloat<TY>(a);
          row[col + p.rope_half] = FromFloat<TY>(b);
        }
    }
}

template <int MT, typename TY>
__global__ void __launch_bounds__(kThreads) SmallMGemmKernel(SmallMParams p) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  bf16* xs = reinterpret_cast<bf16*>(smem_raw);
  const int tile = blockIdx.x;
  const int split = blockIdx.y;
  const int k0 = split * p.split_k;
  const int ks = min(p.split_k, p.k - k0);
  const int ld = StageStride(p.split_k);
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;  // mma group: row within an 8-row slab
  const int t = lane & 3;   // thread within the group: k-octet

  float acc[2][MT][4];
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < MT; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.0f;

  const int rows_limit = p.gated ? p.n / 2 : p.n;
  const int first_local = (p.gated ? tile * (kCtaRows / 2) + (warp & 1) * kWarpRows : tile * kCtaRows + warp * kWarpRows);
  const bool active = first_local < rows_limit;  // N is a multiple of 32: a warp is all in or all out
  // Row pointers of the four 8-row slabs this thread loads: tile i (0, 1), half h (rows g, g + 8).
  const bf16* wp[2][2];
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      wp[i][h] = p.w + static_cast<int64_t>(WeightRow(p, tile, warp, active ? 16 * i + 8 * h + g : 0)) * p.k + k0 + 8 * t;
    }
  const int chunks = ks / kChunk;
  uint4 ring[kRing][2][2];
  // The first ring of weights does not depend on the previous kernel: with programmatic dependent
  // launch it is fetched while that kernel finishes. griddepcontrol.wait then blocks until the
  // previous grid has completed and its writes (x, y, the counters) are visible; without the
  // launch attribute it returns at once.
  if (active) {
#pragma unroll
    for (int u = 0; u < kRing; ++u) {
      if (u < chunks) {
#pragma unroll
        for (int i = 0; i < 2; ++i)
#pragma unroll
          for (int h = 0; h < 2; ++h) ring[u][i][h] = LoadStreaming(wp[i][h] + u * kChunk);
      }
    }
  }
  asm volatile("griddepcontrol.wait;" ::: "memory");

  // Stage x[:, k0 : k0 + ks] (rows >= M as zeros), 16 bytes per thread per step. With the fused
  // norm the staged values are x·(1 + norm_w) and each row's sum of squares of x over the slice
  // is kept (a warp per row, its lanes in a fixed order: deterministic); the 1/rms factor, which
  // needs the whole row, is applied to the sums after the K reduction.
  __shared__ float row_sq[kMaxM];
  __shared__ float row_scale[kMaxM];
  const int vec_per_row = ks / 8;
  if (p.norm_w == nullptr) {
    const int total = MT * 8 * vec_per_row;
    for (int e = threadIdx.x; e < total; e += kThreads) {
      const int r = e / vec_per_row;
      const int c = (e % vec_per_row) * 8;
      uint4 v = make_uint4(0, 0, 0, 0);
      if (r < p.m) v = *reinterpret_cast<const uint4*>(p.x + static_cast<int64_t>(r) * p.k + k0 + c);
      *reinterpret_cast<uint4*>(xs + r * ld + c) = v;
    }
  } else {
    for (int r = warp; r < MT * 8; r += kWarps) {
      float sq = 0.0f;
      for (int v = lane; v < vec_per_row; v += 32) {
        const int c = v * 8;
        uint4 raw = make_uint4(0, 0, 0, 0);
        if (r < p.m) {
          raw = *reinterpret_cast<const uint4*>(p.x + static_cast<int64_t>(r) * p.k + k0 + c);
          const uint4 wraw = *reinterpret_cast<const uint4*>(p.norm_w + k0 + c);
          const bf16* xv = reinterpret_cast<const bf16*>(&raw);
          const bf16* wv = reinterpret_cast<const bf16*>(&wraw);
          uint4 scaled;
          bf16* sv = reinterpret_cast<bf16*>(&scaled);
#pragma unroll
          for (int q = 0; q < 8; ++q) {
            const float f = __bfloat162float(xv[q]);
            sq += f * f;
            sv[q] = __float2bfloat16_rn(f * (1.0f + __bfloat162float(wv[q])));
          }
          raw = scaled;
        }
        *reinterpret_cast<uint4*>(xs + r * ld + c) = raw;
      }
      sq = WarpSum(sq);
      if (lane == 0) row_sq[r] = sq;
    }
  }
  __syncthreads();

  if (active) {
    for (int c0 = 0; c0 < chunks; c0 += kRing) {
#pragma unroll
      for (int u = 0; u < kRing; ++u) {
        const int c = c0 + u;
        if (c < chunks) {
          const bf16* xrow = xs + g * ld + c * kChunk + 8 * t;
#pragma unroll
          for (int j = 0; j < MT; ++j) {
            const uint4 b = *reinterpret_cast<const uint4*>(xrow + j * 8 * ld);
#pragma unroll
            for (int i = 0; i < 2; ++i) {
              const uint4& lo = ring[u][i][0];  // rows g
              const uint4& hi = ring[u][i][1];  // rows g + 8
              Mma(acc[i][j], lo.x, hi.x, lo.y, hi.y, b.x, b.y);
              Mma(acc[i][j], lo.z, hi.z, lo.w, hi.w, b.z, b.w);
            }
          }
          if (c + kRing < chunks) {
#pragma unroll
            for (int i = 0; i < 2; ++i)
#pragma unroll
              for (int h = 0; h < 2; ++h) ring[u][i][h] = LoadStreaming(wp[i][h] + (c + kRing) * kChunk);
          }
        }
      }
    }
  }

  // The weights are consumed: a programmatic dependent (the next projection) may start fetching
  // its own while this grid reduces and writes (it still waits for this grid's completion before
  // it reads anything this grid writes).
  asm volatile("griddepcontrol.launch_dependents;");

  // Accumulator (i, j, e) holds D[row][col] for weight row 16 i + g + 8 (e >= 2) of the warp and
  // x row 8 j + 2 t + (e & 1). The rows are computed once here; below, every global load of the
  // epilogues (partials, row sums, bias, the old y, positions) is issued in a branch-free group
  // (rows >= M clamped to M - 1 and never stored): a load inside a per-element branch costs one
  // serialized round trip each, which made a launch ~100-400 us (measured 2026-12-13).
  int nrow[2][2];  // [i][hr]: weight row of the thread's rows g + 8 hr of m16 tile i
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int hr = 0; hr < 2; ++hr) nrow[i][hr] = WeightRow(p, tile, warp, active ? 16 * i + g + 8 * hr : 0);
  int mrow[MT][2];  // [j][lo]: x row, clamped
  bool mvalid[MT][2];
#pragma unroll
  for (int j = 0; j < MT; ++j)
#pragma unroll
    for (int lo = 0; lo < 2; ++lo) {
      const int m = 8 * j + 2 * t + lo;
      mvalid[j][lo] = m < p.m;
      mrow[j][lo] = min(m, p.m - 1);
    }
  // Element (m, n) of accumulator (i, j, e) in an [M, N] matrix (y, or one split's partials).
  auto OutIndex = [&](int i, int j, int e) {
    return static_cast<int64_t>(mrow[j][e & 1]) * p.n + nrow[i][e >> 1];
  };

  if (p.splits > 1) {
    if (active) {
      float* part = p.partials + static_cast<int64_t>(split) * p.m * p.n;
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < MT; ++j)
#pragma unroll
          for (int e = 0; e < 4; ++e) {
            if (mvalid[j][e & 1]) part[OutIndex(i, j, e)] = acc[i][j][e];
          }
    }
    if (p.norm_w != nullptr && threadIdx.x < p.m) {
      p.row_sq[(static_cast<int64_t>(tile) * p.splits + split) * kMaxM + threadIdx.x] = row_sq[threadIdx.x];
    }
    __threadfence();
    __syncthreads();
    __shared__ bool last;
    if (threadIdx.x == 0) last = atomicAdd(&p.counters[tile], 1u) == static_cast<unsigned>(p.splits - 1);
    __syncthreads();
    if (!last) return;
    __threadfence();
    if (active) {
      // Splits in order (deterministic); each split's loads of all accumulators in one group.
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < MT; ++j)
#pragma unroll
          for (int e = 0; e < 4; ++e) acc[i][j][e] = 0.0f;
      for (int q = 0; q < p.splits; ++q) {
        const float* part = p.partials + static_cast<int64_t>(q) * p.m * p.n;
#pragma unroll
        for (int i = 0; i < 2; ++i) {  // half the accumulators per group: fewer live registers
          float v[MT][4];
#pragma unroll
          for (int j = 0; j < MT; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) {
              v[j][e] = __ldcg(&part[OutIndex(i, j, e)]);
            }
#pragma unroll
          for (int j = 0; j < MT; ++j)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[i][j][e] += v[j][e];
        }
      }
    }
    if (p.norm_w != nullptr && threadIdx.x < p.m) {
      const float* sq = p.row_sq + static_cast<int64_t>(tile) * p.splits * kMaxM + threadIdx.x;
      float total = 0.0f;
      for (int q0 = 0; q0 < p.splits; q0 += 8) {
        float v[8];
#pragma unroll
        for (int u = 0; u < 8; ++u) v[u] = __ldcg(&sq[static_cast<int64_t>(min(q0 + u, p.splits - 1)) * kMaxM]);
#pragma unroll
        for (int u = 0; u < 8; ++u) total += q0 + u < p.splits ? v[u] : 0.0f;
      }
      row_sq[threadIdx.x] = total;
    }
    if (threadIdx.x == 0) p.counters[tile] = 0;
  }

  // The fused norm: every sum of row m times rsqrt(mean(x_m²) + eps).
  if (p.norm_w != nullptr) {
    if (threadIdx.x < kMaxM) {
      row_scale[threadIdx.x] =
          threadIdx.x < p.m ? rsqrtf(row_sq[threadIdx.x] / static_cast<float>(p.k) + p.eps) : 0.0f;
    }
    __syncthreads();
#pragma unroll
    for (int i = 0; i < 2; ++i)
#pragma unroll
      for (int j = 0; j < MT; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[i][j][e] *= row_scale[8 * j + 2 * t + (e & 1)];
  }

  if (!p.gated && p.rope_half == 0) {
    if (!active) return;
    TY* y = static_cast<TY*>(p.y);
    float bias[2][2] = {{0.0f, 0.0f}, {0.0f, 0.0f}};
    if (p.bias != nullptr) {
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int hr = 0; hr < 2; ++hr) bias[i][hr] = ToFloat(static_cast<const TY*>(p.bias)[nrow[i][hr]]);
    }
#pragma unroll
    for (int i = 0; i < 2; ++i) {  // half the accumulators at a time: fewer live registers
      float old[MT][4] = {};
      if (p.accumulate) {
#pragma unroll
        for (int j = 0; j < MT; ++j)
#pragma unroll
          for (int e = 0; e < 4; ++e) old[j][e] = ToFloat(y[OutIndex(i, j, e)]);
      }
#pragma unroll
      for (int j = 0; j < MT; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          if (mvalid[j][e & 1]) {
            const float v = acc[i][j][e] + bias[i][e >> 1];
            y[OutIndex(i, j, e)] = FromFloat<TY>(p.accumulate ? old[j][e] + v : Activate(v, p.act));
          }
        }
    }
    return;
  }

  // Paired modes: warps 2, 3 hand their sums (up rows, second-half rows) to warps 0, 1 through
  // shared memory (the x stage is free again once every warp is past its K loop).
  __syncthreads();
  float* up = reinterpret_cast<float*>(smem_raw);  // [2 warps][2][MT][4][32 lanes]
  constexpr int kPerWarp = 2 * MT * 4 * 32;
  if (warp >= 2 && active) {
#pragma unroll
    for (int i = 0; i < 2; ++i)
#pragma unroll
      for (int j = 0; j < MT; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) up[(warp - 2) * kPerWarp + ((i * MT + j) * 4 + e) * 32 + lane] = acc[i][j][e];
  }
  __syncthreads();
  if (warp >= 2 || !active) return;
  if (p.rope_half > 0) {
    int pos[MT][2];
#pragma unroll
    for (int j = 0; j < MT; ++j)
#pragma unroll
      for (int lo = 0; lo < 2; ++lo) pos[j][lo] = p.positions[mrow[j][lo]];
    RopeEpilogue<MT, TY>(p, nrow, pos, t, lane, acc, up + warp * kPerWarp);
    return;
  }
  const int half = p.n / 2;
  const TY* bias = static_cast<const TY*>(p.bias);
  TY* y = static_cast<TY*>(p.y);
  float bias_gate[2][2] = {{0.0f, 0.0f}, {0.0f, 0.0f}};
  float bias_up[2][2] = {{0.0f, 0.0f}, {0.0f, 0.0f}};
  if (bias != nullptr) {
#pragma unroll
    for (int i = 0; i < 2; ++i)
#pragma unroll
      for (int hr = 0; hr < 2; ++hr) {
        bias_gate[i][hr] = ToFloat(bias[nrow[i][hr]]);
        bias_up[i][hr] = ToFloat(bias[half + nrow[i][hr]]);
      }
  }
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < MT; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        if (mvalid[j][e & 1]) {
          const int f = nrow[i][e >> 1];
          const float gate = acc[i][j][e] + bias_gate[i][e >> 1];
          const float upv = up[warp * kPerWarp + ((i * MT + j) * 4 + e) * 32 + lane] + bias_up[i][e >> 1];
          y[static_cast<int64_t>(mrow[j][e & 1]) * half + f] = FromFloat<TY>(GeluTanh(gate) * upv);
        }
      }
}

template <int MT, typename TY>
cudaError_t LaunchMt(const SmallMParams& p, const SmallMGemmPlan& plan, bool dependent_launch, cudaStream_t stream) {
  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(static_cast<unsigned>(plan.tiles), static_cast<unsigned>(plan.splits));
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = plan.smem_bytes;
  config.stream = stream;
  cudaLaunchAttribute attribute = {};
  attribute.id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attribute.val.programmaticStreamSerializationAllowed = 1;
  config.attrs = &attribute;
  config.numAttrs = dependent_launch ? 1 : 0;
  return cudaLaunchKernelEx(&config, SmallMGemmKernel<MT, TY>, p);
}

template <typename TY>
cudaError_t Dispatch(const SmallMParams& p, const SmallMGemmPlan& plan, bool dependent_launch, cudaStream_t stream) {
  switch ((p.m + 7) / 8) {
    case 1: return LaunchMt<1, TY>(p, plan, dependent_launch, stream);
    case 2: return LaunchMt<2, TY>(p, plan, dependent_launch, stream);
    case 3: return LaunchMt<3, TY>(p, plan, dependent_launch, stream);
    case 4: return LaunchMt<4, TY>(p, plan, dependent_launch, stream);
    case 5: return LaunchMt<5, TY>(p, plan, dependent_launch, stream);
    case 6: return LaunchMt<6, TY>(p, plan, dependent_launch, stream);
    case 7: return LaunchMt<7, TY>(p, plan, dependent_launch, stream);
    case 8: return LaunchMt<8, TY>(p, plan, dependent_launch, stream);
    default: return cudaErrorInvalidValue;
  }
}

template <int MT, typename TY>
cudaError_t RaiseSmem() {
  return cudaFuncSetAttribute(SmallMGemmKernel<MT, TY>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                              static_cast<int>(StageBytes(8, kMaxSplitK)));
}

template <typename TY>
cudaError_t RaiseSmemAll() {
  const cudaError_t errors[] = {RaiseSmem<1, TY>(), RaiseSmem<2, TY>(), RaiseSmem<3, TY>(), RaiseSmem<4, TY>(),
                                RaiseSmem<5, TY>(), RaiseSmem<6, TY>(), RaiseSmem<7, TY>(), RaiseSmem<8, TY>()};
  for (cudaError_t e : errors) {
    if (e != cudaSuccess) return e;
  }
  return cudaSuccess;
}

// The fields every mode shares; false when a split-K plan lacks its workspace.
bool BaseParams(const bf16* x, const bf16* norm_w, float eps, const bf16* w, int64_t m, int64_t n, int64_t k,
                const SmallMGemmPlan& plan, const SmallMGemmWorkspace& workspace, SmallMParams* p) {
  if (plan.splits > 1 && (workspace.partials == nullptr || workspace.counters == nullptr ||
                          (norm_w != nullptr && workspace.row_sq == nullptr))) {
    return false;
  }
  *p = {};
  p->x = x;
  p->w = w;
  p->partials = workspace.partials;
  p->counters = workspace.counters;
  p->norm_w = norm_w;
  p->eps = eps;
  p->row_sq = workspace.row_sq;
  p->m = static_cast<int>(m);
  p->n = static_cast<int>(n);
  p->k = static_cast<int>(k);
  p->split_k = plan.split_k;
  p->splits = plan.splits;
  p->act = Act::kNone;
  return true;
}

}  // namespace

bool SmallMGemmSupports(int64_t m, int64_t n, int64_t k, bool gated) {
  static_assert(kSmallMGemmMaxM == kMaxM, "the shared row statistics hold kMaxM rows");
  if (m < 1 || m > kSmallMGemmMaxM || k < kChunk || k % kChunk != 0 || k > INT32_MAX / 2) return false;
  if (n < 32 || n % 32 != 0 || n > INT32_MAX / 2 || m * n > INT32_MAX) return false;
  return !gated || n % 64 == 0;  // each half a whole number of warps
}

SmallMGemmPlan PlanSmallMGemm(int64_t m, int64_t n, int64_t k, bool gated, int num_sms, size_t max_workspace_bytes,
                              size_t max_counters, size_t max_row_sq, int max_splits) {
  SmallMGemmPlan plan;
  const int64_t rows_per_tile = gated ? kCtaRows / 2 : kCtaRows;
  const int64_t out_rows = gated ? n / 2 : n;
  plan.tiles = static_cast<int>((out_rows + rows_per_tile - 1) / rows_per_tile);
  const int64_t chunks = k / kChunk;
  // Splits: enough CTAs for about two waves, each at least kMinSplitK deep, none deeper than
  // kMaxSplitK; fewer when the partials would not fit the workspace (or the counters).
  const int64_t target = 2 * static_cast<int64_t>(std::max(num_sms, 1));
  const int64_t min_splits = (k + kMaxSplitK - 1) / kMaxSplitK;
  int64_t splits = std::max<int64_t>(min_splits, (target + plan.tiles - 1) / plan.tiles);
  splits = std::min<int64_t>(splits, std::max<int64_t>(min_splits, k / kMinSplitK));
  splits = std::min<int64_t>(std::max<int64_t>(splits, 1), std::min(kMaxSplits, std::max(max_splits, 1)));
  splits = std::max(splits, min_splits);
  auto fits = [&](int64_t s) {
    return s == 1 || (static_cast<size_t>(s * m * n) * sizeof(float) <= max_workspace_bytes &&
                      static_cast<size_t>(plan.tiles) <= max_counters &&
                      static_cast<size_t>(plan.tiles * s * kMaxM) <= max_row_sq);
  };
  while (splits > min_splits && !fits(splits)) --splits;
  const int64_t chunks_per_split = (chunks + splits - 1) / splits;
  plan.split_k = static_cast<int>(chunks_per_split * kChunk);
  plan.splits = static_cast<int>((chunks + chunks_per_split - 1) / chunks_per_split);
  plan.workspace_bytes = plan.splits > 1 ? static_cast<size_t>(plan.splits) * m * n * sizeof(float) : 0;
  // The paired epilogues (gated, RoPE) exchange two warps' sums through the same memory.
  plan.smem_bytes = std::max(StageBytes(static_cast<int>((m + 7) / 8), plan.split_k),
                             static_cast<size_t>(2 * 2 * 8 * 4 * 32) * sizeof(float));
  plan.ok = plan.split_k <= kMaxSplitK && fits(plan.splits);
  return plan;
}

cudaError_t InitSmallMGemm() {
  const cudaError_t a = RaiseSmemAll<float>();
  if (a != cudaSuccess) return a;
  return RaiseSmemAll<bf16>();
}

template <typename TY>
cudaError_t SmallMGemm(const bf16* x, const bf16* norm_w, float eps, const bf16* w, const TY* bias, int64_t m,
                       int64_t n, int64_t k, bool accumulate, Act act, bool gated, TY* y, const SmallMGemmPlan& plan,
                       const SmallMGemmWorkspace& workspace, bool dependent_launch, cudaStream_t stream) {
  if (!plan.ok || !SmallMGemmSupports(m, n, k, gated) || (gated && (accumulate || act != Act::kNone))) {
    return cudaErrorInvalidValue;
  }
  SmallMParams p;
  if (!BaseParams(x, norm_w, eps, w, m, n, k, plan, workspace, &p)) return cudaErrorInvalidValue;
  p.bias = bias;
  p.y = y;
  p.accumulate = accumulate;
  p.gated = gated;
  p.act = act;
  return Dispatch<TY>(p, plan, dependent_launch, stream);
}

template <typename TY>
cudaError_t SmallMQkvRope(const bf16* x, const bf16* norm_w, float eps, const bf16* w, int64_t m, int64_t k,
                          const int32_t* positions, int num_heads, int num_kv_heads, int head_dim,
                          float max_wavelength, TY* q, TY* k_out, TY* v_out, const SmallMGemmPlan& plan,
                          const SmallMGemmWorkspace& workspace, bool dependent_launch, cudaStream_t stream) {
  const int64_t n = int64_t{num_heads + 2 * num_kv_heads} * head_dim;
  if (!plan.ok || !SmallMQkvRopeSupports(m, k, num_heads, num_kv_heads, head_dim) || positions == nullptr) {
    return cudaErrorInvalidValue;
  }
  SmallMParams p;
  if (!BaseParams(x, norm_w, eps, w, m, n, k, plan, workspace, &p)) return cudaErrorInvalidValue;
  p.rope_half = head_dim / 2;
  p.q_width = num_heads * head_dim;
  p.kv_width = num_kv_heads * head_dim;
  p.positions = positions;
  p.max_wavelength = static_cast<double>(max_wavelength);
  p.q_out = q;
  p.k_out = k_out;
  p.v_out = v_out;
  return Dispatch<TY>(p, plan, dependent_launch, stream);
}

bool SmallMQkvRopeSupports(int64_t m, int64_t k, int num_heads, int num_kv_heads, int head_dim) {
  if (num_heads < 0 || num_kv_heads < 1 || head_dim <= 0 || head_dim % kCtaRows != 0) return false;
  const int64_t n = int64_t{num_heads + 2 * num_kv_heads} * head_dim;
  return SmallMGemmSupports(m, n, k, /*gated=*/false);
}

template cudaError_t SmallMQkvRope<bf16>(const bf16*, const bf16*, float, const bf16*, int64_t, int64_t,
                                         const int32_t*, int, int, int, float, bf16*, bf16*, bf16*,
                                         const SmallMGemmPlan&, const SmallMGemmWorkspace&, bool, cudaStream_t);

template cudaError_t SmallMGemm<float>(const bf16*, const bf16*, float, const bf16*, const float*, int64_t, int64_t,
                                       int64_t, bool, Act, bool, float*, const SmallMGemmPlan&,
                                       const SmallMGemmWorkspace&, bool, cudaStream_t);
template cudaError_t SmallMGemm<bf16>(const bf16*, const bf16*, float, const bf16*, const bf16*, int64_t, int64_t,
                                      int64_t, bool, Act, bool, bf16*, const SmallMGemmPlan&, const SmallMGemmWorkspace&,
                                      bool, cudaStream_t);

}  // namespace blurr::gpu
