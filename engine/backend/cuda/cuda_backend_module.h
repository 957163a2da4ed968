// The interface of libblurr_cuda_backend.so, the CUDA backend as a module that
// backend_factory.cc opens at run time (dlopen) the first time a CUDA device is asked for.
//
// Why a module: libcublasLt.so.13 carries ~92 KiB of thread-local storage and libcudart.so.13
// another 4 KiB aligned to a page. A library a binary is linked against (DT_NEEDED) gets its TLS in
// the static TLS block, which glibc carves out of the stack of every thread the process creates;
// pthread_create refuses (EINVAL) a thread whose requested stack is smaller than that block plus
// its guard. civetweb (Debian 1.15, under prometheus-cpp's Exposer) starts its threads with a fixed
// 100 KiB stack (USE_STACK_SIZE=102400), so a blurr-server linked to cuBLASLt needed 192 KiB per
// thread, mg_start2 failed ("Cannot create threads: error 22") and the metrics endpoint never came
// up ("null context when constructing CivetServer"). Libraries loaded by dlopen use dynamic TLS
// (both CUDA libraries use the general-dynamic model only), which costs no thread any stack, so
// only binaries that actually open a CUDA backend load them, and they do it without growing the
// static TLS block. Besides this module only tests/gpu and blurr-bench (its timer: cudart) link
// the CUDA libraries; blurr-server and anything else that may start threads with a small fixed
// stack must not.
//
// Module and loader are built together from one tree (the loader looks for the build-tree path
// last, backend_factory.cc): C++ types (absl::StatusOr, std::unique_ptr<Backend>) cross the
// boundary, with one libstdc++ and one set of Abseil shared libraries serving both sides. The
// module keeps private (hidden) copies of blurr_core and blurr_backend; the only state they hold
// is the log level, which the loader passes on every create.
#pragma once

#include <memory>

#include "absl/status/statusor.h"
#include "engine/backend/backend.h"
#include "engine/core/dtype.h"
#include "engine/core/logging.h"

namespace blurr::cuda_internal {

// Bump whenever CudaBackendModuleApi or anything passed through it (Backend, Tensor, ...) changes.
constexpr int kCudaBackendModuleAbi = 1;
constexpr char kCudaBackendModuleEntry[] = "blurr_cuda_backend_module";

struct CudaBackendModuleApi {
  int abi;
  // CreateCudaBackend (cuda_backend.h), after setting the module's log level to `min_log_level`.
  absl::StatusOr<std::unique_ptr<Backend>> (*create)(int device_index, DType activation_dtype,
                                                     LogLevel min_log_level);
};

}  // namespace blurr::cuda_internal

// Exported by the module (its only exported symbol).
extern "C" const blurr::cuda_internal::CudaBackendModuleApi* blurr_cuda_backend_module();
