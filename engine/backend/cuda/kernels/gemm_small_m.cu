// The small-M GEMM: y [M, N] = x [M, K] · w [N, K]ᵀ for M ≤ 64 in bf16 (fp32 accumulation), the
// shape of every action-expert projection (M = 51 suffix rows) and of the time MLP.
//
// Why our own kernel: at M ≤ 64 the GEMM is a stream over w (each weight is used M times, far
// below the ~260 FLOP/byte where an H100 turns compute-bound), so its speed is the fraction of
// HBM bandwidth it reaches; cuBLASLt's heuristic picks tiles built for large M that leave most
// SMs idle or wait on one K loop. Here every SM streams a disjoint part of w at full width.
//
// Design:
//   * A tile is 64 output features (weight rows) × all of M. A CTA = 4 warps, one m16 tile of
//     mma.sync m16n8k16 per warp (w as the row-major A operand, x as the column-major B operand:
//     D[n][m]), all of M (up to eight n8 tiles) per warp, so every weight is loaded exactly once.
//   * K is split over the CTAs of a thread-block cluster (1, 2, 4 or 8 CTAs, the smallest that
//     gives the grid one CTA per SM): grid = (cluster size, tiles). Each CTA stages its K-slice of
//     x in shared memory (zero rows above M), streams its slice of the tile's weights, and leaves
//     its fp32 partial tile in its own shared memory. After a cluster barrier, CTA s of the
//     cluster owns 1/size of the tile's outputs: it sums them over the cluster's partials through
//     distributed shared memory in rank order (so results are bitwise repeatable), applies the
//     epilogue and stores. Nothing goes through global memory but w, x and y: no workspace, no
//     counters, and the reduction is spread over every CTA instead of a last one per tile (the
//     split-K kernel before this one was measured at 95-423 us per expert projection on an H100,
//     its serial reduction of 16 splits in one CTA per tile among the causes).
//   * w is loaded straight from global memory into mma fragments with 16-byte loads: the dot
//     product does not care in which order k is summed, so both operands use the same
//     permutation of k within a 32-wide chunk: thread (group g, lane-in-group t) loads the 8
//     contiguous values k = 8t..8t+7 of its rows and feeds words 0,1 to the first mma k16 step
//     and words 2,3 to the second. A and B agree on the permutation, so D is exact.
//   * A ring of kRing chunks of w per warp is in flight (loads for chunk c + kRing are issued as
//     chunk c is consumed): 32 KiB per CTA, enough to cover HBM latency with one CTA per SM. The
//     first ring is fetched before griddepcontrol.wait: with programmatic dependent launch it
//     overlaps the previous kernel's tail (w is never written by the kernel before).
//   * Optional fused RMSNorm of x (Gemma's (1 + w) form): x·(1 + w) is staged, each CTA keeps its
//     slice's sum of squares per row, the cluster sums them in rank order, and the reduced sums are
//     scaled by rsqrt(mean + eps) before the epilogue (the bf16 rounding falls on x·(1 + w)
//     instead of the normalized row).
//   * The tile's 64 rows are mapped per mode: plain, 64 consecutive features; gated (w is
//     [gate; up], N = 2F), 32 gate rows and the same 32 up rows, and y [M, F] =
//     gelu_tanh(gate + b) ⊙ (up + b); RoPE (SmallMQkvRope, a fused q|k|v projection with head_dim
//     % 64 == 0), 32 first-half rows of one head and their second-half partners, written rotated
//     (q, k) or copied (v) straight to their destinations (a K/V cache). Plain epilogues: + bias,
//     then act (gelu-tanh, silu) or + the old y (accumulate).
#include <cooperative_groups.h>

#include <algorithm>

#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

namespace cg = cooperative_groups;

constexpr int kWarps = 4;
constexpr int kThreads = kWarps * 32;
constexpr int kTileRows = 16 * kWarps;  // 64 weight rows per tile
constexpr int kHalfRows = kTileRows / 2;  // paired modes: 32 rows and their 32 partners
constexpr int kChunk = 32;              // k per ring slot
constexpr int kRing = 8;                // chunks of w in flight per warp
constexpr int kMaxCluster = 8;          // portable cluster size
constexpr int kMaxSliceK = 1024;        // deepest K-slice a CTA stages
constexpr int kMaxM = 64;
constexpr int kRedStride = kTileRows + 4;  // partial tile row stride (floats): conflict-free stores

// x stage row stride in elements: 16-byte reads of two rows by a quarter warp hit disjoint banks
// when the row stride is an odd multiple of 64 bytes.
__host__ __device__ constexpr int StageStride(int ks) { return (ks % 64 == 0) ? ks + 32 : ks; }

__host__ __device__ constexpr size_t StageBytes(int m_tiles, int ks) {
  return static_cast<size_t>(m_tiles) * 8 * StageStride(ks) * sizeof(bf16);
}

// The partial tile [m][row] (fp32) after the x stage, 16-byte aligned.
__host__ __device__ constexpr size_t RedOffset(int m_tiles, int ks) { return (StageBytes(m_tiles, ks) + 15) / 16 * 16; }

__host__ __device__ constexpr size_t SmemBytes(int m_tiles, int ks) {
  return RedOffset(m_tiles, ks) + static_cast<size_t>(m_tiles) * 8 * kRedStride * sizeof(float);
}

enum class Mode { kPlain, kGated, kRope };

struct SmallMParams {
  const bf16* x;
  const bf16* w;
  const void* bias;  // TY [N] or null
  void* y;           // TY [M, N] (gated: [M, N / 2])
  const bf16* norm_w;  // [K]: x is RMS-normalized with (1 + norm_w) first; null: no norm
  float eps;
  // RoPE mode: w is a fused q|k|v projection of heads of 2·rope_half rows; the result goes to
  // q [M, q_width], k, v [M, kv_width] with half-split RoPE on q and k.
  int rope_half;
  int q_width, kv_width;
  const int32_t* positions;  // [M]
  double max_wavelength;
  void* q_out;
  void* k_out;
  void* v_out;
  int m, n, k;
  int slice_chunks;  // chunks of kChunk per CTA's K-slice
  bool accumulate;
  Mode mode;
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

// The weight row of tile-local row r (0..63), or -1 past the end of w (plain mode's last tile).
__device__ __forceinline__ int WeightRow(const SmallMParams& p, int tile, int r) {
  switch (p.mode) {
    case Mode::kPlain: {
      const int row = tile * kTileRows + r;
      return row < p.n ? row : -1;
    }
    case Mode::kGated: {
      const int f = tile * kHalfRows + (r % kHalfRows);
      return r < kHalfRows ? f : p.n / 2 + f;
    }
    case Mode::kRope: {
      const int tiles_per_head = p.rope_half / kHalfRows;
      const int head = tile / tiles_per_head;
      const int sub = tile % tiles_per_head;
      return head * 2 * p.rope_half + sub * kHalfRows + (r % kHalfRows) + (r < kHalfRows ? 0 : p.rope_half);
    }
  }
  return -1;
}

// RoPE of one (first-half row n, partner) pair at x row m: rotated for q and k, copied for v. The
// angle pos / max_wavelength^(2i/HD) is formed in double (as the reference), reduced to [−π, π] in
// double, and its cos / sin taken in float: ~1e-7 from the reference's double cos / sin, far below
// the bf16 result's rounding.
template <typename TY>
__device__ __forceinline__ void StoreRope(const SmallMParams& p, int n, int m, int pos, float a, float b) {
  const int head_dim = 2 * p.rope_half;
  const int rotated = p.q_width + p.kv_width;  // q and k columns get RoPE, v does not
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
  if (n < rotated) {
    const int d = n % head_dim;  // < rope_half
    const double exponent = __ddiv_rn(__dmul_rn(2.0, static_cast<double>(d)), static_cast<double>(head_dim));
    const double timescale = pow(p.max_wavelength, exponent);
    const double angle = __ddiv_rn(static_cast<double>(pos), timescale);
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

template <int MT, typename TY>
__global__ void __launch_bounds__(kThreads) SmallMGemmKernel(const __grid_constant__ SmallMParams p) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  constexpr int kRowsM = MT * 8;  // staged x rows (zeros above M)
  cg::cluster_group cluster = cg::this_cluster();
  const int split = static_cast<int>(cluster.block_rank());
  const int cluster_size = static_cast<int>(cluster.num_blocks());
  const int tile = blockIdx.y;
  const int chunks_total = p.k / kChunk;
  const int c_begin = min(split * p.slice_chunks, chunks_total);
  const int chunks = min(p.slice_chunks, chunks_total - c_begin);  // may be 0 for the last ranks
  const int k0 = c_begin * kChunk;
  const int ks = chunks * kChunk;
  const int ld = StageStride(p.slice_chunks * kChunk);
  bf16* xs = reinterpret_cast<bf16*>(smem_raw);
  float* red = reinterpret_cast<float*>(smem_raw + RedOffset(MT, p.slice_chunks * kChunk));  // [kRowsM][kRedStride]
  __shared__ float row_sq[kMaxM];
  __shared__ float row_scale[kMaxM];
  __shared__ __align__(16) bf16 norm_s[kMaxSliceK];  // the slice of norm_w (fused norm)

  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;  // mma group: row within an 8-row slab
  const int t = lane & 3;   // thread within the group: k-octet

  float acc[MT][4];
#pragma unroll
  for (int j = 0; j < MT; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[j][e] = 0.0f;

  // The warp's 16 rows: rows g (lo) and g + 8 (hi) of its m16 tile. Rows past the end of w (plain
  // mode's last tile; N % 16 == 0, so a warp is all in or all out) load nothing.
  const int row_lo = WeightRow(p, tile, 16 * warp + g);
  const int row_hi = WeightRow(p, tile, 16 * warp + g + 8);
  const bool active = row_lo >= 0;
  const bf16* w_lo = p.w + static_cast<int64_t>(active ? row_lo : 0) * p.k + k0 + 8 * t;
  const bf16* w_hi = p.w + static_cast<int64_t>(active ? row_hi : 0) * p.k + k0 + 8 * t;
  uint4 ring[kRing][2];
  if (active) {
#pragma unroll
    for (int u = 0; u < kRing; ++u) {
      if (u < chunks) {
        ring[u][0] = LoadStreaming(w_lo + u * kChunk);
        ring[u][1] = LoadStreaming(w_hi + u * kChunk);
      }
    }
  }
  // With programmatic dependent launch this blocks until the previous grid has completed and its
  // writes (x, y) are visible; without the launch attribute it returns at once.
  asm volatile("griddepcontrol.wait;" ::: "memory");

  // Stage x[:, k0 : k0 + ks] (rows >= M as zeros) and the norm weights of the slice by cp.async,
  // every load in flight at once (a loop of plain loads waited one L2 round trip per iteration:
  // 28 of them per thread for a 512-deep slice). With the fused norm the staged rows are then
  // scaled in place to x·(1 + norm_w), and each row's sum of squares of x over the slice is kept
  // (a warp per row, its lanes in a fixed order: deterministic).
  const int vec_per_row = ks / 8;
  for (int e = threadIdx.x; e < kRowsM * vec_per_row; e += kThreads) {
    const int r = e / vec_per_row;
    const int c = (e % vec_per_row) * 8;
    const bool in = r < p.m;
    CpAsync16(xs + r * ld + c, p.x + static_cast<int64_t>(in ? r : 0) * p.k + k0 + c, in);
  }
  if (p.norm_w != nullptr) {
    for (int v = threadIdx.x; v < vec_per_row; v += kThreads) CpAsync16(norm_s + v * 8, p.norm_w + k0 + v * 8, true);
  }
  CpAsyncWaitAll();
  __syncthreads();
  if (p.norm_w != nullptr) {
    for (int r = warp; r < kRowsM; r += kWarps) {
      float sq = 0.0f;
      for (int v = lane; v < vec_per_row; v += 32) {
        uint4* cell = reinterpret_cast<uint4*>(xs + r * ld + v * 8);
        uint4 raw = *cell;
        const uint4 wraw = *reinterpret_cast<const uint4*>(norm_s + v * 8);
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
        *cell = scaled;
      }
      sq = WarpSum(sq);
      if (lane == 0) row_sq[r] = sq;
    }
    __syncthreads();
  }

  if (active) {
    for (int c0 = 0; c0 < chunks; c0 += kRing) {
#pragma unroll
      for (int u = 0; u < kRing; ++u) {
        const int c = c0 + u;
        if (c < chunks) {
          const bf16* xrow = xs + g * ld + c * kChunk + 8 * t;
          const uint4& lo = ring[u][0];  // row g
          const uint4& hi = ring[u][1];  // row g + 8
#pragma unroll
          for (int j = 0; j < MT; ++j) {
            const uint4 b = *reinterpret_cast<const uint4*>(xrow + j * 8 * ld);
            Mma(acc[j], lo.x, hi.x, lo.y, hi.y, b.x, b.y);
            Mma(acc[j], lo.z, hi.z, lo.w, hi.w, b.z, b.w);
          }
          if (c + kRing < chunks) {
            ring[u][0] = LoadStreaming(w_lo + (c + kRing) * kChunk);
            ring[u][1] = LoadStreaming(w_hi + (c + kRing) * kChunk);
          }
        }
      }
    }
  }

  // The weights are consumed: a programmatic dependent (the next projection) may start fetching
  // its own while this grid reduces and writes (it still waits for this grid's completion before
  // it reads anything this grid writes).
  asm volatile("griddepcontrol.launch_dependents;");

  // The partial tile to shared memory: accumulator (j, e) is weight row 16·warp + g + 8 (e >= 2)
  // of the tile and x row 8 j + 2 t + (e & 1).
#pragma unroll
  for (int j = 0; j < MT; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      red[(8 * j + 2 * t + (e & 1)) * kRedStride + 16 * warp + g + 8 * (e >> 1)] = acc[j][e];
    }
  cluster.sync();  // every CTA's partial tile (and row sums) is complete and visible to the cluster

  // Row scales: 1, or with the fused norm rsqrt(mean + eps) of the cluster's sums of squares in
  // rank order (multiplied in unconditionally below: no branch between an element's loads).
  if (threadIdx.x < kMaxM) {
    float scale = 1.0f;
    if (p.norm_w != nullptr) {
      float total = 0.0f;
      if (threadIdx.x < p.m) {
        for (int q = 0; q < cluster_size; ++q) total += *cluster.map_shared_rank(&row_sq[threadIdx.x], q);
      }
      scale = threadIdx.x < p.m ? rsqrtf(total / static_cast<float>(p.k) + p.eps) : 0.0f;
    }
    row_scale[threadIdx.x] = scale;
  }
  __syncthreads();
  const float* peers[kMaxCluster];
#pragma unroll
  for (int q = 0; q < kMaxCluster; ++q) peers[q] = cluster.map_shared_rank(red, min(q, cluster_size - 1));
  // The sum over the cluster of the partial tile at [m][r], in rank order (all loads issued first).
  auto reduce = [&](int m, int r) {
    float v[kMaxCluster];
#pragma unroll
    for (int q = 0; q < kMaxCluster; ++q) v[q] = peers[q][m * kRedStride + r];
    float s = 0.0f;
#pragma unroll
    for (int q = 0; q < kMaxCluster; ++q) s += q < cluster_size ? v[q] : 0.0f;
    return s * row_scale[m];
  };

  // This CTA's share of the outputs: `owned` consecutive rows (plain) or row pairs (paired modes)
  // of the tile from `first`, all M; consecutive threads take consecutive rows (coalesced stores).
  // Elements go in groups of kGroup per thread, every load of a group (the cluster's partials,
  // bias, the old y, positions) issued before any is used: indices are clamped into range and
  // the out-of-range elements are simply not stored.
  const bool paired = p.mode != Mode::kPlain;
  const int units = paired ? kHalfRows : kTileRows;
  const int owned = units / cluster_size;
  const int first = split * owned;
  const int total = owned * p.m;
  constexpr int kGroup = 4;
  for (int base = threadIdx.x; base < total; base += kThreads * kGroup) {
    int r[kGroup], m[kGroup], n[kGroup];
    bool store[kGroup];
#pragma unroll
    for (int u = 0; u < kGroup; ++u) {
      const int e = base + u * kThreads;
      const int ec = min(e, total - 1);
      r[u] = first + ec % owned;
      m[u] = ec / owned;
      n[u] = WeightRow(p, tile, r[u]);  // plain: -1 past N; paired: the first row of the pair
      store[u] = e < total && n[u] >= 0;
      n[u] = max(n[u], 0);
    }
    float a[kGroup], b[kGroup];
#pragma unroll
    for (int u = 0; u < kGroup; ++u) {
      a[u] = reduce(m[u], r[u]);
      b[u] = reduce(m[u], paired ? r[u] + kHalfRows : r[u]);  // the partner row (plain: unused)
    }
    if (p.mode == Mode::kPlain) {
      TY* y = static_cast<TY*>(p.y);
      float bias[kGroup], old[kGroup];
#pragma unroll
      for (int u = 0; u < kGroup; ++u) {
        bias[u] = p.bias != nullptr ? ToFloat(static_cast<const TY*>(p.bias)[n[u]]) : 0.0f;
        old[u] = p.accumulate ? ToFloat(y[static_cast<int64_t>(m[u]) * p.n + n[u]]) : 0.0f;
      }
#pragma unroll
      for (int u = 0; u < kGroup; ++u) {
        const float v = a[u] + bias[u];
        if (store[u]) {
          y[static_cast<int64_t>(m[u]) * p.n + n[u]] = FromFloat<TY>(p.accumulate ? old[u] + v : Activate(v, p.act));
        }
      }
    } else if (p.mode == Mode::kGated) {
      const int half = p.n / 2;
      float bias_gate[kGroup], bias_up[kGroup];
#pragma unroll
      for (int u = 0; u < kGroup; ++u) {
        bias_gate[u] = p.bias != nullptr ? ToFloat(static_cast<const TY*>(p.bias)[n[u]]) : 0.0f;
        bias_up[u] = p.bias != nullptr ? ToFloat(static_cast<const TY*>(p.bias)[half + n[u]]) : 0.0f;
      }
#pragma unroll
      for (int u = 0; u < kGroup; ++u) {
        if (store[u]) {
          static_cast<TY*>(p.y)[static_cast<int64_t>(m[u]) * half + n[u]] =
              FromFloat<TY>(GeluTanh(a[u] + bias_gate[u]) * (b[u] + bias_up[u]));
        }
      }
    } else {
      int pos[kGroup];
#pragma unroll
      for (int u = 0; u < kGroup; ++u) pos[u] = p.positions[m[u]];
#pragma unroll
      for (int u = 0; u < kGroup; ++u) {
        if (store[u]) StoreRope<TY>(p, n[u], m[u], pos[u], a[u], b[u]);
      }
    }
  }
  cluster.sync();  // no CTA leaves while a peer may still read its shared memory
}

template <int MT, typename TY>
cudaError_t LaunchMt(const SmallMParams& p, const SmallMGemmPlan& plan, bool dependent_launch, cudaStream_t stream) {
  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(static_cast<unsigned>(plan.splits), static_cast<unsigned>(plan.tiles));
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = plan.smem_bytes;
  config.stream = stream;
  cudaLaunchAttribute attributes[2] = {};
  attributes[0].id = cudaLaunchAttributeClusterDimension;
  attributes[0].val.clusterDim.x = static_cast<unsigned>(plan.splits);
  attributes[0].val.clusterDim.y = 1;
  attributes[0].val.clusterDim.z = 1;
  attributes[1].id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attributes[1].val.programmaticStreamSerializationAllowed = 1;
  config.attrs = attributes;
  config.numAttrs = dependent_launch ? 2 : 1;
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
                              static_cast<int>(SmemBytes(8, kMaxSliceK)));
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

// The fields every mode shares.
SmallMParams BaseParams(const bf16* x, const bf16* norm_w, float eps, const bf16* w, int64_t m, int64_t n, int64_t k,
                        const SmallMGemmPlan& plan) {
  SmallMParams p = {};
  p.x = x;
  p.w = w;
  p.norm_w = norm_w;
  p.eps = eps;
  p.m = static_cast<int>(m);
  p.n = static_cast<int>(n);
  p.k = static_cast<int>(k);
  p.slice_chunks = plan.split_k / kChunk;
  p.mode = Mode::kPlain;
  p.act = Act::kNone;
  return p;
}

}  // namespace

bool SmallMGemmSupports(int64_t m, int64_t n, int64_t k, bool gated) {
  static_assert(kSmallMGemmMaxM == kMaxM, "the shared row statistics hold kMaxM rows");
  if (m < 1 || m > kSmallMGemmMaxM || k < kChunk || k % kChunk != 0 || k > kMaxCluster * kMaxSliceK) return false;
  if (n < 16 || n % 16 != 0 || n > INT32_MAX / 2 || m * n > INT32_MAX) return false;
  return !gated || n % (2 * kHalfRows) == 0;  // whole tiles of 32 gate + 32 up rows
}

SmallMGemmPlan PlanSmallMGemm(int64_t m, int64_t n, int64_t k, bool gated, int num_sms, int max_splits) {
  SmallMGemmPlan plan;
  const int64_t out_rows = gated ? n / 2 : n;
  const int64_t rows_per_tile = gated ? kHalfRows : kTileRows;
  plan.tiles = static_cast<int>((out_rows + rows_per_tile - 1) / rows_per_tile);
  const int64_t chunks = k / kChunk;
  // Cluster size: the smallest power of two (at most 8, at most max_splits, no more than the
  // chunks) that gives the grid about one CTA per SM, and at least what keeps a slice within
  // kMaxSliceK.
  const int cap = std::max(1, std::min(kMaxCluster, max_splits));
  int64_t splits = 1;
  while (splits < cap && plan.tiles * splits < std::max(num_sms, 1) && splits * 2 <= chunks) splits *= 2;
  while (splits < kMaxCluster && (chunks + splits - 1) / splits * kChunk > kMaxSliceK) splits *= 2;
  const int64_t chunks_per_split = (chunks + splits - 1) / splits;
  plan.splits = static_cast<int>(splits);
  plan.split_k = static_cast<int>(chunks_per_split * kChunk);
  plan.smem_bytes = SmemBytes(static_cast<int>((m + 7) / 8), plan.split_k);
  plan.ok = plan.split_k <= kMaxSliceK && plan.tiles <= 65535;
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
                       bool dependent_launch, cudaStream_t stream) {
  if (!plan.ok || !SmallMGemmSupports(m, n, k, gated) || (gated && (accumulate || act != Act::kNone))) {
    return cudaErrorInvalidValue;
  }
  SmallMParams p = BaseParams(x, norm_w, eps, w, m, n, k, plan);
  p.bias = bias;
  p.y = y;
  p.accumulate = accumulate;
  p.mode = gated ? Mode::kGated : Mode::kPlain;
  p.act = act;
  return Dispatch<TY>(p, plan, dependent_launch, stream);
}

template <typename TY>
cudaError_t SmallMQkvRope(const bf16* x, const bf16* norm_w, float eps, const bf16* w, int64_t m, int64_t k,
                          const int32_t* positions, int num_heads, int num_kv_heads, int head_dim,
                          float max_wavelength, TY* q, TY* k_out, TY* v_out, const SmallMGemmPlan& plan,
                          bool dependent_launch, cudaStream_t stream) {
  const int64_t n = int64_t{num_heads + 2 * num_kv_heads} * head_dim;
  if (!plan.ok || !SmallMQkvRopeSupports(m, k, num_heads, num_kv_heads, head_dim) || positions == nullptr) {
    return cudaErrorInvalidValue;
  }
  SmallMParams p = BaseParams(x, norm_w, eps, w, m, n, k, plan);
  p.mode = Mode::kRope;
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
  if (num_heads < 0 || num_kv_heads < 1 || head_dim <= 0 || head_dim % (2 * kHalfRows) != 0) return false;
  const int64_t n = int64_t{num_heads + 2 * num_kv_heads} * head_dim;
  return SmallMGemmSupports(m, n, k, /*gated=*/false);
}

template cudaError_t SmallMQkvRope<bf16>(const bf16*, const bf16*, float, const bf16*, int64_t, int64_t,
                                         const int32_t*, int, int, int, float, bf16*, bf16*, bf16*,
                                         const SmallMGemmPlan&, bool, cudaStream_t);

template cudaError_t SmallMGemm<float>(const bf16*, const bf16*, float, const bf16*, const float*, int64_t, int64_t,
                                       int64_t, bool, Act, bool, float*, const SmallMGemmPlan&, bool, cudaStream_t);
template cudaError_t SmallMGemm<bf16>(const bf16*, const bf16*, float, const bf16*, const bf16*, int64_t, int64_t,
                                      int64_t, bool, Act, bool, bf16*, const SmallMGemmPlan&, bool, cudaStream_t);

}  // namespace blurr::gpu
