// ActTimer: times one synchronous call (an Act) for blurr-bench.
//
// On a CUDA device, when the benchmark is built with the CUDA runtime, two CUDA events are recorded
// on the legacy default stream around the call and the elapsed time between them is read. An Act
// ends by copying its chunk to the host (it waits for its stream), so the end event is recorded
// after every kernel of the Act has finished, and the start event completes at once on an idle
// device: the span covers all of the Act's device work, measured by the GPU's clock. Elsewhere
// (the CPU backend, or a build without the CUDA runtime) the host's steady clock is used.
//
// Also: the card's name and the device memory in use (cudaMemGetInfo), when available.
#pragma once

#include <cstddef>
#include <memory>
#include <optional>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "engine/core/tensor.h"

namespace blurr::bench {

class ActTimer {
 public:
  virtual ~ActTimer() = default;
  // CUDA events for a CUDA device when available, otherwise the host clock.
  static absl::StatusOr<std::unique_ptr<ActTimer>> Create(Device device);

  virtual absl::Status Start() = 0;
  // Seconds since Start().
  virtual absl::StatusOr<double> Stop() = 0;
  // "cuda_events" or "host_clock".
  virtual const char* kind() const = 0;
};

// The card's name from the CUDA runtime ("NVIDIA H100 80GB HBM3"); nullopt on the CPU or without
// the CUDA runtime.
std::optional<std::string> CudaDeviceName(Device device);

// Bytes of device memory in use on the card (total − free, every process's), or nullopt.
std::optional<size_t> CudaDeviceMemoryUsed(Device device);

}  // namespace blurr::bench
