// The small-M GEMM: y [M, N] = x [M, K] · w [N, K]ᵀ for M ≤ 64 in bf16 (fp32 accumulation), the
// shape of every action-expert projection (M = 51 suffix rows) and of the time MLP.
//
// Why our own kernel: at M ≤ 64 the GEMM is a stream over w (each weight is used M times, far
// below the ~260 FLOP/byte where an H100 turns compute-bound), so its speed is the fraction of
// HBM bandwidth it reaches; cuBLASLt's heuristic picks tiles built for large M that leave most
// SMs idle or wait on one K loop. Here every SM streams a disjoint part of w at full width.
//
// Design:
//   * A tile is 64 output features (weight rows) × all of M. A CTA = 8 warps: 4 m16 slabs of
//     mma.sync m16n8k16 (w as the row-major A operand, x as the column-major B operand: D[n][m]),
//     all of M (up to eight n8 tiles) per warp, each slab's K-slice halved between two warps, so
//     every weight is loaded exactly once. The halves add in shared memory in a fixed order.
//     (The 4-warp version left one warp per scheduler at one CTA per SM: ncu on an H100 showed
//     8-12% achieved occupancy and 7-10 cycles per issued instruction, every dependent
//     instruction paying its full latency; its projections ran at 5-15% of HBM bandwidth.)
//   * K is split over the CTAs of a thread-block cluster (1, 2, 4 or 8 CTAs, the smallest that
//     gives the grid one CTA per SM): grid = (cluster size, tiles). Each CTA stages its K-slice of
//     x in shared memory (zero rows above M), streams its slice of the tile's weights, and leaves
//     its fp32 partial tile in its own shared memory (over the x stage, which is done with by
//     then). After a cluster barrier, CTA s of the
//     cluster owns 1/size of the tile's outputs: it sums them over the cluster's partials through
//     distributed shared memory in rank order (predicated loads, only the cluster's ranks; so
//     results are bitwise repeatable), applies the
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
//   * The TMA weight path (SmallMGemmPlan::tma, the default where the problem allows it): instead of
//     the per-thread register ring, thread-block-wide tensor copies (cp.async.bulk.tensor, the TMA
//     unit) bring the CTA's weights into a shared-memory ring of up to kTmaRingMax slots of 64 rows
//     x 128 k (16 KiB, 128-byte swizzled boxes of 32 rows x 64 k), completing on one mbarrier per
//     slot; warps read their fragments with ldmatrix and release a slot on a second mbarrier, and
//     warp 0 refills it. Why: the register ring keeps only 2 KiB per warp in flight and the weights
//     wait behind the x stage and the norm pass; here up to 96 KiB per CTA (all of an o or q|k|v
//     slice) are requested at the kernel's first instruction, independent of registers and
//     occupancy, so HBM streams the weights while x is staged and normalized. Its x stage is padded
//     by 16 bytes a row (ldmatrix's eight row addresses hit eight bank groups). Requires K and the
//     K-slice multiples of 64 and N of 32 (boxes never straddle the end of w).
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
#include <cuda.h>
#include <cudaTypedefs.h>

#include <algorithm>

#include "engine/backend/cuda/kernels/common.cuh"
#include "engine/backend/cuda/kernels/small_m_tma_layout.h"

namespace blurr::gpu {
namespace {

namespace cg = cooperative_groups;

constexpr int kRowWarps = 4;                  // m16 slabs of a tile: 64 weight rows
constexpr int kKParts = 2;                    // parts of the CTA's K-slice, a warp each per slab
constexpr int kAllWarps = kRowWarps * kKParts;
constexpr int kThreads = kAllWarps * 32;
constexpr int kTileRows = 16 * kRowWarps;  // 64 weight rows per tile
static_assert(kAllWarps == 8, "the x stage and the norm pass give each warp MT of the 8·MT staged rows");
constexpr int kHalfRows = kTileRows / 2;  // paired modes: 32 rows and their 32 partners
constexpr int kChunk = 32;              // k per ring slot
constexpr int kRing = 4;                // chunks of w in flight per warp (8 warps: 32 KiB per CTA)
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

// The x stage, reused after the main loop for the CTA's partial tile [m][row] (fp32).
__host__ __device__ constexpr size_t SmemBytes(int m_tiles, int ks) {
  const size_t red = static_cast<size_t>(m_tiles) * 8 * kRedStride * sizeof(float);
  return StageBytes(m_tiles, ks) > red ? StageBytes(m_tiles, ks) : red;
}

// ---- the TMA weight path -------------------------------------------------------------------
// (the slot layout and the lane addresses: small_m_tma_layout.h)
using small_m_tma::kBoxBytes;
using small_m_tma::kBoxK;
using small_m_tma::kBoxRows;
using small_m_tma::kSlotBytes;
using small_m_tma::kSlotK;
constexpr int kSlotChunks = kSlotK / kChunk;  // 4
static_assert(kBoxRows == kHalfRows && small_m_tma::kTileRows == kTileRows, "a box is half a tile");
constexpr int kTmaRingMax = kSmallMTmaMaxRing;     // slots per CTA at most (96 KiB in flight)
constexpr size_t kTmaSmemCap = size_t{220} << 10;  // dynamic shared memory a TMA plan may take
// ... and where the grid has more CTAs than there are SMs, what lets two CTAs share an SM (228 KiB,
// 1 KiB reserved per CTA, ~3 KiB of static arrays each), so that every CTA is resident at once.
constexpr size_t kTmaSmemCapTwoPerSm = size_t{108} << 10;
constexpr int kSwizzleAlign = 1024;                // a 128-byte-swizzled box starts 1 KiB aligned

// x stage row stride of the TMA path: ks + 8 elements (ks % 64 == 0), so a row is an odd multiple
// of 16 bytes past a multiple of 128 and ldmatrix's eight rows fall in eight bank groups.
__host__ __device__ constexpr int TmaStageStride(int ks) { return ks + 8; }

__host__ __device__ constexpr size_t TmaStageBytes(int m_tiles, int ks) {
  const size_t stage = static_cast<size_t>(m_tiles) * 8 * TmaStageStride(ks) * sizeof(bf16);
  const size_t red = static_cast<size_t>(m_tiles) * 8 * kRedStride * sizeof(float);
  return stage > red ? stage : red;
}

// The whole dynamic shared memory of a TMA plan: the x stage (the partial tile after the loop),
// room to align the ring to 1 KiB, and `ring` slots.
__host__ __device__ constexpr size_t TmaSmemBytes(int m_tiles, int ks, int ring) {
  return TmaStageBytes(m_tiles, ks) + kSwizzleAlign + static_cast<size_t>(ring) * kSlotBytes;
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
  const int32_t* positions;  // [M], or null with rope_table
  const double2* rope_table;  // [M][HD/2] (cos, sin) from RopeTable, or null
  double max_wavelength;
  void* q_out;
  void* k_out;
  void* v_out;
  int m, n, k;
  int slice_chunks;  // chunks of kChunk per CTA's K-slice
  bool accumulate;
  Mode mode;
  Act act;
  L2Prefetch after;  // asked of L2 once this CTA's own weights are requested
  int ring;          // TMA path: ring slots (SmallMGemmPlan::ring)
  CUtensorMap w_map;  // TMA path: w as a 2-D tensor [N][K] in boxes of 32 rows x 64 k, 128-byte swizzle
};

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

// RoPE of one (first-half row n, partner) pair at x row m: rotated for q and k, copied for v. With
// a RopeTable the (cos, sin) are read from it (computed in double as the reference does). Else the
// angle pos / max_wavelength^(2i/HD) is formed in double (as the reference), reduced to [−π, π] in
// double, and its cos / sin taken by the hardware's fast sine and cosine: within ~4e-7 (absolute)
// of the reference's double cos / sin on [−π, π], far below the bf16 result's rounding.
template <typename TY>
__device__ __forceinline__ void StoreRope(const SmallMParams& p, int n, int m, int pos, double timescale, float a,
                                          float b) {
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
  if (n < rotated && p.rope_table != nullptr) {
    const double2 cs = p.rope_table[static_cast<int64_t>(m) * p.rope_half + col % (2 * p.rope_half)];
    const float c = static_cast<float>(cs.x);
    const float sn = static_cast<float>(cs.y);
    const float ra = a * c - b * sn;
    const float rb = b * c + a * sn;
    a = ra;
    b = rb;
  } else if (n < rotated) {
    const double angle = __ddiv_rn(static_cast<double>(pos), timescale);
    const double reduced = angle - 6.283185307179586 * rint(angle * 0.15915494309189535);
    float sn, cs;
    __sincosf(static_cast<float>(reduced), &sn, &cs);  // |reduced| <= pi: no slow-path range reduction
    const float ra = a * cs - b * sn;
    const float rb = b * cs + a * sn;
    a = ra;
    b = rb;
  }
  TY* row = dst + static_cast<int64_t>(m) * stride;
  row[col] = FromFloat<TY>(a);
  row[col + p.rope_half] = FromFloat<TY>(b);
}

// A 4-byte load from distributed shared memory (a shared::cluster address from mapa) when `pred`
// holds, else 0. Predicated in PTX so that a group of these stays straight-line code: all of a
// group's loads are in flight before the first is used.
__device__ __forceinline__ float LoadClusterOr0(uint32_t addr, bool pred) {
  float v;
  asm volatile(
      "{\n\t.reg .pred q;\n\tsetp.ne.b32 q, %2, 0;\n\tmov.b32 %0, 0;\n\t@q ld.shared::cluster.f32 %0, [%1];\n\t}"
      : "=f"(v)
      : "r"(addr), "r"(static_cast<int>(pred)));
  return v;
}

__device__ __forceinline__ uint32_t MapToRank(const void* local, int rank) {
  uint32_t out;
  asm volatile("mapa.shared::cluster.u32 %0, %1, %2;"
               : "=r"(out)
               : "r"(static_cast<uint32_t>(__cvta_generic_to_shared(local))), "r"(rank));
  return out;
}

// One box of the tensor map at (k, row) into shared memory at dst, completing on bar.
__device__ __forceinline__ void TmaLoadBox(uint32_t dst, const CUtensorMap* map, int k, int row, uint32_t bar) {
  asm volatile(
      "cp.async.bulk.tensor.2d.shared::cluster.global.tile.mbarrier::complete_tx::bytes [%0], [%1, {%2, %3}], [%4];" ::
          "r"(dst),
      "l"(reinterpret_cast<uint64_t>(map)), "r"(k), "r"(row), "r"(bar)
      : "memory");
}
__device__ __forceinline__ void Ldsm4(uint32_t addr, uint32_t& r0, uint32_t& r1, uint32_t& r2, uint32_t& r3) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];"
               : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
               : "r"(addr)
               : "memory");
}

template <int MT, typename TY, bool kTma>
__global__ void __launch_bounds__(kThreads, 2) SmallMGemmKernel(const __grid_constant__ SmallMParams p) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  cg::cluster_group cluster = cg::this_cluster();
  const int split = static_cast<int>(cluster.block_rank());
  const int cluster_size = static_cast<int>(cluster.num_blocks());
  const int tile = blockIdx.y;
  const int chunks_total = p.k / kChunk;
  const int c_begin = min(split * p.slice_chunks, chunks_total);
  const int chunks = min(p.slice_chunks, chunks_total - c_begin);  // may be 0 for the last ranks
  const int k0 = c_begin * kChunk;
  const int ld = kTma ? TmaStageStride(p.slice_chunks * kChunk) : StageStride(p.slice_chunks * kChunk);
  bf16* xs = reinterpret_cast<bf16*>(smem_raw);
  // After the main loop the partial tile [8·MT][kRedStride] (fp32) takes the x stage's place.
  float* red = reinterpret_cast<float*>(smem_raw);
  __shared__ float row_sq[kMaxM];
  __shared__ float row_scale[kMaxM];
  __shared__ double rope_timescale[kHalfRows];
  __shared__ __align__(16) bf16 norm_s[kMaxSliceK];  // the slice of norm_w (fused norm)
  __shared__ __align__(8) uint64_t full_bar[kTmaRingMax];   // TMA path: slot r's weights landed
  __shared__ __align__(8) uint64_t empty_bar[kTmaRingMax];  // TMA path: every warp is done with slot r

  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;  // mma group: row within an 8-row slab
  const int t = lane & 3;   // thread within the group: k-octet
  const int row_warp = warp % kRowWarps;   // which m16 slab of the tile's 64 rows
  const int k_part = warp / kRowWarps;     // which part of the CTA's K-slice
  const int part_chunks = (chunks + kKParts - 1) / kKParts;
  const int my_begin = min(k_part * part_chunks, chunks);
  const int my_chunks = min(part_chunks, chunks - my_begin);

  float acc[MT][4];
#pragma unroll
  for (int j = 0; j < MT; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[j][e] = 0.0f;

  // The warp's 16 rows: rows g (lo) and g + 8 (hi) of its m16 slab. Rows past the end of w (plain
  // mode's last tile; N % 16 == 0, so a warp is all in or all out) load nothing.
  const int row_lo = WeightRow(p, tile, 16 * row_warp + g);
  const int row_hi = WeightRow(p, tile, 16 * row_warp + g + 8);
  const bool active = row_lo >= 0;
  const int64_t koff = k0 + my_begin * kChunk + 8 * t;
  const bf16* w_lo = p.w + static_cast<int64_t>(active ? row_lo : 0) * p.k + koff;
  const bf16* w_hi = p.w + static_cast<int64_t>(active ? row_hi : 0) * p.k + koff;
  uint4 ring[kRing][2];
  // TMA path: the ring after the x stage, 1 KiB aligned; slot s of the slice goes to ring slot
  // s % ring. Warp 0 requests a slot's boxes: both row halves (the second only where the tile has
  // rows there) of each 64-k box of the slot's k range.
  const int slots = (chunks + kSlotChunks - 1) / kSlotChunks;
  const uint32_t ring_addr =
      (SmemAddr(smem_raw) + static_cast<uint32_t>(TmaStageBytes(MT, p.slice_chunks * kChunk)) + kSwizzleAlign - 1) &
      ~static_cast<uint32_t>(kSwizzleAlign - 1);
  const int box_row_a = WeightRow(p, tile, 0);
  const int box_row_b = WeightRow(p, tile, kBoxRows);  // -1: the plain mode's last tile ends at 32 rows
  auto fill = [&](int s) {
    const int r = s % p.ring;
    const int boxes_k = min(kSlotChunks, chunks - s * kSlotChunks) * kChunk / kBoxK;
    const int halves = box_row_b >= 0 ? 2 : 1;
    const uint32_t full = SmemAddr(&full_bar[r]);
    if (lane == 0) MbarArriveExpectTx(full, static_cast<unsigned>(boxes_k * halves * kBoxBytes));
    __syncwarp();
    if (lane < boxes_k * 2 && (lane & 1) < halves) {
      const int kb = lane >> 1, half = lane & 1;
      TmaLoadBox(ring_addr + r * kSlotBytes + small_m_tma::BoxOffset(kb, half), &p.w_map,
                 k0 + s * kSlotK + kb * kBoxK, half == 0 ? box_row_a : box_row_b, full);
    }
  };
  if constexpr (kTma) {
    if (threadIdx.x == 0) {
      for (int r = 0; r < p.ring; ++r) {
        MbarInit(SmemAddr(&full_bar[r]), 1);
        MbarInit(SmemAddr(&empty_bar[r]), kAllWarps);
      }
      MbarInitFence();
    }
    __syncthreads();
    if (warp == 0) {
      for (int s = 0; s < slots && s < p.ring; ++s) fill(s);
    }
  } else if (active) {
#pragma unroll
    for (int u = 0; u < kRing; ++u) {
      if (u < my_chunks) {
        ring[u][0] = LoadStreaming(w_lo + u * kChunk);
        ring[u][1] = LoadStreaming(w_hi + u * kChunk);
      }
    }
  }
  // RoPE: the timescales max_wavelength^(2d / HD) of the tile's 32 first-half rows, in double as
  // the reference forms them (one pow per row per CTA instead of one per output element).
  if (p.mode == Mode::kRope && p.rope_table == nullptr && threadIdx.x < kHalfRows) {
    const int head_dim = 2 * p.rope_half;
    const int d = (tile % (p.rope_half / kHalfRows)) * kHalfRows + static_cast<int>(threadIdx.x);
    const double exponent = __ddiv_rn(__dmul_rn(2.0, static_cast<double>(d)), static_cast<double>(head_dim));
    rope_timescale[threadIdx.x] = pow(p.max_wavelength, exponent);
  }
  // With programmatic dependent launch this blocks until the previous grid has completed and its
  // writes (x, y) are visible; without the launch attribute it returns at once.
  asm volatile("griddepcontrol.wait;" ::: "memory");

  // Stage x[:, k0 : k0 + ks] (rows >= M as zeros) and the norm weights of the slice by cp.async,
  // every load in flight at once: warp w stages rows w, w + 8, ... (MT rows), its lanes along the
  // row (no index division).
  const int vec_per_row = chunks * (kChunk / 8);
#pragma unroll
  for (int i = 0; i < MT; ++i) {
    const int r = warp + kAllWarps * i;
    const bool in = r < p.m;
    const bf16* src = p.x + static_cast<int64_t>(in ? r : 0) * p.k + k0;
    for (int v = lane; v < vec_per_row; v += 32) CpAsync16(xs + r * ld + v * 8, src + v * 8, in);
  }
  if (p.norm_w != nullptr) {
    for (int v = threadIdx.x; v < vec_per_row; v += kThreads) CpAsync16(norm_s + v * 8, p.norm_w + k0 + v * 8, true);
  }
  CpAsyncWaitAll();
  __syncthreads();
  // Fused norm: the warp's MT staged rows are scaled in place to x·(1 + norm_w), and each row's
  // sum of squares of x over the slice is kept (lanes in a fixed order: deterministic). The MT
  // rows' sums are reduced across the warp together, one shuffle chain for all of them.
  if (p.norm_w != nullptr) {
    float sq[MT];
#pragma unroll
    for (int i = 0; i < MT; ++i) sq[i] = 0.0f;
    for (int v = lane; v < vec_per_row; v += 32) {
      const uint4 wraw = *reinterpret_cast<const uint4*>(norm_s + v * 8);
      const bf16* wv = reinterpret_cast<const bf16*>(&wraw);
      float scale[8];
#pragma unroll
      for (int q = 0; q < 8; ++q) scale[q] = 1.0f + __bfloat162float(wv[q]);
#pragma unroll
      for (int i = 0; i < MT; ++i) {
        const uint4 raw = *reinterpret_cast<const uint4*>(xs + (warp + kAllWarps * i) * ld + v * 8);
        const bf16* xv = reinterpret_cast<const bf16*>(&raw);
        uint4 scaled;
        bf16* sv = reinterpret_cast<bf16*>(&scaled);
#pragma unroll
        for (int q = 0; q < 8; ++q) {
          const float f = __bfloat162float(xv[q]);
          sq[i] += f * f;
          sv[q] = __float2bfloat16_rn(f * scale[q]);
        }
        *reinterpret_cast<uint4*>(xs + (warp + kAllWarps * i) * ld + v * 8) = scaled;
      }
    }
#pragma unroll
    for (int offset = 16; offset > 0; offset >>= 1)
#pragma unroll
      for (int i = 0; i < MT; ++i) sq[i] += __shfl_xor_sync(0xffffffffu, sq[i], offset);
    if (lane == 0) {
#pragma unroll
      for (int i = 0; i < MT; ++i) row_sq[warp + kAllWarps * i] = sq[i];
    }
    __syncthreads();
  }

  if constexpr (kTma) {
    // ldmatrix.x4 lane addresses (small_m_tma_layout.h): the weights' give the mma's a0..a3 of a
    // k16 step, x's the b0, b1 of a chunk's two k16 steps.
    const uint32_t x_stage = SmemAddr(xs);
#pragma unroll 1
    for (int s = 0; s < slots; ++s) {
      const int r = s % p.ring;
      const unsigned parity = static_cast<unsigned>(s / p.ring) & 1u;
      MbarWait(SmemAddr(&full_bar[r]), parity);
      if (active) {
        const int half_chunks = min(kSlotChunks, chunks - s * kSlotChunks) / kKParts;
        const uint32_t slot = ring_addr + r * kSlotBytes;
#pragma unroll
        for (int u = 0; u < kSlotChunks / kKParts; ++u) {
          if (u < half_chunks) {
            const int c = k_part * half_chunks + u;  // chunk of the slot
            uint32_t a[2][4];
#pragma unroll
            for (int h = 0; h < 2; ++h) {
              Ldsm4(slot + small_m_tma::WeightLaneOffset(row_warp, 2 * c + h, lane), a[h][0], a[h][1], a[h][2],
                    a[h][3]);
            }
            const int kc = s * kSlotK + c * kChunk;  // stage column of the chunk
#pragma unroll
            for (int j = 0; j < MT; ++j) {
              uint32_t b0, b1, b2, b3;
              Ldsm4(x_stage + small_m_tma::XLaneOffset(j, kc, ld, lane), b0, b1, b2, b3);
              Mma(acc[j], a[0][0], a[0][1], a[0][2], a[0][3], b0, b1);
              Mma(acc[j], a[1][0], a[1][1], a[1][2], a[1][3], b2, b3);
            }
          }
        }
      }
      __syncwarp();
      if (lane == 0) MbarArrive(SmemAddr(&empty_bar[r]));
      if (warp == 0 && s + p.ring < slots) {
        MbarWait(SmemAddr(&empty_bar[r]), parity);  // every warp has read slot r
        fill(s + p.ring);
      }
    }
  } else if (active) {
    const bf16* xbase = xs + g * ld + my_begin * kChunk + 8 * t;
#pragma unroll 1
    for (int c0 = 0; c0 < my_chunks; c0 += kRing) {
#pragma unroll
      for (int u = 0; u < kRing; ++u) {
        const int c = c0 + u;
        if (c < my_chunks) {
          const bf16* xrow = xbase + c * kChunk;
          const uint4& lo = ring[u][0];  // row g
          const uint4& hi = ring[u][1];  // row g + 8
#pragma unroll
          for (int j = 0; j < MT; ++j) {
            const uint4 b = *reinterpret_cast<const uint4*>(xrow + j * 8 * ld);
            Mma(acc[j], lo.x, hi.x, lo.y, hi.y, b.x, b.y);
            Mma(acc[j], lo.z, hi.z, lo.w, hi.w, b.z, b.w);
          }
          if (c + kRing < my_chunks) {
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
  IssueL2Prefetch(p.after);

  // The CTA's partial tile over the x stage's memory (every warp is done reading x): the first
  // K-part stores, then the others add theirs in part order (deterministic). Accumulator (j, e) is
  // weight row 16·row_warp + g + 8 (e >= 2) of the tile and x row 8 j + 2 t + (e & 1).
  __syncthreads();
#pragma unroll 1
  for (int part = 0; part < kKParts; ++part) {
    if (k_part == part) {
#pragma unroll
      for (int j = 0; j < MT; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          float* cell = red + (8 * j + 2 * t + (e & 1)) * kRedStride + 16 * row_warp + g + 8 * (e >> 1);
          *cell = part == 0 ? acc[j][e] : *cell + acc[j][e];
        }
    }
    if (part + 1 < kKParts) __syncthreads();
  }
  cluster.sync();  // every CTA's partial tile (and row sums) is complete and visible to the cluster

  // Row scales: 1, or with the fused norm rsqrt(mean + eps) of the cluster's sums of squares in
  // rank order.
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
  uint32_t peers[kMaxCluster];
#pragma unroll
  for (int q = 0; q < kMaxCluster; ++q) peers[q] = MapToRank(red, min(q, cluster_size - 1));
  // The sum over the cluster of the partial tile at [m][r], in rank order: the cluster_size loads
  // (predicated, so no branch between them) all issued before the first add.
  auto reduce = [&](int m, int r) {
    const uint32_t offset = static_cast<uint32_t>((m * kRedStride + r) * sizeof(float));
    float v[kMaxCluster];
#pragma unroll
    for (int q = 0; q < kMaxCluster; ++q) v[q] = LoadClusterOr0(peers[q] + offset, q < cluster_size);
    float s = 0.0f;
#pragma unroll
    for (int q = 0; q < kMaxCluster; ++q) s += v[q];
    return s * row_scale[m];
  };

  // This CTA's share of the outputs: `owned` consecutive rows (plain) or row pairs (paired modes)
  // of the tile from `first`, all M; consecutive threads take consecutive rows (coalesced stores).
  // `owned` is a power of two (64 or 32 over a cluster of 1-8): element e is row first + e % owned
  // of x row e / owned, by mask and shift. Elements go in groups of kGroup per thread, every load
  // of a group (the cluster's partials, bias, the old y) issued before any is used: indices are
  // clamped into range and the out-of-range elements are simply not stored.
  const bool paired = p.mode != Mode::kPlain;
  const int units = paired ? kHalfRows : kTileRows;
  const int owned = units / cluster_size;
  const int owned_shift = __ffs(owned) - 1;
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
      r[u] = first + (ec & (owned - 1));
      m[u] = ec >> owned_shift;
      n[u] = WeightRow(p, tile, r[u]);  // plain: -1 past N; paired: the first row of the pair
      store[u] = e < total && n[u] >= 0;
      n[u] = max(n[u], 0);
    }
    float a[kGroup], b[kGroup];
#pragma unroll
    for (int u = 0; u < kGroup; ++u) a[u] = reduce(m[u], r[u]);
    if (paired) {
#pragma unroll
      for (int u = 0; u < kGroup; ++u) b[u] = reduce(m[u], r[u] + kHalfRows);  // the partner row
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
      for (int u = 0; u < kGroup; ++u) pos[u] = p.positions != nullptr ? p.positions[m[u]] : 0;
#pragma unroll
      for (int u = 0; u < kGroup; ++u) {
        if (store[u]) StoreRope<TY>(p, n[u], m[u], pos[u], rope_timescale[r[u] % kHalfRows], a[u], b[u]);
      }
    }
  }
  cluster.sync();  // no CTA leaves while a peer may still read its shared memory
}

template <int MT, typename TY, bool kTma>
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
  return cudaLaunchKernelEx(&config, SmallMGemmKernel<MT, TY, kTma>, p);
}

template <int MT, typename TY>
cudaError_t LaunchPath(const SmallMParams& p, const SmallMGemmPlan& plan, bool tma, bool dependent_launch,
                       cudaStream_t stream) {
  return tma ? LaunchMt<MT, TY, true>(p, plan, dependent_launch, stream)
             : LaunchMt<MT, TY, false>(p, plan, dependent_launch, stream);
}

// cuTensorMapEncodeTiled, from the driver through the runtime (no link against libcuda); null
// where the driver does not offer it.
PFN_cuTensorMapEncodeTiled_v12000 TensorMapEncoder() {
  static const PFN_cuTensorMapEncodeTiled_v12000 encode = [] {
    void* fn = nullptr;
    cudaDriverEntryPointQueryResult found = cudaDriverEntryPointSymbolNotFound;
    if (cudaGetDriverEntryPointByVersion("cuTensorMapEncodeTiled", &fn, 12000, cudaEnableDefault, &found) !=
            cudaSuccess ||
        found != cudaDriverEntryPointSuccess) {
      (void)cudaGetLastError();
      return static_cast<PFN_cuTensorMapEncodeTiled_v12000>(nullptr);
    }
    return reinterpret_cast<PFN_cuTensorMapEncodeTiled_v12000>(fn);
  }();
  return encode;
}

// w [N, K] as the TMA path's tensor: boxes of kBoxRows rows x kBoxK k, 128-byte swizzle.
cudaError_t EncodeWeightMap(const bf16* w, int64_t n, int64_t k, CUtensorMap* map) {
  const PFN_cuTensorMapEncodeTiled_v12000 encode = TensorMapEncoder();
  if (encode == nullptr) return cudaErrorNotSupported;
  const cuuint64_t dims[2] = {static_cast<cuuint64_t>(k), static_cast<cuuint64_t>(n)};
  const cuuint64_t strides[1] = {static_cast<cuuint64_t>(k) * sizeof(bf16)};
  const cuuint32_t box[2] = {kBoxK, kBoxRows};
  const cuuint32_t element_strides[2] = {1, 1};
  const CUresult result = encode(map, CU_TENSOR_MAP_DATA_TYPE_BFLOAT16, 2, const_cast<bf16*>(w), dims, strides, box,
                                 element_strides, CU_TENSOR_MAP_INTERLEAVE_NONE, CU_TENSOR_MAP_SWIZZLE_128B,
                                 CU_TENSOR_MAP_L2_PROMOTION_L2_256B, CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE);
  return result == CUDA_SUCCESS ? cudaSuccess : cudaErrorInvalidValue;
}

template <typename TY>
cudaError_t Dispatch(SmallMParams& p, const SmallMGemmPlan& plan, bool dependent_launch, cudaStream_t stream) {
  if (plan.tma && (plan.ring < 1 || plan.ring > kTmaRingMax)) return cudaErrorInvalidValue;
  // A driver without tensor maps runs the plan on the register path (same slices, its own stage).
  const bool tma = plan.tma && EncodeWeightMap(p.w, p.n, p.k, &p.w_map) == cudaSuccess;
  p.ring = tma ? plan.ring : 0;
  SmallMGemmPlan launch = plan;
  if (plan.tma && !tma) launch.smem_bytes = SmemBytes((p.m + 7) / 8, plan.split_k);
  switch ((p.m + 7) / 8) {
    case 1: return LaunchPath<1, TY>(p, launch, tma, dependent_launch, stream);
    case 2: return LaunchPath<2, TY>(p, launch, tma, dependent_launch, stream);
    case 3: return LaunchPath<3, TY>(p, launch, tma, dependent_launch, stream);
    case 4: return LaunchPath<4, TY>(p, launch, tma, dependent_launch, stream);
    case 5: return LaunchPath<5, TY>(p, launch, tma, dependent_launch, stream);
    case 6: return LaunchPath<6, TY>(p, launch, tma, dependent_launch, stream);
    case 7: return LaunchPath<7, TY>(p, launch, tma, dependent_launch, stream);
    case 8: return LaunchPath<8, TY>(p, launch, tma, dependent_launch, stream);
    default: return cudaErrorInvalidValue;
  }
}

template <int MT, typename TY>
cudaError_t RaiseSmem() {
  const cudaError_t e = cudaFuncSetAttribute(SmallMGemmKernel<MT, TY, false>,
                                             cudaFuncAttributeMaxDynamicSharedMemorySize,
                                             static_cast<int>(SmemBytes(8, kMaxSliceK)));
  if (e != cudaSuccess) return e;
  return cudaFuncSetAttribute(SmallMGemmKernel<MT, TY, true>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                              static_cast<int>(kTmaSmemCap));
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

SmallMGemmPlan PlanSmallMGemm(int64_t m, int64_t n, int64_t k, bool gated, int num_sms, int max_splits, bool tma,
                              int tma_max_ring) {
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
  // The TMA path: whole 64-k boxes along K and in every slice, whole 32-row boxes along N; the
  // ring as deep as the slice needs, up to kTmaRingMax slots within kTmaSmemCap (two CTAs per SM
  // where the grid needs them). Else the register path.
  const int64_t tma_slice = (plan.split_k + kBoxK - 1) / kBoxK * kBoxK;
  if (tma && plan.ok && k % kBoxK == 0 && n % kBoxRows == 0 && tma_slice <= kMaxSliceK) {
    const int m_tiles = static_cast<int>((m + 7) / 8);
    const int slots = static_cast<int>((tma_slice + kSlotK - 1) / kSlotK);
    const size_t cap =
        int64_t{plan.tiles} * plan.splits > std::max(num_sms, 1) ? kTmaSmemCapTwoPerSm : kTmaSmemCap;
    int ring = std::min({slots, kTmaRingMax, std::max(tma_max_ring, 1)});
    while (ring > 1 && TmaSmemBytes(m_tiles, static_cast<int>(tma_slice), ring) > cap) --ring;
    if (TmaSmemBytes(m_tiles, static_cast<int>(tma_slice), ring) <= cap) {
      plan.tma = true;
      plan.ring = ring;
      plan.split_k = static_cast<int>(tma_slice);
      plan.smem_bytes = TmaSmemBytes(m_tiles, plan.split_k, ring);
    }
  }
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
                       bool dependent_launch, cudaStream_t stream, const L2Prefetch& after) {
  if (!plan.ok || !SmallMGemmSupports(m, n, k, gated) || (gated && (accumulate || act != Act::kNone))) {
    return cudaErrorInvalidValue;
  }
  SmallMParams p = BaseParams(x, norm_w, eps, w, m, n, k, plan);
  p.bias = bias;
  p.y = y;
  p.accumulate = accumulate;
  p.mode = gated ? Mode::kGated : Mode::kPlain;
  p.act = act;
  p.after = after;
  return Dispatch<TY>(p, plan, dependent_launch, stream);
}

template <typename TY>
cudaError_t SmallMQkvRope(const bf16* x, const bf16* norm_w, float eps, const bf16* w, int64_t m, int64_t k,
                          const int32_t* positions, const double2* rope_table, int num_heads, int num_kv_heads,
                          int head_dim, float max_wavelength, TY* q, TY* k_out, TY* v_out,
                          const SmallMGemmPlan& plan, bool dependent_launch, cudaStream_t stream,
                          const L2Prefetch& after) {
  const int64_t n = int64_t{num_heads + 2 * num_kv_heads} * head_dim;
  if (!plan.ok || !SmallMQkvRopeSupports(m, k, num_heads, num_kv_heads, head_dim) ||
      (positions == nullptr) == (rope_table == nullptr)) {
    return cudaErrorInvalidValue;
  }
  SmallMParams p = BaseParams(x, norm_w, eps, w, m, n, k, plan);
  p.mode = Mode::kRope;
  p.rope_half = head_dim / 2;
  p.q_width = num_heads * head_dim;
  p.kv_width = num_kv_heads * head_dim;
  p.positions = positions;
  p.rope_table = rope_table;
  p.max_wavelength = static_cast<double>(max_wavelength);
  p.q_out = q;
  p.k_out = k_out;
  p.v_out = v_out;
  p.after = after;
  return Dispatch<TY>(p, plan, dependent_launch, stream);
}

bool SmallMQkvRopeSupports(int64_t m, int64_t k, int num_heads, int num_kv_heads, int head_dim) {
  if (num_heads < 0 || num_kv_heads < 1 || head_dim <= 0 || head_dim % (2 * kHalfRows) != 0) return false;
  const int64_t n = int64_t{num_heads + 2 * num_kv_heads} * head_dim;
  return SmallMGemmSupports(m, n, k, /*gated=*/false);
}

template cudaError_t SmallMQkvRope<bf16>(const bf16*, const bf16*, float, const bf16*, int64_t, int64_t,
                                         const int32_t*, const double2*, int, int, int, float, bf16*, bf16*, bf16*,
                                         const SmallMGemmPlan&, bool, cudaStream_t, const L2Prefetch&);

template cudaError_t SmallMGemm<float>(const bf16*, const bf16*, float, const bf16*, const float*, int64_t, int64_t,
                                       int64_t, bool, Act, bool, float*, const SmallMGemmPlan&, bool, cudaStream_t,
                                       const L2Prefetch&);
template cudaError_t SmallMGemm<bf16>(const bf16*, const bf16*, float, const bf16*, const bf16*, int64_t, int64_t,
                                      int64_t, bool, Act, bool, bf16*, const SmallMGemmPlan&, bool, cudaStream_t,
                                      const L2Prefetch&);

}  // namespace blurr::gpu
