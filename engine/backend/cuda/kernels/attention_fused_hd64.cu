// Instantiations of the fused attention kernel for head dim 64 (f32 and bf16). One head dim per
// file keeps each nvcc invocation small (CI builds on 2 cores).
#include "engine/backend/cuda/kernels/attention_fused.cuh"

namespace blurr::gpu {

BLURR_INSTANTIATE_FLASH(64)

}  // namespace blurr::gpu
