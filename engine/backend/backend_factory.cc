#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/backend/cpu/cpu_backend.h"
#ifdef BLURR_HAVE_CUDA
#include "engine/backend/cuda/cuda_backend.h"
#endif

namespace blurr {

absl::StatusOr<std::unique_ptr<Backend>> CreateBackend(Device device) {
  switch (device.type) {
    case DeviceType::kCpu:
      return CreateCpuBackend();
    case DeviceType::kCuda:
#ifdef BLURR_HAVE_CUDA
      return CreateCudaBackend(device.index);
#else
      return absl::UnimplementedError(absl::StrCat(
          "device ", device.ToString(), " requested but this build has no CUDA backend (configure with nvcc "
          "available, BLURR_ENABLE_CUDA=ON)"));
#endif
  }
  return absl::InvalidArgumentError("unknown device type");
}

}  // namespace blurr
