// The fused attention on tensor cores in bf16 (the kernels are in attention_mqa_tc.cu, the block body
// here): flash-style, online softmax, mma.sync m16n8k16.
// Serves multi-query (one KV head: π0's Gemma and action expert, head dims 128 and 256),
// grouped-query and multi-head attention (SigLIP: 16 heads of head dim 72).
//
// Design. The G = NH / NKV query heads that share a KV head read the same K and V, so they are
// folded into the rows: for KV head c, the query rows (i, h = c·G + u), u < G, form the matrix
// Q_c [Tq·G, HD] (row r = i·G + u), and the problem is single-head attention of R = Tq·G rows per
// KV head (grid.y), row r seeing the keys of query r / G. With one KV head and dense q the rows
// are simply q [Tq, NH·HD] read as [Tq·NH, HD] (q's and k/v's rows may also be further apart:
// MqaParams::q_row, kv_row, column views of a fused projection). A block of 4 warps owns 64 rows (16 per warp) and walks
// 32-key tiles of its split, K and V staged in shared memory as bf16 (row stride HDP + 8, HDP the
// head dim rounded up to 16 with zero columns: the 16-byte rows of an ldmatrix land on distinct
// banks). Per tile and warp:
//   1. S [16 × 32] = Q·Kᵀ over HD/16 k-steps (Q fragments by ldmatrix from the staged Q tile, K as
//      the column-major B operand by ldmatrix of its rows); scaled; invisible entries replaced by
//      −inf (never multiplied, so NaN in unused cache rows cannot enter);
//   2. online softmax on the fragments, a row's four threads reducing by shuffles; while a row has
//      seen nothing its max is −inf and exp is taken against 0 (p = 0, rescale 0: never NaN);
//   3. O [16 × HD] += P·V: the S accumulators, rounded to bf16, are already P's A fragments (the
//      C layout of m16n8 equals the A layout of m16n8k16 per k16 half); V is the B operand by
//      ldmatrix.trans of its rows.
// Keys no row of the block may see stay out of V (0 · NaN would be NaN): Q, K and V go to shared
// memory by cp.async, keys past the cache zero-filled without a read; every key inside the cache
// is copied, and those no row may see (key_valid 0, or at or past the block's longest row) are
// zeroed in V in the tiles that have one. So the split's first tile is copied at once, before Q,
// instead of after the row lengths have been read (one memory round trip less per launch).
// K and V are double-buffered: tile n + 1's copies (and its key flags, one byte per key read into a
// register) are in flight while tile n is computed, so a split of several tiles waits for memory
// about once instead of once per tile.
// At the end O / l is stored (zeros for l = 0), or with several splits the unnormalized O and the
// (max, sum) go to the split-KV scratch in the layout of the SIMT kernel's combine, row (h, i).
// Accumulation and statistics are fp32; P is rounded to bf16 for the PV product (as flash
// attention implementations do), within the bf16 tolerance of the tests.
#pragma once

#include "engine/backend/cuda/kernels/attention_fused_impl.h"
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kWarps = 4;
constexpr int kThreads = kWarps * 32;
constexpr int kRows = 16 * kWarps;  // 64 folded rows per block
constexpr int kKeys = 32;           // keys per tile

template <int HD>
struct MqaShape {
  static constexpr int kPadded = (HD + 15) / 16 * 16;  // HDP: columns HD..HDP-1 are zeros
  static constexpr int kStride = kPadded + 8;  // bf16 elements per staged row
  // Q, then K and V twice each (the tile in use and the next one in flight).
  static constexpr int kStagedRows = kRows + 4 * kKeys;
  static constexpr size_t kSmemBytes = static_cast<size_t>(kStagedRows) * kStride * sizeof(bf16);
  static constexpr int kSteps = kPadded / 16;  // k-steps of Q·Kᵀ
  static constexpr int kDimTiles = kPadded / 8;  // n8 tiles of O (those past HD are not stored)
  static_assert(HD % 8 == 0 && kDimTiles % 2 == 0, "16-byte staging and paired ldmatrix");
  // The cluster combine's fp32 partial [kRows][kOStride] and (max, sum) over the staging buffers.
  static constexpr int kOStride = HD + 8;
  static_assert((kRows * kOStride + 2 * kRows) * sizeof(float) <= kSmemBytes, "the partial fits the staging");
};

struct MqaParams {
  const bf16* q;
  const bf16* k;
  const bf16* v;
  bf16* out;
  const int32_t* kv_len;
  const uint8_t* key_valid;
  int tq, tk, num_heads, num_kv_heads;
  int group;  // query heads per KV head (G)
  int64_t q_row, kv_row;  // elements from one row of q (of k and v) to the next
  float scale;
  int num_splits, tiles_per_split;
  float* partial_o;   // split-KV partials in global scratch (num_splits > 1, no cluster combine)
  float* partial_ml;
  int cluster_combine;  // the num_splits blocks of a row block are one cluster and merge in DSMEM
};

__device__ __forceinline__ void LdMatrixX4(uint32_t (&r)[4], const bf16* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(SmemAddr(p)));
}

__device__ __forceinline__ void LdMatrixX4Trans(uint32_t (&r)[4], const bf16* p) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0, %1, %2, %3}, [%4];"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(SmemAddr(p)));
}

// One byte from global memory, zero-extended, as a plain register: nothing in the code around it
// depends on its value until it is compared.
__device__ __forceinline__ uint32_t LoadByte(const uint8_t* p) {
  uint32_t v;
  asm volatile("ld.global.nc.u8 %0, [%1];" : "=r"(v) : "l"(p));
  return v;
}

// Folded row r of KV head `kv_head` is query r / G, head kv_head·G + r % G: its row of out
// ([Tq, NH·HD], in units of HD elements).
__device__ __forceinline__ int64_t FoldedQueryRow(const MqaParams& p, int kv_head, int r) {
  return static_cast<int64_t>(r / p.group) * p.num_heads + kv_head * p.group + r % p.group;
}

// ... and the element offset of its head in q (rows p.q_row apart).
template <int HD>
__device__ __forceinline__ int64_t FoldedQueryOffset(const MqaParams& p, int kv_head, int r) {
  return static_cast<int64_t>(r / p.group) * p.q_row + static_cast<int64_t>(kv_head * p.group + r % p.group) * HD;
}

// The prologue for a block of R folded rows from r0 run by kBlockThreads threads (`tid` this
// thread's index among them, `sync` their barrier): the padding columns HD..HDP-1 of its
// kStagedRows staged rows (Q first, then K / V, contiguous at stride kStride) zeroed, since staging
// never writes them; Q staged by cp.async as one group (rows past the end as zeros); the rows'
// visible key counts in row_len. Ends with a barrier of the block: the lengths are visible, Q may
// still be in flight.
//
// Where kBlockThreads is a multiple of the HD / 8 chunks of a row (head dims 64, 128, 256), a
// thread stages one column of rows kRowStep apart, and its folded rows (query i, head u of the
// group) advance by a fixed step: one division per thread instead of one per chunk (16 per thread
// at head dim 256, a runtime divisor each).
template <int HD, int kPadded, int kStride, int kStagedRows, int R, int kBlockThreads, typename Sync>
__device__ __forceinline__ void MqaPrologue(const MqaParams& p, int r0, int kv_head, bf16* qs, int* row_len, int tid,
                                            const Sync& sync) {
  const int rows_total = p.tq * p.group;
  if constexpr (kPadded > HD) {
    constexpr int kPad = kPadded - HD;
    for (int e = tid; e < kStagedRows * kPad; e += kBlockThreads) {
      qs[(e / kPad) * kStride + HD + e % kPad] = __float2bfloat16_rn(0.0f);
    }
  }
  constexpr int kChunks = HD / 8;
  if constexpr (kBlockThreads % kChunks == 0) {
    constexpr int kRowStep = kBlockThreads / kChunks;
    const int c = (tid % kChunks) * 8;
    const int r_first = tid / kChunks;
    const int step_i = kRowStep / p.group;  // whole queries per step
    const int step_u = kRowStep - step_i * p.group;
    int i = (r0 + r_first) / p.group;
    int u = r0 + r_first - i * p.group;
    const int head0 = kv_head * p.group;
#pragma unroll
    for (int r = r_first; r < R; r += kRowStep) {
      const bool in = r0 + r < rows_total;
      const bf16* src = in ? p.q + static_cast<int64_t>(i) * p.q_row + static_cast<int64_t>(head0 + u) * HD + c : p.q;
      CpAsync16(qs + r * kStride + c, src, in);
      i += step_i;
      u += step_u;
      if (u >= p.group) {
        u -= p.group;
        ++i;
      }
    }
  } else {
#pragma unroll
    for (int e = tid; e < R * kChunks; e += kBlockThreads) {
      const int r = e / kChunks;
      const int c = (e % kChunks) * 8;
      const bool in = r0 + r < rows_total;
      CpAsync16(qs + r * kStride + c, p.q + FoldedQueryOffset<HD>(p, kv_head, in ? r0 + r : rows_total - 1) + c, in);
    }
  }
  CpAsyncCommit();
  if (tid < R) {
    const int r = r0 + tid;
    row_len[tid] = r < rows_total ? ClampKvLen(p.kv_len[r / p.group], p.tk) : 0;
  }
  sync.Sync();
}

// Keys j0 .. j0 + kTileKeys - 1 of KV head `kv_head` (key j: columns kv_head·HD.. of row j of k
// and v, rows p.kv_row apart) into kd / vd (row stride kStride) by cp.async, the copies spread over kCopiers
// threads (`copier` is this thread's index among them); keys at or past `limit` are zero-filled
// without a read. Closes the group.
template <int HD, int kStride, int kTileKeys, int kCopiers>
__device__ __forceinline__ void StageKvTile(const MqaParams& p, int kv_head, int j0, int limit, int copier, bf16* kd,
                                            bf16* vd) {
#pragma unroll
  for (int e = copier; e < kTileKeys * (HD / 8); e += kCopiers) {
    const int r = e / (HD / 8);
    const int c = (e % (HD / 8)) * 8;
    const bool in = j0 + r < limit;
    // Read only if in.
    const int64_t j = static_cast<int64_t>(min(j0 + r, p.tk - 1)) * p.kv_row + static_cast<int64_t>(kv_head) * HD;
    CpAsync16(kd + r * kStride + c, p.k + j + c, in);
    CpAsync16(vd + r * kStride + c, p.v + j + c, in);
  }
  CpAsyncCommit();
}

// Step 1 of a tile for one warp: S [16 × 8·NT] = Q·Kᵀ over kSteps k16 steps, the warp's 16 Q rows
// from q and the tile's 8·NT keys from k (both staged at row stride kStride), by ldmatrix.
template <int kSteps, int kStride, int NT>
__device__ __forceinline__ void QkTile(float (&s)[NT][4], const bf16* q, const bf16* k, int lane) {
  static_assert(NT % 2 == 0, "key tiles go in pairs (one ldmatrix.x4 each)");
#pragma unroll
  for (int n = 0; n < NT; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) s[n][e] = 0.0f;
#pragma unroll
  for (int step = 0; step < kSteps; ++step) {
    uint32_t a[4];
    LdMatrixX4(a, q + (lane % 16) * kStride + step * 16 + (lane / 16) * 8);
#pragma unroll
    for (int pair = 0; pair < NT / 2; ++pair) {  // key tiles 2·pair, 2·pair + 1
      uint32_t kb[4];
      LdMatrixX4(kb, k + (pair * 16 + (lane % 8) + (lane / 16) * 8) * kStride + step * 16 + ((lane / 8) % 2) * 8);
      Mma16816(s[2 * pair], a, kb[0], kb[1]);
      Mma16816(s[2 * pair + 1], a, kb[2], kb[3]);
    }
  }
}

// Step 3 for one k16 step of keys: O += P·V, P the (exponentiated) scores of key tiles 2·half and
// 2·half + 1, rounded to bf16 (the C layout of m16n8 is the A layout of m16n8k16), V's 16 rows of
// those keys from v (row stride kStride) as the B operand by ldmatrix.trans.
template <int kStride, int NT, int DT>
__device__ __forceinline__ void PvStep(float (&o)[DT][4], const float (&s)[NT][4], int half, const bf16* v, int lane) {
  uint32_t pa[4];
  pa[0] = PackBf16(s[2 * half][0], s[2 * half][1]);          // row g, keys 2t, 2t+1
  pa[1] = PackBf16(s[2 * half][2], s[2 * half][3]);          // row g + 8
  pa[2] = PackBf16(s[2 * half + 1][0], s[2 * half + 1][1]);  // row g, keys 8 + 2t
  pa[3] = PackBf16(s[2 * half + 1][2], s[2 * half + 1][3]);  // row g + 8, keys 8 + 2t
#pragma unroll
  for (int np = 0; np < DT / 2; ++np) {  // dim tiles 2·np, 2·np + 1
    uint32_t vb[4];
    LdMatrixX4Trans(vb, v + ((lane % 8) + ((lane / 8) % 2) * 8) * kStride + np * 16 + (lane / 16) * 8);
    Mma16816(o[2 * np], pa, vb[0], vb[1]);
    Mma16816(o[2 * np + 1], pa, vb[2], vb[3]);
  }
}

// Step 2 of a tile for one warp: scale the scores s[NT][4] (s[n][e]: row g + 8·(e >= 2), key
// 8n + 2t + (e & 1) of the tile), replace the keys `visible(key, e >= 2)` rejects by −inf, update
// the running (max, sum) of the thread's two rows, turn s into P, and rescale O. While a row has
// seen nothing its max is −inf and exp is taken against 0 (p = 0, rescale 0: never NaN). On the
// split's first tile (`first`) O is still all zeros, so its rescale (by 0, 4·DT multiplies a
// thread) is skipped: the same zeros.
template <int NT, int DT, typename Visible>
__device__ __forceinline__ void OnlineSoftmaxTile(float (&s)[NT][4], float scale, int t, Visible visible,
                                                  float (&m_run)[2], float (&l_run)[2], float (&o)[DT][4],
                                                  bool first) {
  float tile_max[2] = {-INFINITY, -INFINITY};
#pragma unroll
  for (int n = 0; n < NT; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const int key = 8 * n + 2 * t + (e & 1);
      s[n][e] = visible(key, e >= 2) ? s[n][e] * scale : -INFINITY;
      tile_max[e >> 1] = fmaxf(tile_max[e >> 1], s[n][e]);
    }
  float alpha[2];
#pragma unroll
  for (int h = 0; h < 2; ++h) {
    tile_max[h] = fmaxf(tile_max[h], __shfl_xor_sync(0xffffffffu, tile_max[h], 1));
    tile_max[h] = fmaxf(tile_max[h], __shfl_xor_sync(0xffffffffu, tile_max[h], 2));
    const float m_new = fmaxf(m_run[h], tile_max[h]);
    const float m_use = m_new == -INFINITY ? 0.0f : m_new;
    alpha[h] = __expf(m_run[h] - m_use);  // exp(-inf) = 0 on the first visible tile
    m_run[h] = m_new;
    tile_max[h] = m_use;
  }
  float row_sum[2] = {0.0f, 0.0f};
#pragma unroll
  for (int n = 0; n < NT; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const float pv = __expf(s[n][e] - tile_max[e >> 1]);  // s = -inf -> 0
      s[n][e] = pv;
      row_sum[e >> 1] += pv;
    }
#pragma unroll
  for (int h = 0; h < 2; ++h) {
    row_sum[h] += __shfl_xor_sync(0xffffffffu, row_sum[h], 1);
    row_sum[h] += __shfl_xor_sync(0xffffffffu, row_sum[h], 2);
    l_run[h] = l_run[h] * alpha[h] + row_sum[h];
  }
  if (first) return;
#pragma unroll
  for (int n = 0; n < DT; ++n) {
    o[n][0] *= alpha[0];
    o[n][1] *= alpha[0];
    o[n][2] *= alpha[1];
    o[n][3] *= alpha[1];
  }
}

// The barrier of the threads that run one attention block: the whole CTA.
struct MqaCtaSync {
  __device__ __forceinline__ void Sync() const { __syncthreads(); }
  __device__ __forceinline__ bool Or(bool v) const { return __syncthreads_or(v ? 1 : 0) != 0; }
};

// A block's small shared state (besides the staging tile of MqaShape::kSmemBytes).
struct MqaBlockShared {
  int row_len[kRows];
  int kv_max;
  unsigned char key_ok[2][kKeys];  // per buffer: the tile's keys that some row may see
};

// What a block has accumulated over its split: O unnormalized, O[n][e] row g + 8·(e >= 2) of the
// warp's slab, dim 8n + 2t + (e & 1); the running (max, sum) of the thread's two rows.
template <int HD>
struct MqaAccum {
  float o[MqaShape<HD>::kDimTiles][4];
  float m_run[2];
  float l_run[2];
};

// One block's work: folded rows [r0, r0 + kRows) of KV head kv_head over the key tiles of split
// `split` (tiles_per_split each, up to the block's longest row), run by kThreads threads (`tid`
// their index, `sync` their barrier) over `smem` (MqaShape<HD>::kSmemBytes, 16-byte aligned) and
// `sh`. Ends with nothing in flight; the staging tile is then free.
template <int HD, typename Sync>
__device__ __forceinline__ void MqaBlockAccumulate(const MqaParams& p, int r0, int kv_head, int split,
                                                   unsigned char* smem, MqaBlockShared& sh, int tid, const Sync& sync,
                                                   MqaAccum<HD>& acc) {
  using S = MqaShape<HD>;
  constexpr int kS = S::kStride;
  bf16* qs = reinterpret_cast<bf16*>(smem);  // [kRows][kS]
  bf16* ks_buf = qs + kRows * kS;            // [2][kKeys][kS]
  bf16* vs_buf = ks_buf + 2 * kKeys * kS;    // [2][kKeys][kS]
  const int warp = tid >> 5;
  const int lane = tid & 31;
  const int g = lane >> 2;
  const int t = lane & 3;

  // K / V of a tile into buffer b by cp.async, one group; keys past the cache (j >= Tk) are
  // zero-filled without a read. Every key inside the cache is copied, whether or not a row of the
  // block may see it: the split's first tile is requested before the block's longest row is known,
  // so its copy overlaps the read of the row lengths instead of waiting for it. Keys no row may
  // see (at or past the block's longest row, or key_valid 0) are then zeroed in V before use
  // (below): P = 0 times a NaN left in an unused cache row would be NaN.
  auto stage = [&](int tile, int b) {
    StageKvTile<HD, kS, kKeys, kThreads>(p, kv_head, tile * kKeys, p.tk, tid, ks_buf + b * kKeys * kS,
                                         vs_buf + b * kKeys * kS);
  };
  // Key `tid` of a tile (threads below kKeys): its key_valid byte (1 without a mask), loaded
  // without a branch on anything loaded and only compared a tile later, so no thread waits for it
  // before the barrier of the tile in between; and whether it is inside the block's range.
  uint32_t flag_raw = 1;
  auto load_flag = [&](int tile) {
    if (p.key_valid != nullptr) flag_raw = LoadByte(p.key_valid + min(tile * kKeys + tid, p.tk - 1));
  };
  const int tile_begin = split * p.tiles_per_split;
  if (tile_begin * kKeys < p.tk) {
    stage(tile_begin, 0);
    load_flag(tile_begin);
  }

  // Q staged (qs, ks, vs are contiguous) while the row lengths and the block's longest are read.
  MqaPrologue<HD, S::kPadded, kS, S::kStagedRows, kRows, kThreads>(p, r0, kv_head, qs, sh.row_len, tid, sync);
  if (tid < 32) {
    const int len = WarpMax64(sh.row_len);
    if (tid == 0) sh.kv_max = len;
  }
  sync.Sync();
  const int kv_max = sh.kv_max;
  const int tiles = (kv_max + kKeys - 1) / kKeys;
  const int tile_end = min(tiles, tile_begin + p.tiles_per_split);
  auto in_range = [&](int tile) { return tid < kKeys && tile * kKeys + tid < kv_max; };
  bool flag_in = in_range(tile_begin);

  // This thread's two rows (g and g + 8 of the warp's slab) and their visible key counts.
  const int lr0 = warp * 16 + g;
  const int len0 = sh.row_len[lr0];
  const int len1 = sh.row_len[lr0 + 8];
  acc.m_run[0] = acc.m_run[1] = -INFINITY;
  acc.l_run[0] = acc.l_run[1] = 0.0f;
#pragma unroll
  for (int n = 0; n < S::kDimTiles; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc.o[n][e] = 0.0f;

  const bf16* q_warp = qs + (warp * 16) * kS;
  // Two-stage pipeline: tile n + 1's copies are in flight while tile n is computed (the first
  // tile's were issued above, before Q's: the first wait below covers both).
  for (int tile = tile_begin; tile < tile_end; ++tile) {
    const int j0 = tile * kKeys;
    const int b = (tile - tile_begin) & 1;
    // Buffer b's flags were last read two tiles ago, buffer b ^ 1 (tile - 1) is consumed: both are
    // behind the barrier that ended the previous iteration.
    if (tid < kKeys) sh.key_ok[b][tid] = flag_in && flag_raw != 0 ? 1 : 0;
    if (tile + 1 < tile_end) {
      stage(tile + 1, b ^ 1);
      load_flag(tile + 1);
      flag_in = in_range(tile + 1);
    } else {
      CpAsyncCommit();  // an empty group: the wait below still means "this tile has landed"
    }
    CpAsyncWait<1>();  // this tile's group (and, the first time, Q's) has landed
    // Copied keys no row may see (padding, or past the block's longest row: the block's last
    // tile when that row does not reach the end of the cache) have their V rows (maybe NaN)
    // zeroed, since P = 0 times NaN is NaN. Only tiles with such a key pay the pass.
    const bool hole = tid < kKeys && j0 + tid < p.tk && sh.key_ok[b][tid] == 0;
    if (sync.Or(hole)) {
      bf16* vd = vs_buf + b * kKeys * kS;
      for (int e = tid; e < kKeys * (HD / 8); e += kThreads) {
        const int r = e / (HD / 8);
        if (sh.key_ok[b][r] == 0) *reinterpret_cast<uint4*>(vd + r * kS + (e % (HD / 8)) * 8) = make_uint4(0, 0, 0, 0);
      }
      sync.Sync();
    }
    const bf16* ks = ks_buf + b * kKeys * kS;
    const bf16* vs = vs_buf + b * kKeys * kS;
    // The tile's key flags as one bit per key, by a ballot of the warp's lanes (lane j: key j):
    // one shared load a thread per tile instead of one per score.
    static_assert(kKeys == 32, "one flag bit per lane");
    const uint32_t key_bits = __ballot_sync(0xffffffffu, sh.key_ok[b][lane] != 0);

    // 1. S = Q·Kᵀ for 16 rows × 32 keys (four n8 key tiles).
    float s[4][4];
    QkTile<S::kSteps, kS>(s, q_warp, ks, lane);

    // 2. Scale, mask, online softmax.
    auto visible = [&](int key, bool hi) { return j0 + key < (hi ? len1 : len0) && ((key_bits >> key) & 1u) != 0; };
    OnlineSoftmaxTile(s, p.scale, t, visible, acc.m_run, acc.l_run, acc.o, /*first=*/tile == tile_begin);

    // 3. O += P·V over two k16 halves of the tile's keys.
#pragma unroll
    for (int half = 0; half < 2; ++half) PvStep<kS>(acc.o, s, half, vs + (half * 16) * kS, lane);
    sync.Sync();  // buffer b (K, V, flags) is consumed before the next iteration refills it
  }
  CpAsyncWait<0>();  // nothing in flight at exit (a block with no tiles still staged Q)
}

// The block's result to global memory: O / l into p.out with one split, else the unnormalized O
// and (max, sum) of split `split` into the split-KV scratch (FlashPartialFloats' layout).
template <int HD>
__device__ __forceinline__ void MqaBlockStore(const MqaParams& p, int r0, int kv_head, int split,
                                              const MqaAccum<HD>& acc, int tid) {
  const int warp = tid >> 5;
  const int lane = tid & 31;
  const int g = lane >> 2;
  const int t = lane & 3;
  const int rows_total = p.tq * p.group;
#pragma unroll
  for (int h = 0; h < 2; ++h) {
    const int r = r0 + warp * 16 + g + 8 * h;
    if (r >= rows_total) continue;
    if (p.num_splits == 1) {
      const float inv = acc.l_run[h] > 0.0f ? 1.0f / acc.l_run[h] : 0.0f;
      bf16* dst = p.out + FoldedQueryRow(p, kv_head, r) * HD;
#pragma unroll
      for (int n = 0; n < MqaShape<HD>::kDimTiles; ++n) {
        if (8 * n < HD) {
          *reinterpret_cast<uint32_t*>(dst + 8 * n + 2 * t) =
              PackBf16(acc.o[n][2 * h] * inv, acc.o[n][2 * h + 1] * inv);
        }
      }
    } else {
      const int i = r / p.group;
      const int head = kv_head * p.group + r % p.group;
      const int64_t prow = (static_cast<int64_t>(split) * p.num_heads + head) * p.tq + i;
      float* po = p.partial_o + prow * HD;
#pragma unroll
      for (int n = 0; n < MqaShape<HD>::kDimTiles; ++n) {
        if (8 * n < HD) {
          *reinterpret_cast<float2*>(po + 8 * n + 2 * t) = make_float2(acc.o[n][2 * h], acc.o[n][2 * h + 1]);
        }
      }
      if (t == 0) {
        p.partial_ml[prow * 2] = acc.m_run[h];
        p.partial_ml[prow * 2 + 1] = acc.l_run[h];
      }
    }
  }
}

}  // namespace
}  // namespace blurr::gpu
