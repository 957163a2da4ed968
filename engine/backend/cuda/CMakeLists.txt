# blurr_backend_cuda: the CUDA backend (issue 4). Host code (.cc) holds the Backend class, the
# device context and the cuBLASLt plan cache and may use absl; kernels (.cu) are plain CUDA with
# no framework headers, one file per op family and one per fused-attention head dim so that nvcc
# runs stay small (CI compiles sm_90a only, on 2 cores).
add_library(blurr_backend_cuda
  cuda_backend.cc
  cuda_device.cc
  lt_gemm.cc
  kernels/attention_fused.cu
  kernels/attention_fused_hd16.cu
  kernels/attention_fused_hd64.cu
  kernels/attention_fused_hd72.cu
  kernels/attention_fused_hd128.cu
  kernels/attention_fused_hd256.cu
  kernels/attention_mqa_tc.cu
  kernels/attention_naive.cu
  kernels/elementwise.cu
  kernels/gemm_fallback.cu
  kernels/image.cu
  kernels/norm.cu
  kernels/rope.cu
  kernels/softmax.cu
  kernels/time_embedding.cu
)
target_link_libraries(blurr_backend_cuda
  PUBLIC blurr_backend
  PRIVATE CUDA::cudart CUDA::cublasLt absl::flat_hash_map absl::hash absl::status absl::statusor absl::str_format absl::strings)
set_target_properties(blurr_backend_cuda PROPERTIES
  CUDA_STANDARD 17
  CUDA_STANDARD_REQUIRED ON
  POSITION_INDEPENDENT_CODE ON)
# Line info for profilers and sanitizers (no effect on the generated code). Never --use_fast_math:
# the kernels rely on accurate expf / tanhf to match the CPU reference.
target_compile_options(blurr_backend_cuda PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:-lineinfo -Xcompiler=-Wall>)
if(BLURR_WERROR)
  target_compile_options(blurr_backend_cuda PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--Werror=all-warnings>)
endif()
blurr_target_warnings(blurr_backend_cuda)

# libblurr_cuda_backend.so: the CUDA backend as a module, the only binary besides tests/gpu (and
# blurr-bench's timer: cudart) that is linked to the CUDA libraries. backend_factory.cc opens it
# (dlopen) on the first CUDA request, so the CUDA libraries' thread-local storage never lands in a
# server's static TLS block, which every thread's stack must hold (cuda_backend_module.h says why
# that matters). The static BLURR libraries linked in stay private (--exclude-libs); the module
# exports one C entry point.
add_library(blurr_cuda_backend_module MODULE cuda_backend_module.cc)
target_link_libraries(blurr_cuda_backend_module PRIVATE blurr_backend_cuda)
target_link_options(blurr_cuda_backend_module PRIVATE LINKER:--exclude-libs,ALL LINKER:--no-undefined)
set_target_properties(blurr_cuda_backend_module PROPERTIES
  OUTPUT_NAME blurr_cuda_backend
  CXX_VISIBILITY_PRESET hidden
  VISIBILITY_INLINES_HIDDEN ON)
blurr_target_warnings(blurr_cuda_backend_module)
