// The action expert's GEMMs at a few rows (M <= 64: the denoise's 51 suffix tokens of one robot)
// as weight streams that start before the kernel ahead of them ends.
//
// Design. At M = 51 a projection is a read of its weights (2-17 MB) and almost no arithmetic, and
// cuBLASLt's picks fetch the weights on demand at 10-35% of HBM bandwidth. Measured in session 16
// (blurr-launch-bench's weight-stream rows): a kernel that only reads those sizes reaches ~3 TB/s
// when it is a programmatic dependent whose reads overlap the kernel ahead. So here:
//   * A block owns TN weight rows (64, or 32 for twice the blocks) and one K-slice (grid y: the
//     slices, whose fp32 partials a later kernel sums in slice order: ResidualNorm,
//     SplitQkvRopeOfPartials). Its whole weight tile goes to shared memory *before*
//     griddepcontrol.wait: the weights are constants that no kernel writes, so they may be read
//     while the kernel ahead still runs. The activations x (the kernel ahead's output) are read
//     only after the wait, in kChunk-column chunks through a ring of up to kStages stages, the
//     rows past M zero-filled without a read.
//   * Two loaders, each half of the block: the first half copies the weight tile chunk by chunk,
//     the second x's chunks. Every copy is a 16-byte cp.async (one bulk copy (TMA) per row measured
//     2.3 us per chunk of x: ncu, session 20), and each half counts its copies on mbarriers
//     (cp.async.mbarrier.arrive: a thread's arrival lands when all its earlier copies have), one per
//     weight chunk and one per ring stage. So chunk c computes as soon as its own weight columns and
//     x have landed, while later weight chunks still stream; the x copies never wait behind the
//     weights, as they would in one thread's cp.async groups.
//   * mma.sync m16n8k16 (bf16 in, fp32 accumulators), 8 warps as 4 (one m16 tile each) x 2 along N,
//     each warp 4 n8 tiles. The fragments are plain 16-byte shared-memory reads: the dot product's
//     k order within each 32-column step is permuted the same way for x and w (thread t's a0/a2 and
//     b0/b1 take the 8 consecutive columns [8t, 8t + 8) over two k16 steps), which leaves the sum
//     unchanged and needs no ldmatrix. Row strides of 64 mod 128 bytes keep the reads free of bank
//     conflicts.
//   * The gated form (Gemma's MLP, gate|up [2F, K]) gives a block 32 gate rows and the 32 up rows of
//     the same columns: a thread holds gate and up of one output in its own accumulators and
//     writes gelu_tanh(gate) * up directly, each rounded to bf16 first as a GEMM's output and
//     GeluTanhGate would round them. No partials, no second kernel.
//   * The rotated form (a q|k|v projection with its split and RoPE in the epilogue) pairs rows the
//     same way: a block of a q or k head takes TN/2 rows of the head's first half and their TN/2
//     RoPE partners HD/2 further on, so that a thread holds both halves of a pair; v heads take plain
//     tiles. Each sum is rounded to bf16 (the stored projection), then rotated in double and
//     stored as SplitQkvRope would: one kernel instead of a GEMM and a split.
//   * Launched as a programmatic dependent (cudaLaunchAttributeProgrammaticStreamSerialization);
//     the kernels that run ahead of it on the expert's path trigger their dependents early
//     (griddepcontrol.launch_dependents) so its blocks find room and start their weight reads.
#include <initializer_list>

#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kThreads = 256;  // 8 warps
constexpr int kRows = 64;      // the M tile: 4 m16 tiles
constexpr int kMaxTileN = 64;  // weight rows per block: TN of 64 or 32
constexpr int kChunk = 128;    // x columns per ring stage
constexpr int kStages = 4;
constexpr int kPad = 32;  // elements (64 bytes) after each shared row: strides of 64 mod 128 bytes
constexpr int kXStride = kChunk + kPad;

constexpr int kLoaderThreads = kThreads / 2;  // each loader: half the block

// The epilogues: fp32 K-slice partials, gelu_tanh(gate) * up, or q|k|v split and rotated.
enum Form : int { kPartials = 0, kGated = 1, kRotated = 2 };

__host__ __device__ constexpr int Stages(int chunks) { return chunks < kStages ? chunks : kStages; }

// The weight tile, the ring (a slice of fewer chunks than kStages allocates only the stages it uses:
// two blocks of a 256-column slice fit one multiprocessor), then the mbarriers: one per weight chunk,
// one per stage.
size_t SmemBytes(int64_t ks, int tile_n) {
  const int chunks = static_cast<int>(ks / kChunk);
  const size_t stages = static_cast<size_t>(Stages(chunks));
  return (static_cast<size_t>(tile_n) * static_cast<size_t>(ks + kPad) + stages * kRows * kXStride) * sizeof(bf16) +
         (static_cast<size_t>(chunks) + stages) * sizeof(uint64_t);
}

__device__ __forceinline__ void BarrierInit(uint64_t* bar, int count) {
  asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;" ::"r"(SmemAddr(bar)), "r"(count) : "memory");
}
// One arrival of this thread on `bar` once all its earlier cp.async copies have landed (the
// barrier's count includes it: .noinc).
__device__ __forceinline__ void ArriveWhenCopied(uint64_t* bar) {
  asm volatile("cp.async.mbarrier.arrive.noinc.shared::cta.b64 [%0];" ::"r"(SmemAddr(bar)) : "memory");
}
// Waits for the completion of `bar`'s phase of this parity (0 for its first use).
__device__ __forceinline__ void BarrierWait(uint64_t* bar, uint32_t parity) {
  uint32_t done = 0;
  while (!done) {
    asm volatile(
        "{\n .reg .pred p;\n mbarrier.try_wait.parity.shared::cta.b64 p, [%1], %2;\n selp.u32 %0, 1, 0, p;\n}"
        : "=r"(done)
        : "r"(SmemAddr(bar)), "r"(parity)
        : "memory");
  }
}

__device__ __forceinline__ void WaitForKernelAhead() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.wait;" ::: "memory");
#endif
}

// v rounded to bf16 as a GEMM would store it, back in float.
__device__ __forceinline__ float RoundBf16(float v) { return ToFloat(FromFloat<bf16>(v)); }

// The rotated form's tiles of a q or k head (TN / 2 pairs each): (NH + NKV) · HD / TN of them come
// first, then the v heads' plain tiles.
template <int TN>
__device__ __forceinline__ int RotatedTiles(const SmallMGemmArgs& a) {
  return (a.num_heads + a.num_kv_heads) * (a.head_dim / TN);
}

// The weight row of shared row r (r < TN) of block `tile`.
template <int kForm, int TN>
__device__ __forceinline__ int64_t WeightRow(const SmallMGemmArgs& a, int tile, int r) {
  constexpr int kHalfTile = TN / 2;
  if constexpr (kForm == kGated) {  // gate row TN/2 tile + r, else up row F + TN/2 tile + r - TN/2
    return (r < kHalfTile ? 0 : a.f) + static_cast<int64_t>(tile) * kHalfTile + (r % kHalfTile);
  } else if constexpr (kForm == kRotated) {
    const int rotated = RotatedTiles<TN>(a);
    if (tile < rotated) {  // head `tile / per_head`, pairs [TN/2 sub, TN/2 (sub + 1)) and their partners
      const int per_head = a.head_dim / TN;
      const int head = tile / per_head, sub = tile % per_head;
      return static_cast<int64_t>(head) * a.head_dim + (r < kHalfTile ? 0 : a.head_dim / 2) + sub * kHalfTile +
             (r % kHalfTile);
    }
    return static_cast<int64_t>(tile) * TN + r;  // a v head's rows, past the rotated ones
  } else {
    return static_cast<int64_t>(tile) * TN + r;
  }
}

// kNT n8 tiles per warp: 8 warps as 4 along M (one m16 tile each) x 2 along N, warp wn taking the
// block's n8 tiles wn + 2 j. In the paired forms the first kNT / 2 of them are first halves (gate,
// a RoPE pair's x1) and j + kNT / 2 their partners.
template <int kForm, int TN>
__global__ void __launch_bounds__(kThreads, 1) SmallMGemmKernel(const SmallMGemmArgs a) {
  static_assert(TN == 32 || TN == 64, "tiles of 32 or 64 weight rows");
  constexpr int kNT = TN / 16;
  extern __shared__ __align__(16) unsigned char smem[];
  const int ks = static_cast<int>(a.k / a.splits);
  const int w_stride = ks + kPad;
  const int chunks = ks / kChunk;
  const int stages = Stages(chunks);
  bf16* w_s = reinterpret_cast<bf16*>(smem);
  bf16* x_s = w_s + TN * w_stride;
  uint64_t* w_bars = reinterpret_cast<uint64_t*>(x_s + stages * kRows * kXStride);  // [chunks]
  uint64_t* x_bars = w_bars + chunks;                                               // [stages]
  const int tile = static_cast<int>(blockIdx.x);
  const int split = static_cast<int>(blockIdx.y);
  const int64_t k0 = static_cast<int64_t>(split) * ks;
  const int m = static_cast<int>(a.m);
  const int warp = static_cast<int>(threadIdx.x >> 5), lane = static_cast<int>(threadIdx.x & 31);
  const bool w_loader = threadIdx.x < kLoaderThreads;
  const int lt = static_cast<int>(threadIdx.x) % kLoaderThreads;  // the thread within its loader
  constexpr int kPiecesPerRow = kChunk / 8;                      // 16-byte pieces per chunk row

  if (threadIdx.x == 0) {
    for (int i = 0; i < chunks + stages; ++i) BarrierInit(&w_bars[i], kLoaderThreads);
    asm volatile("fence.mbarrier_init.release.cluster;" ::: "memory");
  }
  __syncthreads();

  // The weight tile, before the wait, chunk by chunk (shared row r: WeightRow).
  if (w_loader) {
    for (int c = 0; c < chunks; ++c) {
      for (int i = lt; i < TN * kPiecesPerRow; i += kLoaderThreads) {
        const int r = i / kPiecesPerRow;
        const int col = c * kChunk + (i % kPiecesPerRow) * 8;
        const int64_t row = WeightRow<kForm, TN>(a, tile, r);
        CpAsync16(w_s + r * w_stride + col, a.w + row * a.k + k0 + col, true);
      }
      ArriveWhenCopied(&w_bars[c]);
    }
  }
  WaitForKernelAhead();
  TriggerDependents();

  // Chunk c of x's slice into stage c % stages (every warp is done with that stage), by the second
  // loader; the rows past M as zeros without a read.
  auto stage_x = [&](int c) {
    if (w_loader || c >= chunks) return;
    bf16* dst = x_s + (c % stages) * kRows * kXStride;
    for (int i = lt; i < kRows * kPiecesPerRow; i += kLoaderThreads) {
      const int r = i / kPiecesPerRow;
      const int p = i % kPiecesPerRow;
      const bool fill = r < m;
      CpAsync16(dst + r * kXStride + p * 8, a.x + static_cast<int64_t>(fill ? r : 0) * a.k + k0 + c * kChunk + p * 8,
                fill);
    }
    ArriveWhenCopied(&x_bars[c % stages]);
  };
  for (int c = 0; c < stages; ++c) stage_x(c);

  const int wm = warp & 3, wn = warp >> 2;
  const int g = lane >> 2, t = lane & 3;
  float acc[kNT][4] = {};  // [j][fragment]: n8 tile wn + 2 j of the block's TN rows
  for (int c = 0; c < chunks; ++c) {
    BarrierWait(&w_bars[c], 0);
    BarrierWait(&x_bars[c % stages], static_cast<uint32_t>(c / stages) & 1u);
    const bf16* xs = x_s + (c % stages) * kRows * kXStride + (wm * 16 + g) * kXStride + t * 8;
    const bf16* ws = w_s + g * w_stride + c * kChunk + t * 8;
#pragma unroll
    for (int kb = 0; kb < kChunk / 32; ++kb) {
      const uint4 lo = *reinterpret_cast<const uint4*>(xs + kb * 32);
      const uint4 hi = *reinterpret_cast<const uint4*>(xs + 8 * kXStride + kb * 32);
      const uint32_t a0[4] = {lo.x, hi.x, lo.y, hi.y};
      const uint32_t a1[4] = {lo.z, hi.z, lo.w, hi.w};
#pragma unroll
      for (int j = 0; j < kNT; ++j) {
        const uint4 b = *reinterpret_cast<const uint4*>(ws + (wn + 2 * j) * 8 * w_stride + kb * 32);
        Mma16816(acc[j], a0, b.x, b.y);
        Mma16816(acc[j], a1, b.z, b.w);
      }
    }
    if (c + stages < chunks) {
      __syncthreads();  // every warp is done with stage c % stages, which chunk c + stages takes
      stage_x(c + stages);
    }
  }

  const int row0 = wm * 16 + g, row1 = row0 + 8;
  if constexpr (kForm == kRotated) {
    const int rotated = RotatedTiles<TN>(a);
    const int64_t q_width = static_cast<int64_t>(a.num_heads) * a.head_dim;
    const int64_t kv_width = static_cast<int64_t>(a.num_kv_heads) * a.head_dim;
    if (tile >= rotated) {  // a v head: the bf16 projection as it is
      const int64_t v0 = static_cast<int64_t>(tile - rotated) * TN;
#pragma unroll
      for (int j = 0; j < kNT; ++j) {
        const int64_t col = v0 + (wn + 2 * j) * 8 + 2 * t;
        if (row0 < m) {
          *reinterpret_cast<uint32_t*>(a.v_out + row0 * kv_width + col) = PackBf16(acc[j][0], acc[j][1]);
        }
        if (row1 < m) {
          *reinterpret_cast<uint32_t*>(a.v_out + row1 * kv_width + col) = PackBf16(acc[j][2], acc[j][3]);
        }
      }
      return;
    }
    // The pairs' first halves in acc[j], their partners in acc[j + kNT / 2].
    const int per_head = a.head_dim / TN;
    const int head = tile / per_head;
    const int half = a.head_dim / 2;
    bf16* base = head < a.num_heads ? a.q + static_cast<int64_t>(head) * a.head_dim
                                    : a.k_out + static_cast<int64_t>(head - a.num_heads) * a.head_dim;
    const int64_t stride = head < a.num_heads ? q_width : kv_width;
#pragma unroll
    for (int j = 0; j < kNT / 2; ++j) {
      const int pair0 = (tile % per_head) * (TN / 2) + (wn + 2 * j) * 8 + 2 * t;
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const int row = h == 0 ? row0 : row1;
        if (row >= m) continue;
        bf16 out1[2], out2[2];
#pragma unroll
        for (int e = 0; e < 2; ++e) {
          const int i = pair0 + e;
          const double2 cs =
              RopeCosSin(a.rope_table, a.positions, row, i, a.head_dim, static_cast<double>(a.max_wavelength));
          RotatePair(static_cast<double>(RoundBf16(acc[j][2 * h + e])),
                     static_cast<double>(RoundBf16(acc[j + kNT / 2][2 * h + e])), cs, &out1[e], &out2[e]);
        }
        bf16* dst = base + row * stride + pair0;
        *reinterpret_cast<__nv_bfloat162*>(dst) = __halves2bfloat162(out1[0], out1[1]);
        *reinterpret_cast<__nv_bfloat162*>(dst + half) = __halves2bfloat162(out2[0], out2[1]);
      }
    }
  } else if constexpr (kForm == kGated) {
    // Gate rows in acc[j], the up rows of the same columns in acc[j + kNT / 2].
#pragma unroll
    for (int j = 0; j < kNT / 2; ++j) {
      const int64_t col = static_cast<int64_t>(tile) * (TN / 2) + (wn + 2 * j) * 8 + 2 * t;
      const float* gate = acc[j];
      const float* up = acc[j + kNT / 2];
      if (row0 < m) {
        *reinterpret_cast<uint32_t*>(a.out + row0 * a.f + col) =
            PackBf16(GeluTanh(RoundBf16(gate[0])) * RoundBf16(up[0]),
                         GeluTanh(RoundBf16(gate[1])) * RoundBf16(up[1]));
      }
      if (row1 < m) {
        *reinterpret_cast<uint32_t*>(a.out + row1 * a.f + col) =
            PackBf16(GeluTanh(RoundBf16(gate[2])) * RoundBf16(up[2]),
                         GeluTanh(RoundBf16(gate[3])) * RoundBf16(up[3]));
      }
    }
  } else {
    float* out = a.partials + static_cast<int64_t>(split) * a.m * a.n;
#pragma unroll
    for (int j = 0; j < kNT; ++j) {
      const int64_t col = static_cast<int64_t>(tile) * TN + (wn + 2 * j) * 8 + 2 * t;
      if (row0 < m) *reinterpret_cast<float2*>(out + row0 * a.n + col) = make_float2(acc[j][0], acc[j][1]);
      if (row1 < m) *reinterpret_cast<float2*>(out + row1 * a.n + col) = make_float2(acc[j][2], acc[j][3]);
    }
  }
}

bool Aligned16All(std::initializer_list<const void*> ptrs) {
  for (const void* p : ptrs) {
    if (p == nullptr || !Aligned16(p)) return false;
  }
  return true;
}

}  // namespace

bool SmallMGemmTakes(int64_t m, int64_t n, int64_t k, bool gated, int splits, int tile_n) {
  if (m < 1 || m > kSmallMGemmMaxRows || n < 1 || k < 1 || splits < 1) return false;
  if ((tile_n != 32 && tile_n != kMaxTileN) || n % tile_n != 0 || (gated && splits != 1)) return false;
  if (k % splits != 0) return false;
  const int64_t ks = k / splits;
  return ks % kChunk == 0 && ks <= kSmallMGemmMaxSlice && n / tile_n <= 65535 && splits <= 65535 &&
         n * k <= (int64_t{1} << 31);
}

int PlanSmallMGemmSplits(int64_t m, int64_t n, int64_t k, bool gated, int num_sms, int tile_n) {
  if (gated) return SmallMGemmTakes(m, n, k, true, 1, tile_n) ? 1 : 0;
  // The fewest K-slices whose blocks cover ~3/4 of the multiprocessors (more slices only add
  // partial traffic), and at least enough that a slice fits in shared memory.
  if (tile_n < 1) return 0;
  const int64_t tiles = n / tile_n;
  int best = 0;
  for (int splits = 1; splits <= 64; splits *= 2) {
    if (!SmallMGemmTakes(m, n, k, false, splits, tile_n)) continue;
    best = splits;
    if (tiles * splits * 4 >= static_cast<int64_t>(num_sms) * 3) break;
  }
  return best;
}

bool SmallMGemmRotatedTakes(int64_t m, int64_t k, int num_heads, int num_kv_heads, int head_dim, int tile_n) {
  if (num_heads < 0 || num_kv_heads < 1 || head_dim < kMaxTileN || head_dim % kMaxTileN != 0) return false;
  const int64_t n = static_cast<int64_t>(num_heads + 2 * num_kv_heads) * head_dim;
  return SmallMGemmTakes(m, n, k, false, 1, tile_n);
}

cudaError_t InitSmallMGemm() {
  const int bytes = static_cast<int>(SmemBytes(kSmallMGemmMaxSlice, kMaxTileN));
  for (const auto kernel : {SmallMGemmKernel<kPartials, 64>, SmallMGemmKernel<kGated, 64>,
                            SmallMGemmKernel<kRotated, 64>, SmallMGemmKernel<kPartials, 32>,
                            SmallMGemmKernel<kGated, 32>, SmallMGemmKernel<kRotated, 32>}) {
    if (const cudaError_t e = cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes);
        e != cudaSuccess) {
      return e;
    }
  }
  return cudaSuccess;
}

cudaError_t SmallMGemm(const SmallMGemmArgs& a, cudaStream_t stream) {
  const bool gated = a.out != nullptr;
  const bool rotated = a.k_out != nullptr;
  if (static_cast<int>(gated) + static_cast<int>(rotated) + static_cast<int>(a.partials != nullptr) != 1 ||
      !Aligned16All({a.x, a.w})) {
    return cudaErrorInvalidValue;
  }
  if (rotated) {
    if (!SmallMGemmRotatedTakes(a.m, a.k, a.num_heads, a.num_kv_heads, a.head_dim, a.tile_n) || a.splits != 1 ||
        a.n != static_cast<int64_t>(a.num_heads + 2 * a.num_kv_heads) * a.head_dim ||
        (a.rope_table == nullptr && a.positions == nullptr) || !Aligned16All({a.k_out, a.v_out}) ||
        (a.num_heads > 0 && !Aligned16All({a.q}))) {
      return cudaErrorInvalidValue;
    }
  } else if (!SmallMGemmTakes(a.m, a.n, a.k, gated, a.splits, a.tile_n) || (gated && a.f * 2 != a.n) ||
             !Aligned16All({gated ? static_cast<const void*>(a.out) : a.partials})) {
    return cudaErrorInvalidValue;
  }
  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(static_cast<unsigned>(a.n / a.tile_n), static_cast<unsigned>(a.splits));
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = SmemBytes(a.k / a.splits, a.tile_n);
  config.stream = stream;
  cudaLaunchAttribute attribute = {};
  attribute.id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attribute.val.programmaticStreamSerializationAllowed = 1;
  config.attrs = &attribute;
  config.numAttrs = a.dependent ? 1 : 0;
  const bool wide = a.tile_n == kMaxTileN;
  if (rotated) {
    return wide ? cudaLaunchKernelEx(&config, SmallMGemmKernel<kRotated, 64>, a)
                : cudaLaunchKernelEx(&config, SmallMGemmKernel<kRotated, 32>, a);
  }
  if (gated) {
    return wide ? cudaLaunchKernelEx(&config, SmallMGemmKernel<kGated, 64>, a)
                : cudaLaunchKernelEx(&config, SmallMGemmKernel<kGated, 32>, a);
  }
  return wide ? cudaLaunchKernelEx(&config, SmallMGemmKernel<kPartials, 64>, a)
              : cudaLaunchKernelEx(&config, SmallMGemmKernel<kPartials, 32>, a);
}

}  // namespace blurr::gpu
