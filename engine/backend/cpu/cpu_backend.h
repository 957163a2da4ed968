// The CPU reference backend: FP32 only; OpenBLAS sgemm for GEMMs, plain loops elsewhere.
// Every other backend is checked against this one.
//
// Beyond the Backend contract (backend.h), this backend:
//   * computes activations and weights in F32 only: a floating argument of another dtype is
//     InvalidArgument naming the op and the argument (copies convert any floating dtype);
//   * range-checks attention masks: mask.kv_len is required and every entry must lie in [0, Tk];
//   * gives an all-zero row for a Softmax row whose logits are all −inf;
//   * resizes images in float without rounding the interpolated pixels back to uint8, and keeps at
//     least one row / column when a very elongated image would round a side to 0 (PIL would fail);
//   * may use host scratch memory inside an op (attention scores, im2col patches); it is not counted
//     in MemoryStats, which counts exactly the bytes requested through AllocateStorage.
// Precision choices per op are listed in cpu_kernels.h. Ops are synchronous and stateless, so they
// may be called from several threads at once; Synchronize() is a no-op.
#pragma once

#include <memory>

#include "absl/status/statusor.h"
#include "engine/backend/backend.h"

namespace blurr {

absl::StatusOr<std::unique_ptr<Backend>> CreateCpuBackend();

}  // namespace blurr
