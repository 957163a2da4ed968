// Device state of the CUDA backend that must outlive the backend object itself: the stream, the
// memory pool, the byte counters and the capture flag, shared (std::shared_ptr) by the backend,
// every Storage it allocated and every graph it captured. Whichever goes last releases the stream
// and the pool, so a tensor may outlive its backend (as with the CPU backend).
//
// Memory: a private cudaMemPool on the device with an unlimited release threshold, so freed
// blocks stay in the pool and repeated small allocations (the per-Act image upload, episode
// tensors) are cheap; allocation and free are stream-ordered on the backend's stream, so a block
// freed while kernels still read it is reused only after them. Frees requested while the stream is
// being captured into a graph are deferred until the capture ends (a free enqueued then would be
// recorded into the graph).
//
// Errors: every CUDA return code goes through Check(), which turns it into INTERNAL naming the call
// and the CUDA error, and remembers a sticky error (illegal address, launch failure, ...): such an
// error poisons the CUDA context, and every later op reports it instead of pretending to run.
#pragma once

#include <cuda_runtime.h>

#include <atomic>
#include <cstddef>
#include <memory>
#include <mutex>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/core/tensor.h"

namespace blurr::cuda_internal {

// INTERNAL "<what>: <cudaErrorName>: <description>" (OK for cudaSuccess).
absl::Status CudaStatus(cudaError_t error, absl::string_view what);
// Whether `error` leaves the CUDA context unusable (every later call fails with it).
bool IsStickyError(cudaError_t error);

// Makes `device` current for a scope and restores the previous device after.
class ScopedDevice {
 public:
  explicit ScopedDevice(int device);
  ~ScopedDevice();
  ScopedDevice(const ScopedDevice&) = delete;
  ScopedDevice& operator=(const ScopedDevice&) = delete;

 private:
  int previous_ = -1;
};

class DeviceContext {
 public:
  // Creates the stream (non-blocking) and the memory pool on `device`.
  static absl::StatusOr<std::shared_ptr<DeviceContext>> Create(int device);
  ~DeviceContext();
  DeviceContext(const DeviceContext&) = delete;
  DeviceContext& operator=(const DeviceContext&) = delete;

  int device() const { return device_; }
  cudaStream_t stream() const { return stream_; }

  // Converts `error` to a Status (see CudaStatus), recording it when sticky.
  absl::Status Check(cudaError_t error, absl::string_view what);
  // OK, or the sticky error that poisoned the context.
  absl::Status Poisoned() const;

  // Stream-ordered allocation from the pool (not zeroed). `counted` bytes show in the counters.
  // Out of memory is RESOURCE_EXHAUSTED. The device must be current.
  absl::StatusOr<void*> Allocate(size_t bytes, bool counted);
  // Stream-ordered free (any thread; the device need not be current). Deferred while capturing.
  void Free(void* ptr, size_t bytes, bool counted);

  // Capture bookkeeping: BeginCapture sets it before cudaStreamBeginCapture; EndCapture clears it
  // after cudaStreamEndCapture and releases the deferred frees.
  void SetCapturing(bool capturing);
  bool capturing() const;

  size_t current_bytes() const { return current_bytes_.load(std::memory_order_relaxed); }
  size_t peak_bytes() const { return peak_bytes_.load(std::memory_order_relaxed); }

 private:
  explicit DeviceContext(int device) : device_(device) {}
  void FreeLocked(void* ptr);

  const int device_;
  cudaStream_t stream_ = nullptr;
  cudaMemPool_t pool_ = nullptr;
  std::atomic<size_t> current_bytes_{0};
  std::atomic<size_t> peak_bytes_{0};
  std::atomic<int> sticky_error_{cudaSuccess};
  mutable std::mutex mu_;  // guards capturing_ and deferred_frees_, and orders frees with capture
  bool capturing_ = false;
  std::vector<void*> deferred_frees_;
};

// A block of pool memory. Tensors get counted storages; the backend's own buffers (cuBLASLt
// workspace, op scratch) are uncounted.
class DeviceStorage final : public Storage {
 public:
  DeviceStorage(std::shared_ptr<DeviceContext> context, void* data, size_t bytes, bool counted);
  ~DeviceStorage() override;

 private:
  std::shared_ptr<DeviceContext> context_;
  bool counted_;
};

// Allocates `bytes` (0 is allowed: a storage with no memory), zero-filled on the stream when
// `zero`. The device must be current and the stream not capturing.
absl::StatusOr<std::shared_ptr<DeviceStorage>> AllocateDeviceStorage(const std::shared_ptr<DeviceContext>& context,
                                                                     size_t bytes, bool counted, bool zero);

}  // namespace blurr::cuda_internal
