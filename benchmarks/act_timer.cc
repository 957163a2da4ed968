#include "benchmarks/act_timer.h"

#include <chrono>

#include "absl/strings/str_cat.h"

#if defined(BLURR_BENCH_HAVE_CUDART)
#include <cuda_runtime.h>
#endif

namespace blurr::bench {
namespace {

class HostTimer final : public ActTimer {
 public:
  absl::Status Start() override {
    start_ = std::chrono::steady_clock::now();
    return absl::OkStatus();
  }
  absl::StatusOr<double> Stop() override {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
  }
  const char* kind() const override { return "host_clock"; }

 private:
  std::chrono::steady_clock::time_point start_;
};

#if defined(BLURR_BENCH_HAVE_CUDART)
absl::Status CudaCheck(cudaError_t e, const char* what) {
  if (e == cudaSuccess) return absl::OkStatus();
  return absl::InternalError(absl::StrCat(what, ": ", cudaGetErrorName(e), " (", cudaGetErrorString(e), ")"));
}

class CudaEventTimer final : public ActTimer {
 public:
  static absl::StatusOr<std::unique_ptr<ActTimer>> Create(int index) {
    if (absl::Status s = CudaCheck(cudaSetDevice(index), "cudaSetDevice"); !s.ok()) return s;
    auto t = std::unique_ptr<CudaEventTimer>(new CudaEventTimer(index));
    if (absl::Status s = CudaCheck(cudaEventCreate(&t->start_), "cudaEventCreate"); !s.ok()) return s;
    if (absl::Status s = CudaCheck(cudaEventCreate(&t->stop_), "cudaEventCreate"); !s.ok()) return s;
    return std::unique_ptr<ActTimer>(std::move(t));
  }
  ~CudaEventTimer() override {
    if (start_ != nullptr) cudaEventDestroy(start_);
    if (stop_ != nullptr) cudaEventDestroy(stop_);
  }
  absl::Status Start() override {
    if (absl::Status s = CudaCheck(cudaSetDevice(index_), "cudaSetDevice"); !s.ok()) return s;
    return CudaCheck(cudaEventRecord(start_, nullptr), "cudaEventRecord");
  }
  absl::StatusOr<double> Stop() override {
    if (absl::Status s = CudaCheck(cudaSetDevice(index_), "cudaSetDevice"); !s.ok()) return s;
    if (absl::Status s = CudaCheck(cudaEventRecord(stop_, nullptr), "cudaEventRecord"); !s.ok()) return s;
    if (absl::Status s = CudaCheck(cudaEventSynchronize(stop_), "cudaEventSynchronize"); !s.ok()) return s;
    float ms = 0;
    if (absl::Status s = CudaCheck(cudaEventElapsedTime(&ms, start_, stop_), "cudaEventElapsedTime"); !s.ok()) {
      return s;
    }
    return ms / 1e3;
  }
  const char* kind() const override { return "cuda_events"; }

 private:
  explicit CudaEventTimer(int index) : index_(index) {}
  int index_;
  cudaEvent_t start_ = nullptr;
  cudaEvent_t stop_ = nullptr;
};
#endif

}  // namespace

absl::StatusOr<std::unique_ptr<ActTimer>> ActTimer::Create(Device device) {
#if defined(BLURR_BENCH_HAVE_CUDART)
  if (device.type == DeviceType::kCuda) return CudaEventTimer::Create(device.index);
#endif
  (void)device;
  return std::unique_ptr<ActTimer>(new HostTimer());
}

std::optional<std::string> CudaDeviceName(Device device) {
#if defined(BLURR_BENCH_HAVE_CUDART)
  if (device.type == DeviceType::kCuda) {
    cudaDeviceProp prop{};
    if (cudaGetDeviceProperties(&prop, device.index) == cudaSuccess) return std::string(prop.name);
    (void)cudaGetLastError();
  }
#endif
  (void)device;
  return std::nullopt;
}

std::optional<size_t> CudaDeviceMemoryUsed(Device device) {
#if defined(BLURR_BENCH_HAVE_CUDART)
  if (device.type == DeviceType::kCuda && cudaSetDevice(device.index) == cudaSuccess) {
    size_t free_bytes = 0, total_bytes = 0;
    if (cudaMemGetInfo(&free_bytes, &total_bytes) == cudaSuccess) return total_bytes - free_bytes;
    (void)cudaGetLastError();
  }
#endif
  (void)device;
  return std::nullopt;
}

}  // namespace blurr::bench
