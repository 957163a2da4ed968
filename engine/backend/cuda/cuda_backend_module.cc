// libblurr_cuda_backend.so: CreateCudaBackend behind the table of cuda_backend_module.h (which says
// why the CUDA backend is a module).
#include "engine/backend/cuda/cuda_backend_module.h"

#include "engine/backend/cuda/cuda_backend.h"

namespace blurr::cuda_internal {
namespace {

const CudaBackendModuleApi kApi = {
    kCudaBackendModuleAbi,
    [](int device_index, DType activation_dtype, LogLevel min_log_level) {
      SetMinLogLevel(min_log_level);
      return CreateCudaBackend(device_index, activation_dtype);
    },
};

}  // namespace
}  // namespace blurr::cuda_internal

extern "C" __attribute__((visibility("default"))) const blurr::cuda_internal::CudaBackendModuleApi*
blurr_cuda_backend_module() {
  return &blurr::cuda_internal::kApi;
}
