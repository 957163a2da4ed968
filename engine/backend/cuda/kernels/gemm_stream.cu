// The weight-streaming GEMM: y [M, N] (+)= epilogue(x [M, K] · w [N, K]ᵀ + b) for M ≤ 64 in bf16
// (fp32 accumulation): the action expert's projections (M = 51 suffix rows) and the time MLP.
//
// Why: at M ≤ 64 a GEMM is a read of w (each weight is used M times, far below the ~260 FLOP/byte
// where an H100 turns compute-bound), so its time is w's bytes over the bandwidth it reaches. A
// graph of kernels that only read the expert's weights reaches 2.8-3.2 TB/s (blurr-launch-bench,
// session 17), cuBLASLt's picks 20-57% of that (ncu-act, session 16).
//
// Design (a CTA is 8 warps; the planner below picks the tiling per shape):
//   * The CTA's tile is R = 16·WR·RTW weight rows × a K-slice of K / S: WR row groups of RTW m16
//     row tiles each, WK = 8 / WR warps splitting the slice's 64-wide chunks, and S CTAs of a
//     thread-block cluster splitting K. Grid: (S, N / R).
//   * w goes global → shared with cp.async (16 bytes, L2 only) into a ring private to each thread:
//     the thread later reads back exactly the 16-byte words it copied, so a cp.async.wait_group is
//     its only synchronization (no barrier per chunk). The ring is 64 KiB per CTA (4 chunks of one
//     row tile or 2 of two); chunk c + ring is requested as chunk c is consumed.
//   * Fragments need no shuffles: mma.sync m16n8k16 takes w as the row-major A operand and x as the
//     column-major B operand (D[n][m]); thread (group g, lane-in-group t) holds the 8 contiguous k
//     = 8t..8t+7 of its rows and feeds words 0,1 to one k16 step and words 2,3 to the next. Both
//     operands use that same permutation of k within 32, so the dot products are exact.
//   * Programmatic dependent launch: the kernel lets its successor launch at once
//     (griddepcontrol.launch_dependents) and, before griddepcontrol.wait, asks L2 for all of its
//     tile's weights (cp.async.bulk.prefetch.L2, one row slice per thread), so HBM streams them
//     while the kernel ahead finishes. A prefetch is a hint and L2 is coherent, so this holds even
//     where the kernel ahead wrote w; nothing is read into the SM, nor written, before the wait,
//     unless the caller says no kernel ahead writes w (early_w: DecoderLayer's weights), when the
//     ring's first chunks are requested before the wait too.
//   * x's K-slice ([8·MT rows, K / S], rows ≥ M zero) is staged in shared memory after the wait,
//     with cp.async (every word in flight at once: a loop of plain loads and stores waits one L2
//     round trip per iteration); its row stride is an odd multiple of 64 bytes, so a quarter warp's
//     16-byte reads of two rows hit disjoint banks.
//   * The partial tiles: each warp leaves its fp32 partial in shared memory ([WK][m][row], over the
//     ring and x stage, done with by then) and the CTA sums its k-parts in order. After a cluster
//     barrier CTA r of the cluster owns rows r·R/S.. of the tile and sums them over the ranks in
//     order through distributed shared memory, four rows per float4, every rank's quad requested
//     before any is added (one DSMEM round trip per quad, not one per rank and row). Results are
//     bitwise repeatable; nothing goes through global memory but w, x, y and the bias.
//   * Epilogues: + bias, then an activation (gelu-tanh, silu), or + the old y (accumulate). The
//     gated MLP (w = [gate; up], N = 2F): a tile's first R/2 rows are gate rows f0.., its last R/2
//     the matching up rows F + f0.., and y [M, F] = gelu_tanh(gate) ⊙ up from the fp32 sums (no
//     [M, N] product in memory, no second kernel).
#include <cooperative_groups.h>

#include <algorithm>
#include <utility>
#include <vector>

#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

namespace cg = cooperative_groups;

constexpr int kWarps = 8;
constexpr int kThreads = kWarps * 32;
constexpr int kChunk = 64;              // k per ring slot
constexpr int kRingBytesPerThread = 256;  // 64 KiB per CTA
constexpr int kMaxCluster = 8;          // portable cluster size
constexpr size_t kSmemCap = size_t{227} << 10;

__host__ __device__ constexpr int StageStride(int ks) { return ks + 32; }  // elements; ks % 64 == 0
__host__ __device__ constexpr int RedStride(int rows) { return rows + 4; }  // floats; rows % 32 == 0 or small

struct Params {
  const bf16* x;
  const bf16* w;
  const void* bias;  // [N] in y's dtype, or null
  void* y;           // [M, N] ([M, N / 2] gated)
  int m, n, k;
  int wr;      // row groups (warps along rows); wk = 8 / wr
  int splits;  // CTAs of a cluster along K
  bool y_f32;
  bool accumulate;
  bool gated;
  bool prefetch;  // ask L2 for the tile's weights before the wait
  bool early_w;   // w is written by no kernel ahead: its first ring is requested before the wait
  Act act;
};

__device__ __forceinline__ uint4 LoadShared16(uint32_t addr) {
  uint4 v;
  asm volatile("ld.shared.v4.u32 {%0, %1, %2, %3}, [%4];" : "=r"(v.x), "=r"(v.y), "=r"(v.z), "=r"(v.w) : "r"(addr));
  return v;
}

__device__ __forceinline__ float LoadY(const Params& p, int64_t i) {
  return p.y_f32 ? static_cast<const float*>(p.y)[i] : __bfloat162float(static_cast<const bf16*>(p.y)[i]);
}
__device__ __forceinline__ void StoreY(const Params& p, int64_t i, float v) {
  if (p.y_f32) {
    static_cast<float*>(p.y)[i] = v;
  } else {
    static_cast<bf16*>(p.y)[i] = __float2bfloat16_rn(v);
  }
}
__device__ __forceinline__ float LoadBias(const Params& p, int n) {
  if (p.bias == nullptr) return 0.0f;
  return p.y_f32 ? static_cast<const float*>(p.bias)[n] : __bfloat162float(static_cast<const bf16*>(p.bias)[n]);
}

// The weight row of a tile's local row `i` (gated tiles: gate rows, then the matching up rows).
__device__ __forceinline__ int WeightRow(const Params& p, int rows, int i) {
  if (!p.gated) return blockIdx.y * rows + i;
  const int half = rows / 2;
  const int f0 = blockIdx.y * half;
  return i < half ? f0 + i : p.n / 2 + f0 + (i - half);
}

template <int MT, int RTW>
__global__ void __launch_bounds__(kThreads, 1) StreamGemmKernel(const __grid_constant__ Params p) {
  constexpr int kRing = kRingBytesPerThread / (RTW * 64);  // chunks in flight per thread
  constexpr int kWords = 4 * RTW;                          // 16-byte words of a chunk per thread
  static_assert(kRing >= 2, "the ring must double-buffer");
  extern __shared__ __align__(16) unsigned char smem[];

  AllowDependentLaunch();
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int g = lane >> 2, t = lane & 3;
  const int wr = p.wr, wk = kWarps / p.wr;
  const int rows = 16 * wr * RTW;
  const int my_wr = warp % wr, my_kp = warp / wr;
  const int ks = p.k / p.splits;  // the CTA's K-slice
  const int k0 = blockIdx.x * ks;
  const int chunks = ks / kChunk / wk;  // per warp

  // The ring: [warp][slot][word][lane] 16-byte words after the x stage.
  const int stride = StageStride(ks);
  const size_t stage_bytes = static_cast<size_t>(8 * MT) * stride * sizeof(bf16);
  const uint32_t ring = SmemAddr(smem + stage_bytes) + static_cast<uint32_t>((warp * kRing * kWords * 32 + lane) * 16);
  const bf16* wrow[RTW][2];
#pragma unroll
  for (int r = 0; r < RTW; ++r) {
    const int tile_row = (my_wr * RTW + r) * 16;
    wrow[r][0] = p.w + static_cast<int64_t>(WeightRow(p, rows, tile_row + g)) * p.k + k0 + 8 * t;
    wrow[r][1] = p.w + static_cast<int64_t>(WeightRow(p, rows, tile_row + g + 8)) * p.k + k0 + 8 * t;
  }
  auto issue = [&](int i) {  // chunk i of this warp into slot i % kRing (an empty group past the end)
    if (i < chunks) {
      const int kc = (my_kp + wk * i) * kChunk;
      const uint32_t slot = ring + static_cast<uint32_t>((i % kRing) * kWords * 32 * 16);
#pragma unroll
      for (int r = 0; r < RTW; ++r) {
#pragma unroll
        for (int h = 0; h < 2; ++h) {
#pragma unroll
          for (int s = 0; s < 2; ++s) {
            CpAsync16(slot + static_cast<uint32_t>(((r * 4 + h * 2 + s) * 32) * 16), wrow[r][s] + kc + h * 32);
          }
        }
      }
    }
    CpAsyncCommit();
  };
  // Before the wait only L2 is asked for the tile's weights (each of its rows' K-slice): a hint,
  // so it is right even where the kernel ahead wrote w; the copies below then find them in L2.
  if (p.prefetch && threadIdx.x < rows) {
    const int64_t row = WeightRow(p, rows, threadIdx.x);
    const char* slice = reinterpret_cast<const char*>(p.w + row * p.k + k0);
    const size_t bytes = static_cast<size_t>(ks) * sizeof(bf16);
    for (size_t off = 0; off < bytes; off += kL2PrefetchPiece) {
      const size_t piece = bytes - off < kL2PrefetchPiece ? bytes - off : kL2PrefetchPiece;
      PrefetchL2Bytes(slice + off, static_cast<unsigned>(piece));
    }
  }
  // With early_w the ring's first chunks are requested now, as its first kRing groups: the
  // caller guarantees no kernel ahead writes w (DecoderLayer's weights), so they may land before
  // the kernel ahead has finished.
  if (p.early_w) {
#pragma unroll
    for (int i = 0; i < kRing; ++i) issue(i);
  }
  asm volatile("griddepcontrol.wait;" ::: "memory");  // x, y and w are final from here

  // Stage x's K-slice (8·MT rows, zero past M, of ks columns) with cp.async, all 16-byte words in
  // flight together, as one group; without early_w the ring's first chunks follow as kRing more.
  bf16* xs = reinterpret_cast<bf16*>(smem);
  const int words_per_row = ks / 8;
  for (int idx = threadIdx.x; idx < 8 * MT * words_per_row; idx += kThreads) {
    const int row = idx / words_per_row, word = idx % words_per_row;
    const bool live = row < p.m;
    CpAsync16(xs + row * stride + 8 * word, p.x + static_cast<int64_t>(live ? row : 0) * p.k + k0 + 8 * word, live);
  }
  CpAsyncCommit();
  if (p.early_w) {
    CpAsyncWait<0>();  // the ring's groups are older than x's: all of them, x included
  } else {
#pragma unroll
    for (int i = 0; i < kRing; ++i) issue(i);
    CpAsyncWait<kRing>();  // this thread's x words have landed (the ring may still be in flight)
  }
  __syncthreads();  // ... and every thread's

  float acc[RTW][MT][4];
#pragma unroll
  for (int r = 0; r < RTW; ++r) {
#pragma unroll
    for (int j = 0; j < MT; ++j) acc[r][j][0] = acc[r][j][1] = acc[r][j][2] = acc[r][j][3] = 0.0f;
  }
  const uint32_t xs_thread = SmemAddr(xs) + static_cast<uint32_t>((g * stride + 8 * t) * 2);
  for (int i = 0; i < chunks; ++i) {
    CpAsyncWait<kRing - 1>();
    const uint32_t slot = ring + static_cast<uint32_t>((i % kRing) * kWords * 32 * 16);
    uint4 wv[kWords];
#pragma unroll
    for (int q = 0; q < kWords; ++q) wv[q] = LoadShared16(slot + static_cast<uint32_t>(q * 32 * 16));
    const int kc = (my_kp + wk * i) * kChunk;
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      uint4 xv[MT];
#pragma unroll
      for (int j = 0; j < MT; ++j) {
        xv[j] = LoadShared16(xs_thread + static_cast<uint32_t>((8 * j * stride + kc + h * 32) * 2));
      }
#pragma unroll
      for (int r = 0; r < RTW; ++r) {
        const uint4 a = wv[r * 4 + h * 2], b = wv[r * 4 + h * 2 + 1];  // rows g and g + 8
#pragma unroll
        for (int j = 0; j < MT; ++j) {
          Mma16816(acc[r][j], {a.x, b.x, a.y, b.y}, xv[j].x, xv[j].y);
          Mma16816(acc[r][j], {a.z, b.z, a.w, b.w}, xv[j].z, xv[j].w);
        }
      }
    }
    issue(i + kRing);  // after the mma that used the slot's words: their loads have completed
  }
  CpAsyncWait<0>();
  __syncthreads();  // every warp is done with the ring and the x stage: the partials go over them

  // Partials [kp][m][row] (fp32): d0,d1 = (row g, m 2t, 2t+1), d2,d3 = (row g + 8, same m).
  float* red = reinterpret_cast<float*>(smem);
  const int rs = RedStride(rows);
#pragma unroll
  for (int r = 0; r < RTW; ++r) {
    const int row = (my_wr * RTW + r) * 16 + g;
#pragma unroll
    for (int j = 0; j < MT; ++j) {
      float* base = red + (my_kp * 8 * MT + 8 * j + 2 * t) * rs + row;
      base[0] = acc[r][j][0];
      base[rs] = acc[r][j][1];
      base[8] = acc[r][j][2];
      base[rs + 8] = acc[r][j][3];
    }
  }
  __syncthreads();
  // The k-parts summed here in order, into part 0 (4 rows per thread, float4).
  if (wk > 1) {
    const int quads = 8 * MT * rows / 4;
    for (int idx = threadIdx.x; idx < quads; idx += kThreads) {
      const int m = idx / (rows / 4), i = 4 * (idx % (rows / 4));
      float4 v = *reinterpret_cast<const float4*>(red + m * rs + i);
      for (int kp = 1; kp < wk; ++kp) {
        const float4 u = *reinterpret_cast<const float4*>(red + (kp * 8 * MT + m) * rs + i);
        v.x += u.x;
        v.y += u.y;
        v.z += u.z;
        v.w += u.w;
      }
      *reinterpret_cast<float4*>(red + m * rs + i) = v;
    }
  }
  cg::cluster_group cluster = cg::this_cluster();
  if (p.splits > 1) {
    cluster.sync();
  } else {
    __syncthreads();
  }

  // This CTA's share of the tile: out_rows rows (gated: gate rows, each with its up row), 4 rows
  // per work item; the cluster's partials of a quad are all requested before any is added, then
  // summed in rank order.
  const int rank = p.splits > 1 ? static_cast<int>(cluster.block_rank()) : 0;
  const int out_rows = (p.gated ? rows / 2 : rows) / p.splits;
  const int row0 = rank * out_rows;
  const int ldy = p.gated ? p.n / 2 : p.n;
  const float* src[kMaxCluster];
#pragma unroll
  for (int q = 0; q < kMaxCluster; ++q) {
    src[q] = q < p.splits ? (p.splits > 1 ? cluster.map_shared_rank(red, q) : red) : red;
  }
  auto sum_quad = [&](int m, int i) {
    float4 part[kMaxCluster];
#pragma unroll
    for (int q = 0; q < kMaxCluster; ++q) {
      if (q < p.splits) part[q] = *reinterpret_cast<const float4*>(src[q] + m * rs + i);
    }
    float4 v = part[0];
#pragma unroll
    for (int q = 1; q < kMaxCluster; ++q) {
      if (q < p.splits) {
        v.x += part[q].x;
        v.y += part[q].y;
        v.z += part[q].z;
        v.w += part[q].w;
      }
    }
    return v;
  };
  const int quads = out_rows / 4;
  for (int idx = threadIdx.x; idx < p.m * quads; idx += kThreads) {
    const int m = idx / quads, i = row0 + 4 * (idx % quads);
    const int n = WeightRow(p, rows, i);  // the quad's 4 rows are 4 consecutive weight rows
    const float4 a = sum_quad(m, i);
    const float av[4] = {a.x, a.y, a.z, a.w};
    if (p.gated) {
      const float4 b = sum_quad(m, i + rows / 2);
      const float bv[4] = {b.x, b.y, b.z, b.w};
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const float gate = av[e] + LoadBias(p, n + e);
        const float up = bv[e] + LoadBias(p, n + e + p.n / 2);
        StoreY(p, static_cast<int64_t>(m) * ldy + n + e, GeluTanh(gate) * up);
      }
    } else {
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const int64_t at = static_cast<int64_t>(m) * ldy + n + e;
        const float v = ApplyAct(av[e] + LoadBias(p, n + e), p.act);
        StoreY(p, at, p.accumulate ? LoadY(p, at) + v : v);
      }
    }
  }
  if (p.splits > 1) cluster.sync();  // no CTA leaves while another still reads its partials
}

using KernelFn = void (*)(Params);

// The kernel for MT n8 tiles of M and RTW row tiles a warp (InitStreamGemm raised its shared
// memory limit on each device a backend was created for).
template <int RTW>
KernelFn Pick(int mt) {
  switch (mt) {
    case 1: return StreamGemmKernel<1, RTW>;
    case 2: return StreamGemmKernel<2, RTW>;
    case 3: return StreamGemmKernel<3, RTW>;
    case 4: return StreamGemmKernel<4, RTW>;
    case 5: return StreamGemmKernel<5, RTW>;
    case 6: return StreamGemmKernel<6, RTW>;
    case 7: return StreamGemmKernel<7, RTW>;
    default: return StreamGemmKernel<8, RTW>;
  }
}

KernelFn PickFor(const StreamGemmPlan& plan, int64_t m) {
  const int mt = static_cast<int>((m + 7) / 8);
  return plan.rows_per_warp_tiles == 2 ? Pick<2>(mt) : Pick<1>(mt);
}

size_t SmemBytes(int mt, int rows, int wk, int ks) {
  const size_t stage = static_cast<size_t>(8 * mt) * StageStride(ks) * sizeof(bf16);
  const size_t ring = static_cast<size_t>(kThreads) * kRingBytesPerThread;
  const size_t red = static_cast<size_t>(wk) * 8 * mt * RedStride(rows) * sizeof(float);
  return std::max(stage + ring, red);
}

// Every tiling of a shape, cheapest first (by the cost model below; ties in enumeration order).
std::vector<StreamGemmPlan> Candidates(int64_t m, int64_t n, int64_t k, bool gated, int sms, int max_splits) {
  std::vector<std::pair<double, StreamGemmPlan>> found;
  if (m < 1 || m > kStreamGemmMaxM || n < 16 || k < kChunk || n % 16 != 0 || k % kChunk != 0 || sms < 1) return {};
  if (n > (int64_t{1} << 30) || k > (int64_t{1} << 24)) return {};
  const int mt = static_cast<int>((m + 7) / 8);
  for (int rtw : {2, 1}) {
    for (int wr : {8, 4, 2, 1}) {
      const int wk = kWarps / wr;
      const int rows = 16 * wr * rtw;
      if (n % rows != 0 || (gated && (rows / 2) % 16 != 0)) continue;
      for (int splits = 1; splits <= std::min(kMaxCluster, max_splits); splits *= 2) {
        if (k % splits != 0) continue;
        const int64_t ks = k / splits;
        if (ks % (kChunk * wk) != 0) continue;
        const int out_rows = gated ? rows / 2 : rows;
        if (out_rows % (4 * splits) != 0) continue;  // whole quads per rank
        const size_t smem = SmemBytes(mt, rows, wk, static_cast<int>(ks));
        if (smem > kSmemCap) continue;
        const int64_t ctas = n / rows * splits;
        if (ctas > 65535LL * splits) continue;
        // Time ~ the most bytes one SM moves: its CTAs' weights, the x slice it stages (from L2) and,
        // across a cluster, the partials it reads back; a warp with fewer than 2 chunks cannot
        // overlap its loads with its math, and a CTA needs a few chunks per warp to fill its ring.
        const double w_bytes = static_cast<double>(rows) * ks * 2;
        const double x_bytes = 8.0 * mt * ks * 2;
        const double red_bytes = splits > 1 ? 4.0 * wk * 8 * mt * rows : 0.0;
        const double per_sm = static_cast<double>((ctas + sms - 1) / sms);
        const int chunks = static_cast<int>(ks / kChunk / wk);
        const double cost = per_sm * (w_bytes + 0.5 * x_bytes + 0.25 * red_bytes) + (chunks < 2 ? 0.5 * w_bytes : 0.0);
        StreamGemmPlan plan;
        plan.ok = true;
        plan.rows_per_warp_tiles = rtw;
        plan.row_groups = wr;
        plan.splits = splits;
        plan.ctas = static_cast<int>(ctas);
        plan.smem_bytes = smem;
        found.emplace_back(cost, plan);
      }
    }
  }
  std::stable_sort(found.begin(), found.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  std::vector<StreamGemmPlan> plans;
  plans.reserve(found.size());
  for (const auto& f : found) plans.push_back(f.second);
  return plans;
}
}  // namespace

StreamGemmPlan PlanStreamGemm(int64_t m, int64_t n, int64_t k, StreamGemmRows rows, int sms, int max_splits) {
  const std::vector<StreamGemmPlan> plans = Candidates(m, n, k, rows == StreamGemmRows::kGated, sms, max_splits);
  return plans.empty() ? StreamGemmPlan{} : plans.front();
}

namespace {
// The launch configuration of a plan (grid, block, shared memory, the cluster attribute).
struct LaunchShape {
  cudaLaunchConfig_t config = {};
  cudaLaunchAttribute attrs[2] = {};
};
void Configure(const StreamGemmPlan& plan, int64_t n, bool dependent, cudaStream_t stream, LaunchShape& shape) {
  const int rows = 16 * plan.row_groups * plan.rows_per_warp_tiles;
  shape.config.gridDim = dim3(static_cast<unsigned>(plan.splits), static_cast<unsigned>(n / rows));
  shape.config.blockDim = dim3(kThreads);
  shape.config.dynamicSmemBytes = plan.smem_bytes;
  shape.config.stream = stream;
  shape.attrs[0].id = cudaLaunchAttributeProgrammaticStreamSerialization;
  shape.attrs[0].val.programmaticStreamSerializationAllowed = 1;
  shape.attrs[1].id = cudaLaunchAttributeClusterDimension;
  shape.attrs[1].val.clusterDim.x = static_cast<unsigned>(plan.splits);
  shape.attrs[1].val.clusterDim.y = 1;
  shape.attrs[1].val.clusterDim.z = 1;
  // Without the dependent launch the attributes start at the cluster one (a plain stream order).
  shape.config.attrs = dependent ? shape.attrs : &shape.attrs[1];
  shape.config.numAttrs = (dependent ? 1 : 0) + (plan.splits > 1 ? 1 : 0);
}
}  // namespace

int StreamGemmResidentCtas(const StreamGemmPlan& plan, int64_t m, int64_t n) {
  if (!plan.ok || m < 1 || m > kStreamGemmMaxM) return -1;
  const KernelFn fn = PickFor(plan, m);
  LaunchShape shape;
  Configure(plan, n, /*dependent=*/false, nullptr, shape);
  shape.config.attrs = &shape.attrs[1];  // the cluster attribute, also for one CTA per cluster
  shape.config.numAttrs = 1;
  int clusters = 0;
  if (cudaOccupancyMaxActiveClusters(&clusters, fn, &shape.config) != cudaSuccess) {
    (void)cudaGetLastError();
    return -1;
  }
  return clusters * plan.splits;
}

cudaError_t InitStreamGemm() {
  for (int mt = 1; mt <= 8; ++mt) {
    for (const KernelFn fn : {Pick<1>(mt), Pick<2>(mt)}) {
      const cudaError_t e =
          cudaFuncSetAttribute(fn, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(kSmemCap));
      if (e != cudaSuccess) return e;
    }
  }
  return cudaSuccess;
}

StreamGemmPlan PlanStreamGemmOneWave(int64_t m, int64_t n, int64_t k, StreamGemmRows rows, int sms,
                                     int max_splits) {
  for (const StreamGemmPlan& plan : Candidates(m, n, k, rows == StreamGemmRows::kGated, sms, max_splits)) {
    if (StreamGemmResidentCtas(plan, m, n) >= plan.ctas) return plan;
  }
  return {};
}

cudaError_t StreamGemm(const StreamGemmArgs& a, const StreamGemmPlan& plan, cudaStream_t stream) {
  if (a.m == 0 || a.n == 0) return cudaSuccess;
  if (!plan.ok || a.x == nullptr || a.w == nullptr || a.y == nullptr || !Aligned16(a.x) || !Aligned16(a.w) ||
      a.m > kStreamGemmMaxM || (a.gated && (a.accumulate || a.act != Act::kNone)) ||
      (a.accumulate && a.act != Act::kNone)) {
    return cudaErrorInvalidValue;
  }
  const KernelFn fn = PickFor(plan, a.m);
  Params p;
  p.x = a.x;
  p.w = a.w;
  p.bias = a.bias;
  p.y = a.y;
  p.m = static_cast<int>(a.m);
  p.n = static_cast<int>(a.n);
  p.k = static_cast<int>(a.k);
  p.wr = plan.row_groups;
  p.splits = plan.splits;
  p.y_f32 = a.y_f32;
  p.accumulate = a.accumulate;
  p.gated = a.gated;
  p.act = a.act;
  p.prefetch = a.prefetch;
  p.early_w = a.early_w;
  LaunchShape shape;
  Configure(plan, a.n, a.dependent, stream, shape);
  return cudaLaunchKernelEx(&shape.config, fn, p);
}

}  // namespace blurr::gpu
