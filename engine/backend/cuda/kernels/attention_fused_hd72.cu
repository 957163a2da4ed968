// Instantiations of the fused attention kernel for head dim 72 (f32 and bf16). One head dim per
// file keeps each nvcc invocation small (CI builds on 2 cores).
#include "engine/backend/cuda/kernels/attention_fused.cuh"

namespace blurr::gpu {

BLURR_INSTANTIATE_FLASH(72)

}  // namespace blurr::gpu
