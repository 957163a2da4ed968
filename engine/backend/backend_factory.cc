#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/backend/cpu/cpu_backend.h"
#if defined(BLURR_HAVE_CUDA)
#include "engine/backend/cuda/cuda_backend.h"
#endif

namespace blurr {

absl::StatusOr<std::unique_ptr<Backend>> CreateBackend(Device device, DType activation_dtype) {
  switch (device.type) {
    case DeviceType::kCpu:
      if (activation_dtype != DType::kF32) {
        return absl::InvalidArgumentError(absl::StrCat("the CPU reference backend runs f32 only, not ",
                                                       DTypeName(activation_dtype)));
      }
      return CreateCpuBackend();
    case DeviceType::kCuda:
#ifdef BLURR_HAVE_CUDA
      return CreateCudaBackend(device.index, activation_dtype);
#else
      return absl::UnimplementedError(absl::StrCat(
          "device ", device.ToString(), " requested but this build has no CUDA backend (configure with nvcc "
          "available, BLURR_ENABLE_CUDA=ON)"));
#endif
  }
  return absl::InvalidArgumentError("unknown device type");
}

}  // namespace blurr
