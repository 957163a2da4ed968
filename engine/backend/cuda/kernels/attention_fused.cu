// The fused attention's host side: which head dims exist, how a call is split over the keys, the
// head-dim dispatch and the split-KV combine kernel. The kernel itself is attention_fused.cuh,
// instantiated once per head dim in attention_fused_hd<HD>.cu.
//
// Split choice: a block per (64 query rows, head) rarely fills 132 SMs for pi0's shapes (the
// suffix has 51 query rows: 8 blocks), so the keys are cut into splits until the grid covers one
// wave of resident blocks. Each split writes unnormalized partials; the combine kernel rescales
// them by exp(m_s - M) and divides by the combined sum. Splits are capped so their partials fit the
// scratch the backend offers (during graph capture the scratch cannot grow: fewer splits, never an
// error).
#include <algorithm>
#include <type_traits>

#include "engine/backend/cuda/kernels/attention_fused_impl.h"
#include "engine/backend/cuda/kernels/common.cuh"

namespace blurr::gpu {
namespace {

constexpr int kMaxSplits = 32;
constexpr int kCombineThreads = 128;
constexpr size_t kSharedPerSm = 228 * 1024;  // Hopper: 228 KB of shared memory per SM
constexpr size_t kSharedReservedPerBlock = 1024;
constexpr int kMaxBlocksPerSm = 2048 / 256;

size_t FlashSmemBytes(int head_dim) {
  switch (head_dim) {
    case 16: return FlashShape<16>::kSmemBytes;
    case 64: return FlashShape<64>::kSmemBytes;
    case 72: return FlashShape<72>::kSmemBytes;
    case 128: return FlashShape<128>::kSmemBytes;
    case 256: return FlashShape<256>::kSmemBytes;
    default: return 0;
  }
}

// One block per (query, head): the splits' (max, sum) pairs are read by warp 0, one split per
// lane (kMaxSplits == 32), reduced by shuffles; then every thread sums its output columns over the
// splits in split order, 8 splits' loads in flight at a time (one load and use per split waited an
// L2 round trip each: the pi0 suffix attention runs up to 12 splits).
template <typename T>
__global__ void FlashCombineKernel(const float* partial_o, const float* partial_ml, int splits, int num_heads,
                                   int64_t tq, int head_dim, T* out) {
  static_assert(kMaxSplits == 32, "one split per lane of warp 0");
  __shared__ float weight[kMaxSplits];
  __shared__ float inv_sum;
  const int64_t i = blockIdx.x;
  const int h = blockIdx.y;
  const int64_t split_rows = int64_t{num_heads} * tq;  // rows per split
  const int64_t row = int64_t{h} * tq + i;              // row within a split
  constexpr int kBatch = 8;
  // Up to 8 splits and two columns per thread (the pi0 suffix: 6 splits of head dim 256 at 128
  // threads): the partial O values are loaded before the weights are known, so the block waits
  // one L2 round trip instead of two. The same sums in the same order as the loop below.
  const bool preload = splits <= kBatch && head_dim <= 2 * static_cast<int>(blockDim.x);
  float pre[2][kBatch];
  if (preload) {
#pragma unroll
    for (int c = 0; c < 2; ++c) {
      const int d = min(static_cast<int>(threadIdx.x + c * blockDim.x), head_dim - 1);
#pragma unroll
      for (int u = 0; u < kBatch; ++u) pre[c][u] = partial_o[(min(u, splits - 1) * split_rows + row) * head_dim + d];
    }
  }
  if (threadIdx.x < 32) {
    const int s = threadIdx.x;
    const int sc = min(s, splits - 1);
    const float ms = partial_ml[(sc * split_rows + row) * 2];
    const float ls = partial_ml[(sc * split_rows + row) * 2 + 1];
    const float m = WarpMax(s < splits ? ms : -INFINITY);
    const float w = s < splits && m != -INFINITY ? expf(ms - m) : 0.0f;
    weight[s] = w;
    const float l = WarpSum(w * (s < splits ? ls : 0.0f));
    if (s == 0) inv_sum = l > 0.0f ? 1.0f / l : 0.0f;
  }
  __syncthreads();
  T* o = out + i * int64_t{num_heads} * head_dim + int64_t{h} * head_dim;
  if (preload) {
#pragma unroll
    for (int c = 0; c < 2; ++c) {
      const int d = static_cast<int>(threadIdx.x + c * blockDim.x);
      if (d >= head_dim) break;
      float acc = 0.0f;
#pragma unroll
      for (int u = 0; u < kBatch; ++u) acc += u < splits ? weight[u] * pre[c][u] : 0.0f;
      o[d] = FromFloat<T>(acc * inv_sum);
    }
    return;
  }
  for (int d = threadIdx.x; d < head_dim; d += blockDim.x) {
    float acc = 0.0f;
    for (int s0 = 0; s0 < splits; s0 += kBatch) {
      float v[kBatch];
#pragma unroll
      for (int u = 0; u < kBatch; ++u) {
        v[u] = partial_o[(min(s0 + u, splits - 1) * split_rows + row) * head_dim + d];
      }
#pragma unroll
      for (int u = 0; u < kBatch; ++u) acc += s0 + u < splits ? weight[s0 + u] * v[u] : 0.0f;
    }
    o[d] = FromFloat<T>(acc * inv_sum);
  }
}

template <typename T>
cudaError_t Dispatch(const AttentionArgs<T>& args, const FusedAttentionPlan& plan, float* scratch,
                     cudaStream_t stream) {
  switch (args.head_dim) {
    case 16: return LaunchFlash<T, 16>(args, plan, scratch, stream);
    case 64: return LaunchFlash<T, 64>(args, plan, scratch, stream);
    case 72: return LaunchFlash<T, 72>(args, plan, scratch, stream);
    case 128: return LaunchFlash<T, 128>(args, plan, scratch, stream);
    case 256: return LaunchFlash<T, 256>(args, plan, scratch, stream);
    default: return cudaErrorInvalidValue;
  }
}

}  // namespace

bool FusedAttentionSupportsHeadDim(int head_dim) { return FlashSmemBytes(head_dim) != 0; }

FusedAttentionPlan PlanFusedAttention(int64_t tq, int64_t tk, int num_heads, int num_kv_heads, int head_dim,
                                      bool bf16_operands, int num_sms, size_t max_scratch_bytes,
                                      const FusedAttentionPlanOptions& options) {
  FusedAttentionPlan plan;
  const int64_t k_tiles = (tk + kFusedKeyTile - 1) / kFusedKeyTile;
  plan.tiles_per_split = static_cast<int>(k_tiles);
  const bool mqa = MqaTensorCoreAttention(bf16_operands, num_heads, num_kv_heads, head_dim);
  const size_t smem = mqa ? MqaAttentionSmemBytes(head_dim) : FlashSmemBytes(head_dim);
  if (tq <= 0 || k_tiles <= 1 || smem == 0 || num_sms <= 0) return plan;
  const int64_t per_sm = std::clamp<int64_t>(
      static_cast<int64_t>(kSharedPerSm / (smem + kSharedReservedPerBlock)), 1, kMaxBlocksPerSm);
  const int64_t resident = int64_t{num_sms} * per_sm;
  const int64_t blocks =
      mqa ? MqaAttentionBlocks(tq, num_heads, num_kv_heads) : (tq + kFusedQueryTile - 1) / kFusedQueryTile * num_heads;
  if (blocks >= resident) return plan;
  // Few row blocks merge faster in a combine kernel spread over many blocks than in a cluster,
  // where each of a block's ~10 rows is summed over the splits by one block (H100, session 7: the
  // expert's 7 blocks, pi0 denoise 9.03 ms with the combine kernel, 9.24 ms with the cluster; the
  // prefix's 38 and SigLIP's 64 blocks ran faster with the cluster).
  const bool cluster = mqa && options.cluster_combine && blocks >= options.cluster_min_blocks;
  int64_t splits = std::min<int64_t>({(resident + blocks - 1) / blocks, k_tiles,
                                      cluster ? int64_t{kMaxClusterSplits} : int64_t{kMaxSplits},
                                      std::max<int64_t>(1, k_tiles / std::max(options.min_tiles_per_split, 1))});
  while (splits > 1) {
    const int64_t per_split = (k_tiles + splits - 1) / splits;
    const int64_t used = (k_tiles + per_split - 1) / per_split;  // no empty trailing split
    if (cluster) {  // the partials stay in the cluster's shared memory
      if (used <= 1) break;
      plan.num_splits = static_cast<int>(used);
      plan.tiles_per_split = static_cast<int>(per_split);
      plan.cluster_combine = true;
      return plan;
    }
    const size_t bytes = FlashPartialFloats(static_cast<int>(used), num_heads, tq, head_dim) * sizeof(float);
    if (bytes <= max_scratch_bytes) {
      plan.num_splits = static_cast<int>(used);
      plan.tiles_per_split = static_cast<int>(per_split);
      plan.scratch_bytes = bytes;
      return plan;
    }
    splits /= 2;
  }
  return plan;
}

AttentionBatchPlan PlanAttentionBatch(const AttentionBatchProblem* problems, int count, int num_heads,
                                      int num_kv_heads, int head_dim, int num_sms, int min_tiles_per_split,
                                      bool cluster_combine) {
  AttentionBatchPlan plan;
  int64_t k_tiles = 1, blocks = 0;
  for (int i = 0; i < count; ++i) {
    k_tiles = std::max<int64_t>(k_tiles, (problems[i].tk + kFusedKeyTile - 1) / kFusedKeyTile);
    blocks += MqaAttentionBlocks(problems[i].tq, num_heads, num_kv_heads);
  }
  plan.tiles_per_split = static_cast<int>(k_tiles);
  const size_t smem = MqaAttentionSmemBytes(head_dim);
  if (!cluster_combine || count < 1 || blocks <= 0 || k_tiles <= 1 || num_sms <= 0 || smem == 0) return plan;
  // Resident blocks as PlanFusedAttention counts them: the splits fill the GPU once, no more. So the
  // split count rounds down: 16 robots' suffixes are 112 row blocks, and 3 splits (336 blocks of 4
  // tiles) ran as a full wave and a second of 72 blocks, 44 us per launch (ncu, H100, session 16);
  // 2 splits are 224 blocks of 6 tiles in one wave of the 264.
  const int64_t per_sm = std::clamp<int64_t>(static_cast<int64_t>(kSharedPerSm / (smem + kSharedReservedPerBlock)),
                                             1, kMaxBlocksPerSm);
  const int64_t resident = int64_t{num_sms} * per_sm;
  if (blocks >= resident) return plan;
  const int64_t splits = std::min<int64_t>({resident / blocks, k_tiles, int64_t{kMaxClusterSplits},
                                            std::max<int64_t>(1, k_tiles / std::max(min_tiles_per_split, 1))});
  if (splits <= 1) return plan;
  const int64_t per_split = (k_tiles + splits - 1) / splits;
  plan.num_splits = static_cast<int>((k_tiles + per_split - 1) / per_split);  // no empty trailing split
  plan.tiles_per_split = plan.num_splits > 1 ? static_cast<int>(per_split) : static_cast<int>(k_tiles);
  return plan;
}

template <typename T>
cudaError_t AttentionFused(const AttentionArgs<T>& args, const FusedAttentionPlan& plan, float* scratch,
                           cudaStream_t stream) {
  if (args.tq <= 0 || args.num_heads <= 0) return cudaSuccess;
  if (args.num_kv_heads <= 0 || args.num_heads % args.num_kv_heads != 0) return cudaErrorInvalidValue;
  if (plan.num_splits < 1 || plan.num_splits > kMaxSplits) return cudaErrorInvalidValue;
  cudaError_t launched = cudaSuccess;
  bool tensor_cores = false;
  if constexpr (std::is_same_v<T, bf16>) {
    tensor_cores = MqaTensorCoreAttention(args.tensor_cores && MqaOperandsAligned(args.q, args.k, args.v, args.out) &&
                                              MqaRowStridesAligned(args.q_row_stride, args.kv_row_stride),
                                          args.num_heads, args.num_kv_heads, args.head_dim);
  }
  // Only the tensor-core kernel merges its splits in a cluster (the plan was made for it).
  if (plan.cluster_combine && !tensor_cores) return cudaErrorInvalidValue;
  if constexpr (std::is_same_v<T, bf16>) {
    launched = tensor_cores ? LaunchMqaAttention(args, plan, scratch, stream) : Dispatch(args, plan, scratch, stream);
  } else {
    launched = Dispatch(args, plan, scratch, stream);
  }
  if (launched != cudaSuccess) return launched;
  if (plan.num_splits == 1 || plan.cluster_combine) return cudaSuccess;
  if (args.tq > INT32_MAX) return cudaErrorInvalidValue;
  const float* partial_o = scratch;
  const float* partial_ml =
      scratch + static_cast<size_t>(plan.num_splits) * args.num_heads * static_cast<size_t>(args.tq) * args.head_dim;
  const dim3 grid(static_cast<unsigned>(args.tq), static_cast<unsigned>(args.num_heads));
  FlashCombineKernel<T><<<grid, kCombineThreads, 0, stream>>>(partial_o, partial_ml, plan.num_splits,
                                                               args.num_heads, args.tq, args.head_dim, args.out);
  return cudaGetLastError();
}

cudaError_t InitFusedAttention() {
  int device = 0;
  if (cudaError_t e = cudaGetDevice(&device); e != cudaSuccess) return e;
  int optin = 0;
  if (cudaError_t e = cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, device);
      e != cudaSuccess) {
    return e;
  }
  if (FlashShape<256>::kSmemBytes > static_cast<size_t>(optin)) return cudaErrorInvalidValue;
  if (cudaError_t e = InitMqaAttention(); e != cudaSuccess) return e;
  for (cudaError_t e : {SetFlashSharedMemory<float, 16>(), SetFlashSharedMemory<bf16, 16>(),
                        SetFlashSharedMemory<float, 64>(), SetFlashSharedMemory<bf16, 64>(),
                        SetFlashSharedMemory<float, 72>(), SetFlashSharedMemory<bf16, 72>(),
                        SetFlashSharedMemory<float, 128>(), SetFlashSharedMemory<bf16, 128>(),
                        SetFlashSharedMemory<float, 256>(), SetFlashSharedMemory<bf16, 256>()}) {
    if (e != cudaSuccess) return e;
  }
  return cudaSuccess;
}

template cudaError_t AttentionFused<float>(const AttentionArgs<float>&, const FusedAttentionPlan&, float*,
                                           cudaStream_t);
template cudaError_t AttentionFused<bf16>(const AttentionArgs<bf16>&, const FusedAttentionPlan&, float*,
                                          cudaStream_t);

}  // namespace blurr::gpu
