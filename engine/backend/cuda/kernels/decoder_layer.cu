// The fused decoder layer: one whole Gemma layer for a few rows (π0's action expert: 50 or 51 rows,
// width 1024, 8 query heads and one KV head of 256, MLP 4096) as ONE cooperative kernel.
//
// Why: at 51 rows an expert layer is ~35 MB of weights (11.5 us of HBM on an H100) spread over ten
// kernels of a few microseconds each (norm, qkv GEMM, RoPE split, attention, combine, o GEMM,
// norm, gate_up GEMM, gate, down GEMM and its split-K reduce). In a CUDA graph each launch still
// costs its ramp, its tail and its first DRAM round trip, and the HBM idles between them: the
// graph measured ~51 us per layer-step (ncu: ~77 us cold), 9.2 of pi0's 14 ms.
//
// Design. One CTA of 8 warps per SM (cooperative launch: all CTAs are resident, so the phases can
// meet at grid barriers), phases separated by a grid barrier:
//   A   RMSNorm + q|k|v projection + RoPE: every working CTA stages the whole x [T, W] in shared
//       memory, normalizes it there (the RmsNorm kernel's formula, rounded to bf16), then computes
//       units of 32 features: 16 first-half rows of one head and their 16 second-half partners,
//       so the rotation happens in the epilogue; q to scratch, k and v straight into the KV cache.
//   B   attention: the tensor-core MQA block body (attention_mqa_tc.cuh), two 4-warp blocks per
//       CTA (named barriers), (row block, key split) items, split-KV partials to scratch.
//   B'  the split combine (FlashCombineKernel's weights) into attn [T, NH·HD].
//   C   o projection: units of 32 output features × a K part of the attention output, fp32
//       partials to scratch (K split so that the units fill the grid).
//   C'  x += Σ partials (in part order), rounded to bf16: the residual.
//   D   RMSNorm + gate|up projection + gelu-tanh gate: like A, units of 16 gate rows and the same 16
//       up rows, act [T, F] to scratch.
//   E   down projection, as C; E' as C'.
// GEMM units: a warp owns one 16-row slab of weights and a quarter of the unit's K part; weights
// go straight from global memory into mma.sync m16n8k16 A fragments with 16-byte loads (all of a
// warp's loads issued before the first mma), the staged activations are the B operand (64 rows:
// eight n8 tiles, rows past T zero). Both operands permute k the same way inside each 32-wide
// chunk (thread t of a quad takes k = 8t..8t+7 as words for the two k16 steps), so the dot product
// is exact. The quarters add in shared memory in a fixed order: results are bitwise repeatable.
// At the start every CTA asks L2 to prefetch its own q|k|v slabs (their latency then overlaps the
// staging of x) and its share of the o, gate_up and down weights (cp.async.bulk.prefetch.L2), so
// HBM streams them during A and B instead of idling at the barriers; phase E prefetches the next
// layer's q|k|v weights when the caller names them.
// Nothing is read through the non-coherent path that this kernel writes (x, q, the cache, attn,
// act and the partials are staged by cp.async.cg / plain loads after a grid barrier).
#include <algorithm>
#include <type_traits>

#include "engine/backend/cuda/kernels/attention_mqa_tc.cuh"

namespace blurr::gpu {
namespace {

constexpr int kLayerThreads = 256;
constexpr int kLayerWarps = kLayerThreads / 32;
constexpr int kNTiles = 8;                  // n8 tiles of rows: T <= 64
constexpr int kPanelRows = 8 * kNTiles;
constexpr int kMaxPanelK = 1024;            // the deepest staged K part
constexpr int kUnitFeatures = 32;           // two 16-row slabs per unit
constexpr int kQuarters = kLayerWarps / 2;  // K parts of a unit (a warp per slab each)
constexpr int kRedStride = kPanelRows + 4;  // floats per feature row of the quarter partials
constexpr int kLayerHeadDim = 256;          // the one instantiated head dim

// Panel row stride in elements for a K part of kp (a multiple of 64): an odd multiple of 64 bytes,
// so the eight 16-byte loads of a quarter warp (two rows, four column groups) hit distinct banks.
__host__ __device__ constexpr int PanelStride(int kp) { return kp + 32; }
constexpr size_t kPanelBytes = size_t{kPanelRows} * PanelStride(kMaxPanelK) * sizeof(bf16);
constexpr size_t kRedBytes = size_t{kQuarters} * kUnitFeatures * kRedStride * sizeof(float);
constexpr size_t kGemmSmem = kPanelBytes + kRedBytes;
constexpr size_t kAttnSmem = 2 * MqaShape<kLayerHeadDim>::kSmemBytes;
constexpr size_t kLayerSmem = kGemmSmem > kAttnSmem ? kGemmSmem : kAttnSmem;

struct LayerParams {
  bf16* x;  // [T, W] in / out
  const bf16* attn_norm;
  const bf16* qkv_w;  // [(NH + 2)·HD, W]
  const bf16* o_w;    // [W, NH·HD]
  const bf16* ffw_norm;
  const bf16* gate_up_w;  // [2F, W]
  const bf16* down_w;     // [W, F]
  const double2* rope;    // [T][HD/2]
  bf16* q;                // [T, NH·HD]
  bf16* k_rows;           // the cache rows of these T rows, [T, HD]
  bf16* v_rows;
  bf16* attn;  // [T, NH·HD]
  bf16* act;   // [T, F]
  float* partial;  // [parts][T][W]
  unsigned* barrier;  // {count, generation}, then one arrival counter per o / down unit
  const void* prefetch_next;
  size_t prefetch_next_bytes;
  MqaParams mqa;
  int rows, width, heads, mlp;
  float eps;
  int c_parts, e_parts;  // K parts of the o and down projections
  int row_blocks;        // attention row blocks (64 folded rows each)
  int prefetch;          // L2 prefetch of the o, gate_up and down weights at the start
  int tile_reduce;       // the last K part of an o / down unit adds the residual (no C' / E' phase)
  int stream;            // each phase L2-prefetches the weights of the phase after the next
  int bulk_stage;        // panels staged by 1-D bulk copies (Stager)
  unsigned long long* profile;  // null, or DecoderLayerArgs::profile
};

__device__ __forceinline__ float RoundBf16(float v) { return __bfloat162float(__float2bfloat16_rn(v)); }

// Every CTA waits here until all have arrived; writes before it are visible to all after it.
// {count, generation}: thread 0 of each CTA reads the generation, then arrives with a release-acquire
// add on the count (its CTA's writes, ordered before it by __syncthreads, are released with it); the
// last arriver resets the count and publishes generation + 1 with a release store, which the others
// wait for with acquire loads. Both start at 0 and the count is 0 again after every barrier, so the
// pair serves every launch without a reset. (No fence.sc: the ordering is the atomics' own.)
__device__ __forceinline__ void GridSync(unsigned* barrier) {
  __syncthreads();
  if (threadIdx.x == 0) {
    unsigned* count = barrier;
    unsigned* generation = barrier + 1;
    unsigned seen, prev;
    asm volatile("ld.relaxed.gpu.global.u32 %0, [%1];" : "=r"(seen) : "l"(generation) : "memory");
    asm volatile("atom.acq_rel.gpu.global.add.u32 %0, [%1], 1;" : "=r"(prev) : "l"(count) : "memory");
    if (prev == gridDim.x - 1) {
      asm volatile("st.relaxed.gpu.global.u32 [%0], 0;" ::"l"(count) : "memory");
      asm volatile("st.release.gpu.global.u32 [%0], %1;" ::"l"(generation), "r"(seen + 1) : "memory");
    } else {
      unsigned now;
      do {
        asm volatile("ld.acquire.gpu.global.u32 %0, [%1];" : "=r"(now) : "l"(generation) : "memory");
      } while (now == seen);
    }
  }
  __syncthreads();
}

// Phase marks of CTA 0 (DecoderLayerArgs::profile): the %globaltimer at mark i into slot i (every
// mark runs in every launch, in order: a phase that does not run takes no time), and at the last
// mark the intervals' durations added to slots kDecoderLayerProfilePhases.. with the count in slot
// 31. Marks 2i + 1 end phase i's work in CTA 0, marks 2i + 2 its grid barrier.
constexpr int kProfileMarks = kDecoderLayerProfileIntervals + 1;
static_assert(kDecoderLayerProfilePhases + kDecoderLayerProfileIntervals <= 31, "the profile's 32 slots");
__device__ __forceinline__ void Mark(unsigned long long* profile, int i) {
  if (profile == nullptr || blockIdx.x != 0 || threadIdx.x != 0) return;
  profile[i] = GlobalTimerNs();
  if (i == kProfileMarks - 1) {
    for (int k = 1; k < kProfileMarks; ++k) profile[kDecoderLayerProfilePhases + k - 1] += profile[k] - profile[k - 1];
    profile[31] += 1;
  }
}

// [base + b0, base + b1) into L2 in kL2PrefetchPiece requests, spread over `threads` threads of
// which this is `thread` (b0 and b1 multiples of 16, base 16-byte aligned).
__device__ __forceinline__ void PrefetchL2Range(const void* base, size_t b0, size_t b1, int thread, int threads) {
  for (size_t off = b0 + static_cast<size_t>(thread) * kL2PrefetchPiece; off < b1; off += kL2PrefetchPiece * threads) {
    PrefetchL2Bytes(static_cast<const char*>(base) + off, static_cast<unsigned>(min(kL2PrefetchPiece, b1 - off)));
  }
}

// This CTA's share of [base, base + bytes) (bytes a multiple of 16, base 16-byte aligned) into L2.
__device__ __forceinline__ void PrefetchL2Share(const void* base, size_t bytes) {
  if (base == nullptr || bytes == 0) return;
  const size_t share = ((bytes + gridDim.x - 1) / gridDim.x + 127) / 128 * 128;
  const size_t b0 = share * blockIdx.x;
  PrefetchL2Range(base, b0, min(bytes, b0 + share), threadIdx.x, kLayerThreads);
}

// Panel rows [0, 64) × columns [0, kp) of a [T, lda] from column k0 (rows past T zero), by
// cp.async (L2: `a` may have been written by this kernel before a grid barrier).
__device__ __forceinline__ void StagePanel(const bf16* a, int64_t lda, int64_t k0, int kp, int rows, bf16* panel) {
  const int stride = PanelStride(kp);
  const int groups = kp / 8;
  for (int e = threadIdx.x; e < kPanelRows * groups; e += kLayerThreads) {
    const int r = e / groups;
    const int c = (e - r * groups) * 8;
    const bool in = r < rows;
    CpAsync16(panel + r * stride + c, a + (in ? r : 0) * lda + k0 + c, in);
  }
  CpAsyncWaitAll();
  __syncthreads();
}

// How a CTA stages its panels: StagePanel's cp.async, or (LayerParams::bulk_stage) one 1-D bulk
// copy (the TMA unit) per row into the panel, completing on an mbarrier. The bulk form leaves the
// panel rows past T as they were (each mma output column reads only its own row, and those columns
// are never stored), so it moves only the T rows' bytes and issues T instructions instead of
// 64 · kp / 8.
struct Stager {
  uint64_t* bar;   // the CTA's mbarrier (count 1), or null: cp.async
  unsigned phase;  // the parity the next bulk staging completes

  __device__ __forceinline__ void Stage(const bf16* a, int64_t lda, int64_t k0, int kp, int rows, bf16* panel) {
    if (bar == nullptr) {
      StagePanel(a, lda, k0, kp, rows, panel);
      return;
    }
    const unsigned b = static_cast<unsigned>(__cvta_generic_to_shared(bar));
    // The panel's earlier generic-proxy accesses (every thread's) before the async-proxy writes, and
    // what other CTAs wrote before the last grid barrier before the async-proxy reads.
    asm volatile("fence.proxy.async.shared::cta;" ::: "memory");
    asm volatile("fence.proxy.async.global;" ::: "memory");
    __syncthreads();
    const unsigned bytes = static_cast<unsigned>(kp * sizeof(bf16));
    if (threadIdx.x == 0) MbarArriveExpectTx(b, bytes * rows);
    if (static_cast<int>(threadIdx.x) < rows) {
      const int r = threadIdx.x;
      const unsigned dst = static_cast<unsigned>(__cvta_generic_to_shared(panel + r * PanelStride(kp)));
      asm volatile(
          "cp.async.bulk.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1], %2, [%3];" ::"r"(dst),
          "l"(a + r * lda + k0), "r"(bytes), "r"(b)
          : "memory");
    }
    MbarWait(b, phase);
    phase ^= 1u;
  }
};

// Gemma's RMSNorm of the staged rows in place: x · rsqrt(mean(x²) + eps) · (1 + w), rounded to
// bf16 (RmsNormKernel's formula; a warp per row, the row's sum of squares in fp32). A lane's gains
// (the same columns in every row) are loaded once, before the rows.
constexpr int kMaxNormVecs = kMaxPanelK / 256;  // 16-byte groups of a row per lane
__device__ __forceinline__ void NormPanel(bf16* panel, int width, int rows, const bf16* norm_w, float eps) {
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int stride = PanelStride(width);
  const int vecs = width / 256;
  uint4 gain[kMaxNormVecs];
#pragma unroll
  for (int v = 0; v < kMaxNormVecs; ++v) {
    if (v < vecs) gain[v] = LoadStreaming(norm_w + lane * 8 + v * 256);
  }
  for (int r = warp; r < rows; r += kLayerWarps) {
    bf16* row = panel + r * stride;
    uint4 vals[kMaxNormVecs];
    float ss = 0.0f;
#pragma unroll
    for (int v = 0; v < kMaxNormVecs; ++v) {
      if (v < vecs) {
        vals[v] = *reinterpret_cast<const uint4*>(row + lane * 8 + v * 256);
        const bf16* e = reinterpret_cast<const bf16*>(&vals[v]);
#pragma unroll
        for (int i = 0; i < 8; ++i) {
          const float f = __bfloat162float(e[i]);
          ss += f * f;
        }
      }
    }
    ss = WarpSum(ss);
    const float inv_rms = 1.0f / sqrtf(ss / static_cast<float>(width) + eps);
#pragma unroll
    for (int v = 0; v < kMaxNormVecs; ++v) {
      if (v < vecs) {
        bf16* e = reinterpret_cast<bf16*>(&vals[v]);
        const bf16* g = reinterpret_cast<const bf16*>(&gain[v]);
#pragma unroll
        for (int i = 0; i < 8; ++i) {
          e[i] = __float2bfloat16_rn(__bfloat162float(e[i]) * inv_rms * (1.0f + __bfloat162float(g[i])));
        }
        *reinterpret_cast<uint4*>(row + lane * 8 + v * 256) = vals[v];
      }
    }
  }
  __syncthreads();
}

// A warp's share of a unit's weights, in registers: two 16-row slabs' worth of loads per 32-wide
// chunk, up to kMaxChunks chunks (a K part of 128·ch columns, ch = 2, 4 or 8). Loaded ahead where
// the weights do not depend on the phase before (across its grid barrier), consumed by UnitMma.
constexpr int kMaxChunks = kMaxPanelK / 128;
struct SlabRegs {
  uint4 a[kMaxChunks], b[kMaxChunks];
};

// Chunk c of `s` zeroed: a register every path writes, so its earlier contents end there.
__device__ __forceinline__ void ZeroChunk(SlabRegs& s, int c) {
  s.a[c] = make_uint4(0u, 0u, 0u, 0u);
  s.b[c] = s.a[c];
}

// Warp w's slab (w & 1: rows fb.., else fa..) of w [*, ldw], columns k0 + [(w >> 1)·32·ch, +32·ch):
// all 2·ch 16-byte loads are issued before any is used.
__device__ __forceinline__ void LoadUnit(const bf16* w, int64_t ldw, int64_t fa, int64_t fb, int64_t k0, int ch,
                                         SlabRegs& s) {
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;
  const int t = lane & 3;
  const bf16* base = w + ((warp & 1) != 0 ? fb : fa) * ldw + k0 + (warp >> 1) * 32 * ch + 8 * t;
#pragma unroll
  for (int c = 0; c < kMaxChunks; ++c) {
    if (c < ch) {
      s.a[c] = LoadStreaming(base + g * ldw + 32 * c);
      s.b[c] = LoadStreaming(base + (g + 8) * ldw + 32 * c);
    } else {  // UnitMma reads only c < ch
      ZeroChunk(s, c);
    }
  }
}

// acc[n] += the warp's loaded slab · panel[8n .. 8n + 8][its columns]ᵀ (the panel's columns are
// the unit's K part, from 0).
__device__ __forceinline__ void UnitMma(const SlabRegs& s, int ch, const bf16* panel, int stride,
                                        float (&acc)[kNTiles][4]) {
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;
  const int t = lane & 3;
  const bf16* row = panel + g * stride + (warp >> 1) * 32 * ch + 8 * t;
#pragma unroll
  for (int n = 0; n < kNTiles; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
#pragma unroll
  for (int c = 0; c < kMaxChunks; ++c) {
    if (c < ch) {
      const uint32_t a0[4] = {s.a[c].x, s.b[c].x, s.a[c].y, s.b[c].y};
      const uint32_t a1[4] = {s.a[c].z, s.b[c].z, s.a[c].w, s.b[c].w};
#pragma unroll
      for (int n = 0; n < kNTiles; ++n) {
        const uint4 xb = *reinterpret_cast<const uint4*>(row + 8 * n * stride + 32 * c);
        Mma16816(acc[n], a0, xb.x, xb.y);
        Mma16816(acc[n], a1, xb.z, xb.w);
      }
    }
  }
}

// The quarters' partial dot products of a unit (acc of this warp) summed in shared memory in order,
// then epi(r, c, va, vb) for row r < rows, c < 16: features fa + c and fb + c of the unit.
template <typename Epi>
__device__ __forceinline__ void ReduceUnit(const float (&acc)[kNTiles][4], float* red, int rows, Epi epi) {
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;
  const int t = lane & 3;
  const int slab = warp & 1;
  const int quarter = warp >> 1;
  float* rq = red + quarter * kUnitFeatures * kRedStride;
#pragma unroll
  for (int n = 0; n < kNTiles; ++n) {
    // acc[n][e]: feature g + 8·(e >= 2) of the slab, row 8n + 2t + (e & 1)
    *reinterpret_cast<float2*>(rq + (slab * 16 + g) * kRedStride + 8 * n + 2 * t) = make_float2(acc[n][0], acc[n][1]);
    *reinterpret_cast<float2*>(rq + (slab * 16 + g + 8) * kRedStride + 8 * n + 2 * t) =
        make_float2(acc[n][2], acc[n][3]);
  }
  __syncthreads();
  for (int e = threadIdx.x; e < rows * 16; e += kLayerThreads) {
    const int r = e >> 4;
    const int c = e & 15;
    float va = 0.0f, vb = 0.0f;
#pragma unroll
    for (int q = 0; q < kQuarters; ++q) {
      va += red[(q * kUnitFeatures + c) * kRedStride + r];
      vb += red[(q * kUnitFeatures + 16 + c) * kRedStride + r];
    }
    epi(r, c, va, vb);
  }
  __syncthreads();  // the partials are read before the next unit overwrites them
}

// A and D: x [T, W] staged and RMS-normalized, then units u (unit_rows(u) = {fa, fb}) of w [N, W]
// with epi(u, r, c, va, vb). `s` holds this CTA's first unit's weights when `preloaded` (loaded
// before the grid barrier ahead of the phase), else they are requested before x is staged; each
// next unit's are requested before the current one is reduced.
template <typename UnitRows, typename Epi>
__device__ __forceinline__ void NormGemmPhase(const bf16* x, int width, int rows, const bf16* norm_w, float eps,
                                              const bf16* w, int units, UnitRows unit_rows, Epi epi, bf16* panel,
                                              float* red, SlabRegs& s, int ch, bool preloaded, Stager& stager) {
  if (static_cast<int>(blockIdx.x) >= units) return;
  auto load = [&](int u) {
    const int2 f = unit_rows(u);
    LoadUnit(w, width, f.x, f.y, 0, ch, s);
  };
  if (!preloaded) load(blockIdx.x);
  stager.Stage(x, width, 0, width, rows, panel);
  NormPanel(panel, width, rows, norm_w, eps);
  for (int u = blockIdx.x; u < units; u += gridDim.x) {
    float acc[kNTiles][4];
    UnitMma(s, ch, panel, PanelStride(width), acc);
    if (u + static_cast<int>(gridDim.x) < units) load(u + gridDim.x);
    ReduceUnit(acc, red, rows, [&](int r, int c, float va, float vb) { epi(u, r, c, va, vb); });
  }
}

// Into L2 (LayerParams::stream): the weights a unit's LoadUnit will read, one row segment of 2·kp
// bytes per thread of warp 0 (32 rows: both slabs).
__device__ __forceinline__ void PrefetchUnitL2(const bf16* w, int64_t ldw, int64_t fa, int64_t fb, int64_t k0, int kp) {
  if (threadIdx.x >= 2 * 16) return;
  const int r = threadIdx.x;
  PrefetchL2Bytes(w + ((r < 16 ? fa : fb - 16) + r) * ldw + k0, static_cast<unsigned>(kp * sizeof(bf16)));
}

// C / E's item idx of y = a [T, K] · w [N, K]ᵀ in K parts of 128·ch columns: unit u = idx % (N / 32)
// (32 features) of part idx / (N / 32), part-major so a CTA restages only when its part changes.
// {first feature fa of the unit (fb = fa + 16), first column k0 of the part}.
__device__ __forceinline__ int2 PartialItem(int n, int ch, int idx) {
  const int units = n / kUnitFeatures;
  const int part = idx / units;
  return make_int2((idx - part * units) * kUnitFeatures, part * 128 * ch);
}

__device__ __forceinline__ void LoadPartialItem(const bf16* w, int n, int k, int ch, int idx, SlabRegs& s) {
  const int2 it = PartialItem(n, ch, idx);
  LoadUnit(w, k, it.x, it.x + 16, it.y, ch, s);
}

// PrefetchUnitL2 of item idx (as LoadPartialItem), when idx < items.
__device__ __forceinline__ void PrefetchPartialItemL2(const bf16* w, int n, int k, int ch, int idx, int items) {
  if (idx >= items) return;
  const int2 it = PartialItem(n, ch, idx);
  PrefetchUnitL2(w, k, it.x, it.x + 16, it.y, 128 * ch);
}

// The residual of unit columns [fa, fa + 32) once all `parts` partials of the unit are written: each
// CTA that wrote one arrives on the unit's counter, and the last to arrive sums the parts in part
// order (ReduceResidual's order: bitwise its result) into x, then resets the counter. The partials
// and x are read from L2 (other CTAs wrote them in this launch).
__device__ __forceinline__ void LastPartAddsResidual(bf16* x, const float* partial, int parts, int rows, int n,
                                                     int fa, unsigned* counter) {
  __shared__ int last;
  __threadfence();  // this thread's partial stores, before the CTA's arrival
  __syncthreads();
  if (threadIdx.x == 0) {
    unsigned prev;
    asm volatile("atom.acq_rel.gpu.global.add.u32 %0, [%1], 1;" : "=r"(prev) : "l"(counter) : "memory");
    last = prev == static_cast<unsigned>(parts - 1);
  }
  __syncthreads();
  if (last == 0) return;
  const int64_t total = static_cast<int64_t>(rows) * n;
  for (int e = threadIdx.x; e < rows * kUnitFeatures; e += kLayerThreads) {
    const int64_t at = static_cast<int64_t>(e / kUnitFeatures) * n + fa + e % kUnitFeatures;
    float s = __ldcg(partial + at);
    for (int part = 1; part < parts; ++part) s += __ldcg(partial + part * total + at);
    const unsigned short old = __ldcg(reinterpret_cast<const unsigned short*>(x + at));
    x[at] = __float2bfloat16_rn(__bfloat162float(__ushort_as_bfloat16(old)) + s);
  }
  if (threadIdx.x == 0) *counter = 0;
  __syncthreads();  // `last` is read by every thread before the next unit's arrival writes it
}

// C / E: y_partial[part][T][N] for y = a [T, K] · w [N, K]ᵀ, items (LoadPartialItem) spread over the
// grid; `s` holds this CTA's first item's weights (loaded before the barrier ahead of the phase),
// each next item's are requested before the current one is reduced. With `x` the last part of each
// unit adds the residual (LastPartAddsResidual, `counters` one per unit), else C' / E' do.
__device__ __forceinline__ void PartialGemm(const bf16* a, const bf16* w, int n, int k, int ch, int rows,
                                            bf16* panel, float* red, float* partial, SlabRegs& s, bf16* x,
                                            unsigned* counters, Stager& stager) {
  const int units = n / kUnitFeatures;
  const int kp = 128 * ch;
  const int parts = k / kp;
  const int items = units * parts;
  int staged = -1;
  for (int idx = blockIdx.x; idx < items; idx += gridDim.x) {
    const int part = idx / units;
    const int u = idx - part * units;
    if (part != staged) {
      stager.Stage(a, k, static_cast<int64_t>(part) * kp, kp, rows, panel);
      staged = part;
    }
    float acc[kNTiles][4];
    UnitMma(s, ch, panel, PanelStride(kp), acc);
    if (idx + static_cast<int>(gridDim.x) < items) LoadPartialItem(w, n, k, ch, idx + gridDim.x, s);
    float* out = partial + static_cast<int64_t>(part) * rows * n;
    const int fa = u * kUnitFeatures;
    ReduceUnit(acc, red, rows, [&](int r, int c, float va, float vb) {
      out[static_cast<int64_t>(r) * n + fa + c] = va;
      out[static_cast<int64_t>(r) * n + fa + 16 + c] = vb;
    });
    if (x != nullptr) LastPartAddsResidual(x, partial, parts, rows, n, fa, counters + u);
  }
}

// C' / E': x = bf16(x + Σ_part partial[part]), four columns per step.
__device__ __forceinline__ void ReduceResidual(bf16* x, const float* partial, int parts, int rows, int width) {
  const int64_t total = static_cast<int64_t>(rows) * width;
  for (int64_t e = (static_cast<int64_t>(blockIdx.x) * kLayerThreads + threadIdx.x) * 4; e < total;
       e += static_cast<int64_t>(gridDim.x) * kLayerThreads * 4) {
    float4 s = *reinterpret_cast<const float4*>(partial + e);
    for (int part = 1; part < parts; ++part) {
      const float4 v = *reinterpret_cast<const float4*>(partial + part * total + e);
      s.x += v.x;
      s.y += v.y;
      s.z += v.z;
      s.w += v.w;
    }
    uint2 old = *reinterpret_cast<const uint2*>(x + e);
    const bf16* o = reinterpret_cast<const bf16*>(&old);
    uint2 packed;
    packed.x = PackBf16(__bfloat162float(o[0]) + s.x, __bfloat162float(o[1]) + s.y);
    packed.y = PackBf16(__bfloat162float(o[2]) + s.z, __bfloat162float(o[3]) + s.w);
    *reinterpret_cast<uint2*>(x + e) = packed;
  }
}

// x for the GEMM phases' last-part residuals, or null when C' and E' add them.
__device__ __forceinline__ bf16* TileX(const LayerParams& p) { return p.tile_reduce != 0 ? p.x : nullptr; }

// load() when `has`, else every register of `s` zeroed (see the callers).
template <typename Load>
__device__ __forceinline__ void LoadOrZero(bool has, SlabRegs& s, Load load) {
  if (has) {
    load();
  } else {
#pragma unroll
    for (int c = 0; c < kMaxChunks; ++c) ZeroChunk(s, c);
  }
}

// Ends phase `phase` (0: A, ..., 6: E): CTA 0's work mark, the grid barrier when `sync`, its mark.
__device__ __forceinline__ void EndPhase(const LayerParams& p, int phase, bool sync) {
  Mark(p.profile, 2 * phase + 1);
  if (sync) GridSync(p.barrier);
  Mark(p.profile, 2 * phase + 2);
}

// CA, CC, CE: the chunks per warp of A and D (width / 128), C and E (their K parts / 128) when known
// at compile time (the action expert's 8, 4, 8), 0 for the general kernel (the same code with the
// counts at run time, whose guards cost it registers).
template <int HD, int CA, int CC, int CE>
__global__ void __launch_bounds__(kLayerThreads, 1) DecoderLayerKernel(const __grid_constant__ LayerParams p) {
  extern __shared__ __align__(16) unsigned char smem[];
  __shared__ MqaBlockShared mqa_shared[2];
  bf16* panel = reinterpret_cast<bf16*>(smem);
  float* red = reinterpret_cast<float*>(smem + kPanelBytes);
  const int rows = p.rows;
  const int width = p.width;
  const int nh = p.heads;
  const int f = p.mlp;
  const int q_width = nh * HD;
  const int ch_a = CA != 0 ? CA : width / 128;
  const int ch_c = CC != 0 ? CC : q_width / p.c_parts / 128;
  const int ch_e = CE != 0 ? CE : f / p.e_parts / 128;
  SlabRegs s;  // the next GEMM phase's first weights, requested ahead of the barrier before it
  __shared__ uint64_t stage_bar;
  Stager stager{p.bulk_stage != 0 ? &stage_bar : nullptr, 0u};
  if (p.bulk_stage != 0) {
    if (threadIdx.x == 0) {
      const unsigned b = static_cast<unsigned>(__cvta_generic_to_shared(&stage_bar));
      MbarInit(b, 1);
      MbarInitFence();
    }
    __syncthreads();
  }
  Mark(p.profile, 0);

  constexpr int kUnitsPerHead = HD / kUnitFeatures;
  const int units_a = (nh + 2) * kUnitsPerHead;
  // Phase A's unit u: 16 first-half rows of one head of qkv_w and their 16 second-half partners.
  auto qkv_unit_rows = [](int u) {
    const int head = u / kUnitsPerHead;
    const int fa = head * HD + (u - head * kUnitsPerHead) * 16;
    return make_int2(fa, fa + HD / 2);
  };
  // ---- optional: this CTA's q|k|v slabs, then the later phases' weights, into L2 -----------------
  if (p.prefetch != 0) {
    for (int u = blockIdx.x; u < units_a; u += gridDim.x) {
      const int2 fr = qkv_unit_rows(u);
      const size_t slab_bytes = static_cast<size_t>(16) * width * sizeof(bf16);
      if (threadIdx.x < 32) {
        PrefetchL2Range(p.qkv_w + static_cast<int64_t>(fr.x) * width, 0, slab_bytes, threadIdx.x, 32);
        PrefetchL2Range(p.qkv_w + static_cast<int64_t>(fr.y) * width, 0, slab_bytes, threadIdx.x, 32);
      }
    }
    PrefetchL2Share(p.o_w, static_cast<size_t>(width) * q_width * sizeof(bf16));
    PrefetchL2Share(p.gate_up_w, static_cast<size_t>(2) * f * width * sizeof(bf16));
    PrefetchL2Share(p.down_w, static_cast<size_t>(width) * f * sizeof(bf16));
  }

  // ---- A: norm, q|k|v, RoPE -------------------------------------------------------------------------
  // The first unit's weights, then (with programmatic dependent launch) the wait for the grid before
  // this one: everything after it may read what that grid wrote and overwrite what it read.
  if (static_cast<int>(blockIdx.x) < units_a) {
    const int2 fr = qkv_unit_rows(blockIdx.x);
    LoadUnit(p.qkv_w, width, fr.x, fr.y, 0, ch_a, s);
  }
  // Streaming: each phase's own loads first, then the phase after next into L2 (C's item here).
  if (p.stream != 0) PrefetchPartialItemL2(p.o_w, width, q_width, ch_c, blockIdx.x, (width / kUnitFeatures) * p.c_parts);
  asm volatile("griddepcontrol.wait;" ::: "memory");
  NormGemmPhase(
      p.x, width, rows, p.attn_norm, p.eps, p.qkv_w, units_a, qkv_unit_rows,
      [&](int u, int r, int c, float va, float vb) {
        const int head = u / kUnitsPerHead;
        const int i = (u - head * kUnitsPerHead) * 16 + c;  // the rotation pair
        if (head == nh + 1) {  // v: no rotation
          p.v_rows[static_cast<int64_t>(r) * HD + i] = __float2bfloat16_rn(va);
          p.v_rows[static_cast<int64_t>(r) * HD + HD / 2 + i] = __float2bfloat16_rn(vb);
          return;
        }
        // SplitQkvRope's rotation of the bf16 projection, in double.
        const double x1 = RoundBf16(va);
        const double x2 = RoundBf16(vb);
        const double2 cs = p.rope[static_cast<int64_t>(r) * (HD / 2) + i];
        bf16* dst = head < nh ? p.q + static_cast<int64_t>(r) * q_width + static_cast<int64_t>(head) * HD
                              : p.k_rows + static_cast<int64_t>(r) * HD;
        dst[i] = __float2bfloat16_rn(static_cast<float>(__dsub_rn(__dmul_rn(x1, cs.x), __dmul_rn(x2, cs.y))));
        dst[HD / 2 + i] = __float2bfloat16_rn(static_cast<float>(__dadd_rn(__dmul_rn(x2, cs.x), __dmul_rn(x1, cs.y))));
      },
      panel, red, s, ch_a, /*preloaded=*/true, stager);
  EndPhase(p, 0, true);

  // ---- B: attention, two 4-warp blocks per CTA --------------------------------------------------
  {
    const int group = threadIdx.x / kThreads;
    const int gtid = threadIdx.x - group * kThreads;
    const int items = p.row_blocks * p.mqa.num_splits;
    for (int item = blockIdx.x + group * gridDim.x; item < items; item += 2 * gridDim.x) {
      const int split = item / p.row_blocks;
      const int r0 = (item - split * p.row_blocks) * kRows;
      MqaAccum<HD> acc;
      MqaBlockAccumulate<HD>(p.mqa, r0, 0, split, smem + group * MqaShape<HD>::kSmemBytes, mqa_shared[group], gtid,
                             MqaGroupSync{1 + group}, acc);
      MqaBlockStore<HD>(p.mqa, r0, 0, split, acc, gtid);
    }
  }
  // C's first weights do not depend on the attention: in flight across B's and B''s barriers. (A
  // CTA without an item zeroes the registers instead: written on every path, their earlier contents
  // end here and are not kept alive through the attention.)
  LoadOrZero(static_cast<int>(blockIdx.x) < (width / kUnitFeatures) * p.c_parts, s,
             [&] { LoadPartialItem(p.o_w, width, q_width, ch_c, blockIdx.x, s); });
  if (p.stream != 0) {  // D's units (one or two per CTA at the expert's shape)
    for (int u = blockIdx.x; u < f / 16; u += gridDim.x) PrefetchUnitL2(p.gate_up_w, width, u * 16, f + u * 16, 0, width);
  }
  EndPhase(p, 1, true);

  // ---- B': combine the splits into attn [T, NH·HD] ------------------------------------------------
  if (p.mqa.num_splits > 1) {
    const int splits = p.mqa.num_splits;
    constexpr int kQuads = HD / 4;
    const int64_t total = static_cast<int64_t>(rows) * nh * kQuads;
    for (int64_t e = static_cast<int64_t>(blockIdx.x) * kLayerThreads + threadIdx.x; e < total;
         e += static_cast<int64_t>(gridDim.x) * kLayerThreads) {
      const int c = static_cast<int>(e % kQuads) * 4;
      const int64_t ri = e / kQuads;  // i·NH + head
      const int head = static_cast<int>(ri % nh);
      const int i = static_cast<int>(ri / nh);
      float m = -INFINITY;
      for (int sp = 0; sp < splits; ++sp) {
        m = fmaxf(m, p.mqa.partial_ml[((static_cast<int64_t>(sp) * nh + head) * rows + i) * 2]);
      }
      float l = 0.0f;
      float4 acc = make_float4(0.0f, 0.0f, 0.0f, 0.0f);
      for (int sp = 0; sp < splits; ++sp) {
        const int64_t prow = (static_cast<int64_t>(sp) * nh + head) * rows + i;
        const float w = m == -INFINITY ? 0.0f : expf(p.mqa.partial_ml[prow * 2] - m);
        l += w * p.mqa.partial_ml[prow * 2 + 1];
        const float4 v = *reinterpret_cast<const float4*>(p.mqa.partial_o + prow * HD + c);
        acc.x += w * v.x;
        acc.y += w * v.y;
        acc.z += w * v.z;
        acc.w += w * v.w;
      }
      const float inv = l > 0.0f ? 1.0f / l : 0.0f;
      uint2 packed;
      packed.x = PackBf16(acc.x * inv, acc.y * inv);
      packed.y = PackBf16(acc.z * inv, acc.w * inv);
      *reinterpret_cast<uint2*>(p.attn + ri * HD + c) = packed;
    }
  }
  EndPhase(p, 2, p.mqa.num_splits > 1);

  // ---- C, C': x += attn · o_wᵀ ------------------------------------------------------------------
  PartialGemm(p.attn, p.o_w, width, q_width, ch_c, rows, panel, red, p.partial, s, TileX(p), p.barrier + 2, stager);
  // D's first weights, in flight across the barrier(s) before it.
  const int units_d = f / 16;
  LoadOrZero(static_cast<int>(blockIdx.x) < units_d, s,
             [&] { LoadUnit(p.gate_up_w, width, blockIdx.x * 16, f + blockIdx.x * 16, 0, ch_a, s); });
  if (p.stream != 0) PrefetchPartialItemL2(p.down_w, width, f, ch_e, blockIdx.x, (width / kUnitFeatures) * p.e_parts);
  EndPhase(p, 3, true);
  if (p.tile_reduce == 0) ReduceResidual(p.x, p.partial, p.c_parts, rows, width);
  EndPhase(p, 4, p.tile_reduce == 0);

  // ---- D: norm, gate|up, gelu-tanh gate -----------------------------------------------------------
  NormGemmPhase(
      p.x, width, rows, p.ffw_norm, p.eps, p.gate_up_w, units_d, [&](int u) { return make_int2(u * 16, f + u * 16); },
      [&](int u, int r, int c, float va, float vb) {
        p.act[static_cast<int64_t>(r) * f + u * 16 + c] = __float2bfloat16_rn(GeluTanh(RoundBf16(va)) * RoundBf16(vb));
      },
      panel, red, s, ch_a, /*preloaded=*/true, stager);
  // E's first weights, then the next layer's q|k|v into L2, in flight across the barrier.
  LoadOrZero(static_cast<int>(blockIdx.x) < (width / kUnitFeatures) * p.e_parts, s,
             [&] { LoadPartialItem(p.down_w, width, f, ch_e, blockIdx.x, s); });
  PrefetchL2Share(p.prefetch_next, p.prefetch_next_bytes);
  EndPhase(p, 5, true);

  // ---- E, E': x += act · down_wᵀ ------------------------------------------------------------------
  // A programmatic dependent (the next layer) may launch: its CTAs take the SMs as these exit and
  // fetch their first weights, then wait for this grid's completion.
  asm volatile("griddepcontrol.launch_dependents;");
  PartialGemm(p.act, p.down_w, width, f, ch_e, rows, panel, red, p.partial, s, TileX(p), p.barrier + 2, stager);
  EndPhase(p, 6, p.tile_reduce == 0);
  if (p.tile_reduce == 0) ReduceResidual(p.x, p.partial, p.e_parts, rows, width);
  Mark(p.profile, 15);
}

// DecoderLayerSupported's widths (at most kMaxPanelK) give at most this many o / down units.
static_assert(kMaxPanelK / kUnitFeatures <= kDecoderLayerBarrierWords - 2, "a unit counter per o / down unit");

bool ValidPart(int kp) { return kp == 1024 || kp == 512 || kp == 256; }

// The K parts of a projection of n outputs and depth k: the most (a power of two) whose units still
// fit one per CTA of the grid, with parts of 256, 512 or 1024 columns; 0 when none is valid.
int PlanParts(int n, int k, int grid) {
  const int units = n / kUnitFeatures;
  int best = 0;
  for (int parts = 1; parts <= 16; parts *= 2) {
    if (k % parts != 0 || !ValidPart(k / parts)) continue;
    if (best != 0 && units * parts > grid) break;
    best = parts;
  }
  return best;
}

int AttentionSplits(const DecoderLayerArgs& a, int grid, int* tiles_per_split) {
  const int tiles = std::max(1, (a.key_rows + kKeys - 1) / kKeys);
  const int row_blocks = (a.rows * a.num_heads + kRows - 1) / kRows;
  const int max_splits = std::max(1, 2 * grid / row_blocks);  // two blocks per CTA
  const int per = std::max((tiles + max_splits - 1) / max_splits, std::max(1, a.min_tiles_per_split));
  *tiles_per_split = per;
  return (tiles + per - 1) / per;
}

}  // namespace

bool DecoderLayerSupported(int rows, int width, int num_heads, int num_kv_heads, int head_dim, int mlp) {
  return rows >= 1 && rows <= kPanelRows && ValidPart(width) && num_heads >= 1 && num_kv_heads == 1 &&
         head_dim == kLayerHeadDim && mlp >= 16 && mlp % 256 == 0 && (num_heads * head_dim) % 256 == 0 &&
         width % kUnitFeatures == 0;
}

size_t DecoderLayerScratchFloats(const DecoderLayerArgs& a, int grid) {
  const int c_parts = PlanParts(a.width, a.num_heads * a.head_dim, grid);
  const int e_parts = PlanParts(a.width, a.mlp, grid);
  int per = 0;
  const int splits = AttentionSplits(a, grid, &per);
  return static_cast<size_t>(std::max(c_parts, e_parts)) * a.rows * a.width +
         FlashPartialFloats(splits, a.num_heads, a.rows, a.head_dim);
}

// The action expert's instantiation (width 1024: A and D 8 chunks per warp; o in K parts of 512, down
// of 1024) and the general one.
constexpr auto kExpertKernel = DecoderLayerKernel<kLayerHeadDim, 8, 4, 8>;
constexpr auto kGeneralKernel = DecoderLayerKernel<kLayerHeadDim, 0, 0, 0>;

int DecoderLayerGrid(int device) {
  int sms = 0, per_sm = 0, general = 0;
  if (cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device) != cudaSuccess ||
      cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kExpertKernel, kLayerThreads, kLayerSmem) != cudaSuccess ||
      cudaOccupancyMaxActiveBlocksPerMultiprocessor(&general, kGeneralKernel, kLayerThreads, kLayerSmem) != cudaSuccess) {
    (void)cudaGetLastError();
    return 0;
  }
  return per_sm >= 1 && general >= 1 ? sms : 0;  // one CTA per SM: the GEMM phases are laid out for it
}

cudaError_t InitDecoderLayer() {
  for (const auto kernel : {kExpertKernel, kGeneralKernel}) {
    const cudaError_t e =
        cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(kLayerSmem));
    if (e != cudaSuccess) return e;
  }
  return cudaSuccess;
}

cudaError_t DecoderLayer(const DecoderLayerArgs& a, float* scratch, unsigned* barrier, int grid, cudaStream_t stream) {
  if (!DecoderLayerSupported(a.rows, a.width, a.num_heads, 1, a.head_dim, a.mlp) || grid < 1 || scratch == nullptr ||
      barrier == nullptr || a.cache_row0 < 0 || a.cache_row0 + a.rows > a.key_rows) {
    return cudaErrorInvalidValue;
  }
  LayerParams p = {};
  p.x = a.x;
  p.attn_norm = a.attn_norm;
  p.qkv_w = a.qkv_w;
  p.o_w = a.o_w;
  p.ffw_norm = a.ffw_norm;
  p.gate_up_w = a.gate_up_w;
  p.down_w = a.down_w;
  p.rope = a.rope;
  p.q = a.q;
  p.k_rows = a.k_cache + static_cast<int64_t>(a.cache_row0) * a.head_dim;
  p.v_rows = a.v_cache + static_cast<int64_t>(a.cache_row0) * a.head_dim;
  p.attn = a.attn;
  p.act = a.act;
  p.barrier = barrier;
  p.prefetch_next = a.prefetch_next;
  p.prefetch_next_bytes = a.prefetch_next_bytes / 16 * 16;
  p.rows = a.rows;
  p.width = a.width;
  p.heads = a.num_heads;
  p.mlp = a.mlp;
  p.eps = a.eps;
  p.c_parts = PlanParts(a.width, a.num_heads * a.head_dim, grid);
  p.e_parts = PlanParts(a.width, a.mlp, grid);
  p.row_blocks = (a.rows * a.num_heads + kRows - 1) / kRows;
  p.prefetch = a.prefetch ? 1 : 0;
  p.tile_reduce = a.tile_reduce ? 1 : 0;
  p.stream = a.stream ? 1 : 0;
  p.bulk_stage = a.bulk_stage ? 1 : 0;
  p.profile = a.profile;
  if (p.c_parts == 0 || p.e_parts == 0) return cudaErrorInvalidValue;
  p.partial = scratch;
  int tiles_per_split = 1;
  const int splits = AttentionSplits(a, grid, &tiles_per_split);
  MqaParams& m = p.mqa;
  m.q = a.q;
  m.k = a.k_cache;
  m.v = a.v_cache;
  m.out = a.attn;
  m.kv_len = a.kv_len;
  m.key_valid = a.key_valid;
  m.tq = a.rows;
  m.tk = a.key_rows;
  m.num_heads = a.num_heads;
  m.num_kv_heads = 1;
  m.group = a.num_heads;
  m.scale = a.scale;
  m.num_splits = splits;
  m.tiles_per_split = tiles_per_split;
  m.partial_o = scratch + static_cast<size_t>(std::max(p.c_parts, p.e_parts)) * a.rows * a.width;
  m.partial_ml = m.partial_o + static_cast<size_t>(splits) * a.num_heads * a.rows * a.head_dim;
  m.cluster_combine = 0;

  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(static_cast<unsigned>(grid));
  config.blockDim = dim3(kLayerThreads);
  config.dynamicSmemBytes = kLayerSmem;
  config.stream = stream;
  cudaLaunchAttribute attributes[2] = {};
  attributes[0].id = cudaLaunchAttributeCooperative;
  attributes[0].val.cooperative = 1;
  attributes[1].id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attributes[1].val.programmaticStreamSerializationAllowed = 1;
  config.attrs = attributes;
  config.numAttrs = a.dependent_launch ? 2 : 1;
  const bool expert = a.width == 1024 && a.num_heads * a.head_dim / p.c_parts == 512 && a.mlp / p.e_parts == 1024;
  return cudaLaunchKernelEx(&config, expert ? kExpertKernel : kGeneralKernel, p);
}

}  // namespace blurr::gpu
