// CreateBackend. The CUDA backend lives in the module libblurr_cuda_backend.so
// (cuda/cuda_backend_module.h says why), opened here on the first CUDA request and never closed
// (its storages may outlive every backend). It is found, in order, at $BLURR_CUDA_BACKEND_MODULE,
// next to the running executable, in ../lib (and ../lib/blurr) beside it, and at its build-tree
// path.
#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/backend/cpu/cpu_backend.h"
#if defined(BLURR_HAVE_CUDA)
#include <dlfcn.h>
#include <unistd.h>

#include <climits>
#include <cstdlib>
#include <string>
#include <vector>

#include "engine/backend/cuda/cuda_backend_module.h"
#include "engine/core/logging.h"
#include "engine/core/module_path.h"
#endif

namespace blurr {
namespace {

#if defined(BLURR_HAVE_CUDA)
constexpr char kCudaModuleName[] = "libblurr_cuda_backend.so";

struct CudaModule {
  const cuda_internal::CudaBackendModuleApi* api = nullptr;
  std::string error;  // why it could not be loaded
};

const CudaModule& LoadCudaModule() {
  static const CudaModule* module = [] {
    auto* m = new CudaModule();
#ifdef BLURR_CUDA_BACKEND_MODULE_PATH
    const char* build_tree_path = BLURR_CUDA_BACKEND_MODULE_PATH;
#else
    const char* build_tree_path = nullptr;
#endif
    const std::vector<std::string> candidates =
        ModuleSearchPaths("BLURR_CUDA_BACKEND_MODULE", kCudaModuleName, build_tree_path);
    for (const std::string& path : candidates) {
      if (access(path.c_str(), R_OK) != 0) continue;
      void* handle = dlopen(path.c_str(), RTLD_NOW | RTLD_LOCAL);
      if (handle == nullptr) {
        const char* why = dlerror();
        m->error = absl::StrCat("cannot load the CUDA backend module ", path, ": ",
                                why != nullptr ? why : "unknown error");
        continue;
      }
      using Entry = const cuda_internal::CudaBackendModuleApi* (*)();
      auto entry = reinterpret_cast<Entry>(dlsym(handle, cuda_internal::kCudaBackendModuleEntry));
      const cuda_internal::CudaBackendModuleApi* api = entry != nullptr ? entry() : nullptr;
      if (api == nullptr || api->abi != cuda_internal::kCudaBackendModuleAbi) {
        m->error = absl::StrCat(path, " is not a matching ", kCudaModuleName, " (rebuild it with this binary)");
        continue;
      }
      m->api = api;
      m->error.clear();
      return m;
    }
    if (m->error.empty()) {
      std::string tried;
      for (const std::string& path : candidates) absl::StrAppend(&tried, tried.empty() ? "" : ", ", path);
      m->error = absl::StrCat("the CUDA backend module ", kCudaModuleName, " was not found (tried ", tried,
                              "; set BLURR_CUDA_BACKEND_MODULE to its path)");
    }
    return m;
  }();
  return *module;
}
#endif

}  // namespace

absl::StatusOr<std::unique_ptr<Backend>> CreateBackend(Device device, DType activation_dtype) {
  switch (device.type) {
    case DeviceType::kCpu:
      if (activation_dtype != DType::kF32) {
        return absl::InvalidArgumentError(absl::StrCat("the CPU reference backend runs f32 only, not ",
                                                       DTypeName(activation_dtype)));
      }
      return CreateCpuBackend();
    case DeviceType::kCuda: {
#ifdef BLURR_HAVE_CUDA
      const CudaModule& module = LoadCudaModule();
      if (module.api == nullptr) return absl::UnavailableError(module.error);
      return module.api->create(device.index, activation_dtype, MinLogLevel());
#else
      return absl::UnimplementedError(absl::StrCat(
          "device ", device.ToString(), " requested but this build has no CUDA backend (configure with nvcc "
          "available, BLURR_ENABLE_CUDA=ON)"));
#endif
    }
  }
  return absl::InvalidArgumentError("unknown device type");
}

}  // namespace blurr
