// The CPU reference backend: FP32 only; OpenBLAS sgemm for GEMMs, plain loops elsewhere.
// Every other backend is checked against this one.
#pragma once

#include <memory>

#include "absl/status/statusor.h"
#include "engine/backend/backend.h"

namespace blurr {

absl::StatusOr<std::unique_ptr<Backend>> CreateCpuBackend();

}  // namespace blurr
