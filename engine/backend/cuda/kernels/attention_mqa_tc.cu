// The fused attention on tensor cores in bf16: the kernel and its launch (the design and the block
// body are in attention_mqa_tc.cuh).
#include <cooperative_groups.h>

#include <algorithm>

#include "engine/backend/cuda/kernels/attention_mqa_tc.cuh"

namespace blurr::gpu {
namespace {

// The launch parameters (the split-KV fields left for the caller) and the grid's x extent, blocks of `rows_per_block` folded rows; cudaErrorInvalidValue when the heads do
// not group or a count does not fit the kernels' int arithmetic or the grid.
cudaError_t BaseMqaParams(const AttentionArgs<bf16>& args, int rows_per_block, MqaParams* p, int64_t* blocks) {
  if (args.num_kv_heads < 1 || args.num_heads % args.num_kv_heads != 0 || args.num_kv_heads > 65535) {
    return cudaErrorInvalidValue;
  }
  const int group = args.num_heads / args.num_kv_heads;
  const int64_t rows = args.tq * group;
  *blocks = (rows + rows_per_block - 1) / rows_per_block;
  if (rows > INT32_MAX || args.tk > INT32_MAX || *blocks > INT32_MAX) return cudaErrorInvalidValue;
  *p = {};
  p->q = args.q;
  p->k = args.k;
  p->v = args.v;
  p->out = args.out;
  p->kv_len = args.kv_len;
  p->key_valid = args.key_valid;
  p->tq = static_cast<int>(args.tq);
  p->tk = static_cast<int>(args.tk);
  p->num_heads = args.num_heads;
  p->num_kv_heads = args.num_kv_heads;
  p->group = group;
  const AttentionArgs<bf16> strided = WithRowStrides(args);
  p->q_row = strided.q_row_stride;
  p->kv_row = strided.kv_row_stride;
  p->scale = args.scale;
  p->num_splits = 1;
  return cudaSuccess;
}

// A block's unnormalized O and (max, sum), from the registers of `tid`'s warp (its rows g and g + 8
// of the warp's slab), into shared memory: po [kRows][kOStride] fp32, then pm [kRows] and
// pl [kRows] right after it (over the staging tile, which the caller has made sure is done with).
template <int HD, int kOStride, int DT>
__device__ __forceinline__ void StoreSharedPartial(const float (&o)[DT][4], const float (&m_run)[2],
                                                   const float (&l_run)[2], float* po, int tid) {
  float* pm = po + kRows * kOStride;
  float* pl = pm + kRows;
  const int warp = tid >> 5;
  const int g = (tid & 31) >> 2;
  const int t = tid & 3;
#pragma unroll
  for (int h = 0; h < 2; ++h) {
    const int lr = warp * 16 + g + 8 * h;
#pragma unroll
    for (int n = 0; n < DT; ++n) {
      if (8 * n < HD) {
        *reinterpret_cast<float2*>(po + lr * kOStride + 8 * n + 2 * t) = make_float2(o[n][2 * h], o[n][2 * h + 1]);
      }
    }
    if (t == 0) {
      pm[lr] = m_run[h];
      pl[lr] = l_run[h];
    }
  }
}

// The split-KV merge inside a cluster, in place of global partials and a combine kernel: the
// p.num_splits blocks of one row block (blockIdx.z, one cluster along z) leave their unnormalized
// O and (max, sum) in their own shared memory, over the staging buffers, which are done with;
// after a cluster barrier, block s of the cluster merges rows [s·R/S, (s+1)·R/S) over the
// cluster's partials through distributed shared memory, in split order with the weights of
// FlashCombineKernel (exp(m_s − max), 1 / Σ w_s·l_s), and stores them. A second barrier keeps
// every block's shared memory alive until its peers have read it.
template <int HD, int kOStride, int DT>
__device__ __forceinline__ void ClusterCombine(const MqaParams& p, const float (&o)[DT][4], const float (&m_run)[2],
                                               const float (&l_run)[2], float* po, int r0, int kv_head) {
  namespace cg = cooperative_groups;
  static_assert(HD % 4 == 0, "float4 columns");
  cg::cluster_group cluster = cg::this_cluster();
  __shared__ float weight_s[kRows][kMaxClusterSplits];
  __shared__ float inv_s[kRows];
  __shared__ int64_t out_row_s[kRows];  // a merged row's element offset in p.out
  float* pm = po + kRows * kOStride;  // [kRows] max
  float* pl = pm + kRows;             // [kRows] sum
  const int tid = threadIdx.x;
  __syncthreads();  // every warp is done with the staged K / V the partials go over
  StoreSharedPartial<HD, kOStride>(o, m_run, l_run, po, tid);
  cluster.sync();  // release / acquire: every block's partials are visible to the cluster

  const int splits = p.num_splits;
  const int rank = static_cast<int>(cluster.block_rank());
  const int per_rank = (kRows + splits - 1) / splits;
  const int lo = rank * per_rank;
  const int hi = min(kRows, lo + per_rank);
  const int rows_total = p.tq * p.group;
  if (tid < hi - lo) {
    const int row = lo + tid;
    float ms[kMaxClusterSplits], ls[kMaxClusterSplits];
    float m = -INFINITY;
#pragma unroll
    for (int s = 0; s < kMaxClusterSplits; ++s) {
      if (s < splits) {
        ms[s] = cluster.map_shared_rank(pm, s)[row];
        ls[s] = cluster.map_shared_rank(pl, s)[row];
        m = fmaxf(m, ms[s]);
      }
    }
    float l = 0.0f;
#pragma unroll
    for (int s = 0; s < kMaxClusterSplits; ++s) {
      const float w = s < splits && m != -INFINITY ? expf(ms[s] - m) : 0.0f;
      weight_s[row][s] = w;
      if (s < splits) l += w * ls[s];
    }
    inv_s[row] = l > 0.0f ? 1.0f / l : 0.0f;
    out_row_s[row] = FoldedQueryRow(p, kv_head, min(r0 + row, rows_total - 1)) * HD;
  }
  // The peers' partials, mapped once (not per chunk).
  const float* peer_o[kMaxClusterSplits];
#pragma unroll
  for (int s = 0; s < kMaxClusterSplits; ++s) peer_o[s] = s < splits ? cluster.map_shared_rank(po, s) : po;
  __syncthreads();
  constexpr int kChunks = HD / 4;  // float4 columns of a row
  for (int e = tid; e < (hi - lo) * kChunks; e += kThreads) {
    const int row = lo + e / kChunks;
    const int c = (e % kChunks) * 4;
    if (r0 + row >= rows_total) continue;
    float4 v[kMaxClusterSplits];
#pragma unroll
    for (int s = 0; s < kMaxClusterSplits; ++s) {
      if (s < splits) v[s] = *reinterpret_cast<const float4*>(peer_o[s] + row * kOStride + c);
    }
    float4 acc = make_float4(0.0f, 0.0f, 0.0f, 0.0f);
#pragma unroll
    for (int s = 0; s < kMaxClusterSplits; ++s) {
      if (s < splits) {
        const float w = weight_s[row][s];
        acc.x += w * v[s].x;
        acc.y += w * v[s].y;
        acc.z += w * v[s].z;
        acc.w += w * v[s].w;
      }
    }
    const float inv = inv_s[row];
    uint2 packed;
    packed.x = PackBf16(acc.x * inv, acc.y * inv);
    packed.y = PackBf16(acc.z * inv, acc.w * inv);
    *reinterpret_cast<uint2*>(p.out + out_row_s[row] + c) = packed;
  }
  cluster.sync();  // no block leaves while a peer may still read its shared memory
}

template <int HD>
__global__ void __launch_bounds__(kThreads) MqaFlashKernel(const __grid_constant__ MqaParams p) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  __shared__ MqaBlockShared sh;
  const int r0 = blockIdx.x * kRows;
  const int kv_head = blockIdx.y;
  MqaAccum<HD> acc;
  MqaBlockAccumulate<HD>(p, r0, kv_head, blockIdx.z, smem_raw, sh, threadIdx.x, MqaCtaSync{}, acc);
  if (p.cluster_combine) {
    ClusterCombine<HD, MqaShape<HD>::kOStride>(p, acc.o, acc.m_run, acc.l_run, reinterpret_cast<float*>(smem_raw), r0,
                                               kv_head);
    return;
  }
  MqaBlockStore<HD>(p, r0, kv_head, blockIdx.z, acc, threadIdx.x);
}

// Launches an MQA kernel on `grid` with its block and shared memory; with `cluster`, the grid's z
// extent (the splits of a row block) as one thread-block cluster.
template <int HD, typename Params>
cudaError_t LaunchMqaGrid(void (*kernel)(Params), const dim3& grid, bool cluster, const Params& params,
                          cudaStream_t stream) {
  if (!cluster) {
    kernel<<<grid, kThreads, MqaShape<HD>::kSmemBytes, stream>>>(params);
    return cudaGetLastError();
  }
  cudaLaunchConfig_t config = {};
  config.gridDim = grid;
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = MqaShape<HD>::kSmemBytes;
  config.stream = stream;
  cudaLaunchAttribute attribute = {};
  attribute.id = cudaLaunchAttributeClusterDimension;
  attribute.val.clusterDim.x = 1;
  attribute.val.clusterDim.y = 1;
  attribute.val.clusterDim.z = grid.z;
  config.attrs = &attribute;
  config.numAttrs = 1;
  return cudaLaunchKernelEx(&config, kernel, params);
}

template <int HD>
cudaError_t LaunchMqa(const AttentionArgs<bf16>& args, const FusedAttentionPlan& plan, float* scratch,
                      cudaStream_t stream) {
  MqaParams p;
  int64_t blocks = 0;
  if (const cudaError_t e = BaseMqaParams(args, kRows, &p, &blocks); e != cudaSuccess) return e;
  if (plan.num_splits > 65535) return cudaErrorInvalidValue;
  const int64_t k_tiles = (args.tk + kKeys - 1) / kKeys;
  p.num_splits = plan.num_splits;
  p.tiles_per_split = plan.num_splits > 1 ? plan.tiles_per_split : static_cast<int>(std::max<int64_t>(k_tiles, 1));
  const bool cluster = plan.num_splits > 1 && plan.cluster_combine;
  if (cluster && plan.num_splits > kMaxClusterSplits) return cudaErrorInvalidValue;
  if (plan.num_splits > 1 && plan.tiles_per_split < 1) return cudaErrorInvalidValue;
  if (plan.num_splits > 1 && !cluster) {
    if (scratch == nullptr) return cudaErrorInvalidValue;
    p.partial_o = scratch;
    p.partial_ml = scratch + static_cast<size_t>(plan.num_splits) * args.num_heads * args.tq * HD;
  }
  p.cluster_combine = cluster ? 1 : 0;
  const dim3 grid(static_cast<unsigned>(blocks), static_cast<unsigned>(args.num_kv_heads),
                  static_cast<unsigned>(plan.num_splits));
  return LaunchMqaGrid<HD>(MqaFlashKernel<HD>, grid, cluster, p, stream);
}

// A batch of problems (AttentionFusedBatch): the fields they share in `base`, and per problem its
// operands and the first grid x of its row blocks (in increasing order).
struct MqaBatchEntry {
  const bf16* q;
  const bf16* k;
  const bf16* v;
  bf16* out;
  const int32_t* kv_len;
  const uint8_t* key_valid;
  int64_t q_row, kv_row;
  int tq, tk;
  int block0;
};
struct MqaBatchParams {
  MqaParams base;
  int count;
  MqaBatchEntry entry[kMaxAttentionBatch];
};
static_assert(sizeof(MqaBatchParams) <= 4096, "the batch travels as one kernel parameter");

// MqaFlashKernel over a batch: block x belongs to the last problem whose block0 is <= x, and runs
// as that problem's row block x − block0. Splits (grid z) merge in their cluster, or there is one.
template <int HD>
__global__ void __launch_bounds__(kThreads) MqaFlashBatchKernel(const __grid_constant__ MqaBatchParams bp) {
  extern __shared__ __align__(16) unsigned char smem_raw[];
  __shared__ MqaBlockShared sh;
  const int x = static_cast<int>(blockIdx.x);
  int i = 0;
  while (i + 1 < bp.count && x >= bp.entry[i + 1].block0) ++i;
  const MqaBatchEntry& e = bp.entry[i];
  MqaParams p = bp.base;
  p.q = e.q;
  p.k = e.k;
  p.v = e.v;
  p.out = e.out;
  p.kv_len = e.kv_len;
  p.key_valid = e.key_valid;
  p.q_row = e.q_row;
  p.kv_row = e.kv_row;
  p.tq = e.tq;
  p.tk = e.tk;
  const int r0 = (x - e.block0) * kRows;
  const int kv_head = blockIdx.y;
  MqaAccum<HD> acc;
  MqaBlockAccumulate<HD>(p, r0, kv_head, blockIdx.z, smem_raw, sh, threadIdx.x, MqaCtaSync{}, acc);
  if (p.cluster_combine) {
    ClusterCombine<HD, MqaShape<HD>::kOStride>(p, acc.o, acc.m_run, acc.l_run, reinterpret_cast<float*>(smem_raw), r0,
                                               kv_head);
    return;
  }
  MqaBlockStore<HD>(p, r0, kv_head, 0, acc, threadIdx.x);
}

template <int HD>
cudaError_t LaunchMqaBatch(const AttentionBatchProblem* problems, int count, int num_heads, int num_kv_heads,
                           float scale, const AttentionBatchPlan& plan, cudaStream_t stream) {
  if (count < 1 || count > kMaxAttentionBatch || num_kv_heads < 1 || num_heads % num_kv_heads != 0 ||
      num_kv_heads > 65535 || plan.num_splits < 1 || plan.num_splits > kMaxClusterSplits || plan.tiles_per_split < 1) {
    return cudaErrorInvalidValue;
  }
  MqaBatchParams bp = {};
  MqaParams& p = bp.base;
  p.num_heads = num_heads;
  p.num_kv_heads = num_kv_heads;
  p.group = num_heads / num_kv_heads;
  p.scale = scale;
  p.num_splits = plan.num_splits;
  p.tiles_per_split = plan.tiles_per_split;
  p.cluster_combine = plan.num_splits > 1 ? 1 : 0;
  int64_t blocks = 0;
  for (int i = 0; i < count; ++i) {
    const AttentionBatchProblem& pr = problems[i];
    const int64_t rows = pr.tq * p.group;
    if (pr.tq < 1 || rows > INT32_MAX || pr.tk < 0 || pr.tk > INT32_MAX) return cudaErrorInvalidValue;
    // With one split it must reach every key of every problem.
    if (plan.num_splits == 1 && int64_t{plan.tiles_per_split} * kKeys < pr.tk) return cudaErrorInvalidValue;
    bp.entry[i] = MqaBatchEntry{pr.q,
                                pr.k,
                                pr.v,
                                pr.out,
                                pr.kv_len,
                                pr.key_valid,
                                pr.q_row_stride != 0 ? pr.q_row_stride : int64_t{num_heads} * HD,
                                pr.kv_row_stride != 0 ? pr.kv_row_stride : int64_t{num_kv_heads} * HD,
                                static_cast<int>(pr.tq),
                                static_cast<int>(pr.tk),
                                static_cast<int>(blocks)};
    blocks += (rows + kRows - 1) / kRows;
    if (blocks > INT32_MAX) return cudaErrorInvalidValue;
  }
  bp.count = count;
  const dim3 grid(static_cast<unsigned>(blocks), static_cast<unsigned>(num_kv_heads),
                  static_cast<unsigned>(plan.num_splits));
  return LaunchMqaGrid<HD>(MqaFlashBatchKernel<HD>, grid, plan.num_splits > 1, bp, stream);
}

// The kernels of head dim HD may use their whole shared-memory tile.
template <int HD>
cudaError_t RaiseSmem() {
  const cudaError_t single = cudaFuncSetAttribute(MqaFlashKernel<HD>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                                  static_cast<int>(MqaShape<HD>::kSmemBytes));
  if (single != cudaSuccess) return single;
  return cudaFuncSetAttribute(MqaFlashBatchKernel<HD>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                              static_cast<int>(MqaShape<HD>::kSmemBytes));
}

}  // namespace

bool MqaTensorCoreAttention(bool bf16_operands, int num_heads, int num_kv_heads, int head_dim) {
  return bf16_operands && num_kv_heads >= 1 && num_heads >= 1 && num_heads % num_kv_heads == 0 &&
         MqaAttentionSmemBytes(head_dim) != 0;
}

int64_t MqaAttentionBlocks(int64_t tq, int num_heads, int num_kv_heads) {
  const int64_t group = num_heads / std::max(num_kv_heads, 1);
  return (tq * group + kRows - 1) / kRows * num_kv_heads;
}

size_t MqaAttentionSmemBytes(int head_dim) {
  switch (head_dim) {
    case 64: return MqaShape<64>::kSmemBytes;
    case 72: return MqaShape<72>::kSmemBytes;
    case 128: return MqaShape<128>::kSmemBytes;
    case 256: return MqaShape<256>::kSmemBytes;
    default: return 0;
  }
}

cudaError_t LaunchMqaAttention(const AttentionArgs<bf16>& args, const FusedAttentionPlan& plan, float* scratch,
                               cudaStream_t stream) {
  switch (args.head_dim) {
    case 64: return LaunchMqa<64>(args, plan, scratch, stream);
    case 72: return LaunchMqa<72>(args, plan, scratch, stream);
    case 128: return LaunchMqa<128>(args, plan, scratch, stream);
    case 256: return LaunchMqa<256>(args, plan, scratch, stream);
    default: return cudaErrorInvalidValue;
  }
}

bool AttentionBatchSupported(const AttentionBatchProblem* problems, int count, int num_heads, int num_kv_heads,
                             int head_dim) {
  if (count < 1 || count > kMaxAttentionBatch || !MqaTensorCoreAttention(true, num_heads, num_kv_heads, head_dim) ||
      num_kv_heads > 65535) {
    return false;
  }
  const int64_t group = num_heads / num_kv_heads;
  int64_t blocks = 0;
  for (int i = 0; i < count; ++i) {
    const AttentionBatchProblem& p = problems[i];
    if (p.tq < 1 || p.tk < 0 || p.tq * group > INT32_MAX || p.tk > INT32_MAX) return false;
    if (!MqaOperandsAligned(p.q, p.k, p.v, p.out) || !MqaRowStridesAligned(p.q_row_stride, p.kv_row_stride)) {
      return false;
    }
    blocks += (p.tq * group + kRows - 1) / kRows;
  }
  return blocks <= INT32_MAX;
}

cudaError_t AttentionFusedBatch(const AttentionBatchProblem* problems, int count, int num_heads, int num_kv_heads,
                                int head_dim, float scale, const AttentionBatchPlan& plan, cudaStream_t stream) {
  if (!AttentionBatchSupported(problems, count, num_heads, num_kv_heads, head_dim)) return cudaErrorInvalidValue;
  switch (head_dim) {
    case 64: return LaunchMqaBatch<64>(problems, count, num_heads, num_kv_heads, scale, plan, stream);
    case 72: return LaunchMqaBatch<72>(problems, count, num_heads, num_kv_heads, scale, plan, stream);
    case 128: return LaunchMqaBatch<128>(problems, count, num_heads, num_kv_heads, scale, plan, stream);
    case 256: return LaunchMqaBatch<256>(problems, count, num_heads, num_kv_heads, scale, plan, stream);
    default: return cudaErrorInvalidValue;
  }
}

cudaError_t InitMqaAttention() {
  for (cudaError_t e : {RaiseSmem<64>(), RaiseSmem<72>(), RaiseSmem<128>(), RaiseSmem<256>()}) {
    if (e != cudaSuccess) return e;
  }
  return cudaSuccess;
}

}  // namespace blurr::gpu
