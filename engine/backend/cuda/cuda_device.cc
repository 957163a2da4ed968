#include "engine/backend/cuda/cuda_device.h"

#include <cstdint>
#include <limits>
#include <utility>

#include "absl/strings/str_cat.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"

namespace blurr::cuda_internal {

absl::Status CudaStatus(cudaError_t error, absl::string_view what) {
  if (error == cudaSuccess) return absl::OkStatus();
  return absl::InternalError(
      absl::StrCat(what, ": ", cudaGetErrorName(error), ": ", cudaGetErrorString(error)));
}

bool IsStickyError(cudaError_t error) {
  switch (error) {
    case cudaErrorIllegalAddress:
    case cudaErrorLaunchFailure:
    case cudaErrorLaunchTimeout:
    case cudaErrorHardwareStackError:
    case cudaErrorIllegalInstruction:
    case cudaErrorMisalignedAddress:
    case cudaErrorInvalidAddressSpace:
    case cudaErrorInvalidPc:
    case cudaErrorAssert:
    case cudaErrorECCUncorrectable:
    case cudaErrorNvlinkUncorrectable:
    case cudaErrorContextIsDestroyed:
    case cudaErrorDevicesUnavailable:
    case cudaErrorCudartUnloading:
    case cudaErrorExternalDevice:
    case cudaErrorUnknown:
      return true;
    default:
      return false;
  }
}

ScopedDevice::ScopedDevice(int device) {
  int current = -1;
  if (cudaGetDevice(&current) != cudaSuccess) {
    (void)cudaGetLastError();
    current = -1;
  }
  if (current != device) {
    if (cudaSetDevice(device) == cudaSuccess) previous_ = current;
    else (void)cudaGetLastError();  // the next call on the device reports the problem
  }
}

ScopedDevice::~ScopedDevice() {
  if (previous_ >= 0) (void)cudaSetDevice(previous_);
}

absl::StatusOr<std::shared_ptr<DeviceContext>> DeviceContext::Create(int device) {
  ScopedDevice scoped(device);
  std::shared_ptr<DeviceContext> context(new DeviceContext(device));
  const std::string where = absl::StrCat("cuda:", device);
  if (cudaError_t e = cudaStreamCreateWithFlags(&context->stream_, cudaStreamNonBlocking); e != cudaSuccess) {
    context->stream_ = nullptr;
    return CudaStatus(e, absl::StrCat("cudaStreamCreateWithFlags (", where, ")"));
  }
  cudaMemPoolProps props = {};
  props.allocType = cudaMemAllocationTypePinned;
  props.handleTypes = cudaMemHandleTypeNone;
  props.location.type = cudaMemLocationTypeDevice;
  props.location.id = device;
  if (cudaError_t e = cudaMemPoolCreate(&context->pool_, &props); e != cudaSuccess) {
    context->pool_ = nullptr;
    return CudaStatus(e, absl::StrCat("cudaMemPoolCreate (", where, ")"));
  }
  // Keep freed memory in the pool instead of returning it to the driver at each synchronization.
  uint64_t threshold = std::numeric_limits<uint64_t>::max();
  if (cudaError_t e = cudaMemPoolSetAttribute(context->pool_, cudaMemPoolAttrReleaseThreshold, &threshold);
      e != cudaSuccess) {
    return CudaStatus(e, absl::StrCat("cudaMemPoolSetAttribute(ReleaseThreshold) (", where, ")"));
  }
  return context;
}

DeviceContext::~DeviceContext() {
  ScopedDevice scoped(device_);
  if (stream_ != nullptr) {
    cudaStreamCaptureStatus status = cudaStreamCaptureStatusNone;
    if (cudaStreamIsCapturing(stream_, &status) == cudaSuccess && status != cudaStreamCaptureStatusNone) {
      cudaGraph_t graph = nullptr;
      if (cudaStreamEndCapture(stream_, &graph) == cudaSuccess && graph != nullptr) (void)cudaGraphDestroy(graph);
    }
    for (void* ptr : deferred_frees_) (void)cudaFreeAsync(ptr, stream_);
    deferred_frees_.clear();
    if (cudaError_t e = cudaStreamSynchronize(stream_); e != cudaSuccess && e != cudaErrorCudartUnloading) {
      BLURR_LOG(ERROR) << "cuda:" << device_ << ": synchronizing before teardown: " << cudaGetErrorName(e);
    }
    (void)cudaStreamDestroy(stream_);
  }
  // Memory still allocated from the pool is released with it (cudaMemPoolDestroy defers until the
  // outstanding allocations are freed, which by now they are: every storage holds this context).
  if (pool_ != nullptr) (void)cudaMemPoolDestroy(pool_);
  (void)cudaGetLastError();
}

absl::Status DeviceContext::Check(cudaError_t error, absl::string_view what) {
  if (error == cudaSuccess) return absl::OkStatus();
  if (IsStickyError(error)) {
    int expected = cudaSuccess;
    sticky_error_.compare_exchange_strong(expected, static_cast<int>(error));
  } else {
    (void)cudaGetLastError();  // clear a non-sticky error so it is not reported again by the next call
  }
  return CudaStatus(error, absl::StrCat(what, " (cuda:", device_, ")"));
}

absl::Status DeviceContext::Poisoned() const {
  const auto error = static_cast<cudaError_t>(sticky_error_.load());
  if (error == cudaSuccess) return absl::OkStatus();
  return absl::InternalError(absl::StrCat("cuda:", device_, " is unusable after an earlier failure: ",
                                          cudaGetErrorName(error), ": ", cudaGetErrorString(error),
                                          " (a sticky CUDA error poisons the context; restart the process)"));
}

absl::StatusOr<void*> DeviceContext::Allocate(size_t bytes, bool counted) {
  void* ptr = nullptr;
  if (bytes > 0) {
    const cudaError_t e = cudaMallocFromPoolAsync(&ptr, bytes, pool_, stream_);
    if (e == cudaErrorMemoryAllocation) {
      (void)cudaGetLastError();
      return absl::ResourceExhaustedError(absl::StrCat("cuda:", device_, ": out of device memory allocating ",
                                                       bytes, " bytes (", current_bytes(),
                                                       " bytes live through this backend)"));
    }
    BLURR_RETURN_IF_ERROR(Check(e, absl::StrCat("cudaMallocFromPoolAsync(", bytes, " bytes)")));
  }
  if (counted) {
    const size_t now = current_bytes_.fetch_add(bytes, std::memory_order_relaxed) + bytes;
    size_t peak = peak_bytes_.load(std::memory_order_relaxed);
    while (peak < now && !peak_bytes_.compare_exchange_weak(peak, now, std::memory_order_relaxed)) {
    }
  }
  return ptr;
}

void DeviceContext::Free(void* ptr, size_t bytes, bool counted) {
  if (counted) current_bytes_.fetch_sub(bytes, std::memory_order_relaxed);
  if (ptr == nullptr) return;
  std::lock_guard<std::mutex> lock(mu_);
  if (capturing_) {
    deferred_frees_.push_back(ptr);
    return;
  }
  FreeLocked(ptr);
}

void DeviceContext::FreeLocked(void* ptr) {
  ScopedDevice scoped(device_);
  if (cudaError_t e = cudaFreeAsync(ptr, stream_); e != cudaSuccess) {
    if (IsStickyError(e)) {
      int expected = cudaSuccess;
      sticky_error_.compare_exchange_strong(expected, static_cast<int>(e));
    } else {
      (void)cudaGetLastError();
    }
    if (e != cudaErrorCudartUnloading) {
      BLURR_LOG(ERROR) << "cuda:" << device_ << ": cudaFreeAsync: " << cudaGetErrorName(e) << ": "
                       << cudaGetErrorString(e);
    }
  }
}

void DeviceContext::SetCapturing(bool capturing) {
  std::lock_guard<std::mutex> lock(mu_);
  capturing_ = capturing;
  if (capturing_) return;
  for (void* ptr : deferred_frees_) FreeLocked(ptr);
  deferred_frees_.clear();
}

bool DeviceContext::capturing() const {
  std::lock_guard<std::mutex> lock(mu_);
  return capturing_;
}

DeviceStorage::DeviceStorage(std::shared_ptr<DeviceContext> context, void* data, size_t bytes, bool counted)
    : Storage(data, bytes, Device::Cuda(context->device())), context_(std::move(context)), counted_(counted) {}

DeviceStorage::~DeviceStorage() { context_->Free(data(), bytes(), counted_); }

absl::StatusOr<std::shared_ptr<DeviceStorage>> AllocateDeviceStorage(const std::shared_ptr<DeviceContext>& context,
                                                                     size_t bytes, bool counted, bool zero) {
  BLURR_ASSIGN_OR_RETURN(void* ptr, context->Allocate(bytes, counted));
  // From here the storage owns the block (and its share of the counters).
  auto storage = std::make_shared<DeviceStorage>(context, ptr, bytes, counted);
  if (zero && bytes > 0) {
    BLURR_RETURN_IF_ERROR(
        context->Check(cudaMemsetAsync(ptr, 0, bytes, context->stream()), "cudaMemsetAsync (zero-fill)"));
  }
  return storage;
}

}  // namespace blurr::cuda_internal
