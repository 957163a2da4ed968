// The kernels of blurr-launch-bench (launch_bench.cc): plain CUDA in launch_kernels.cu, launched
// through this header so the benchmark's host code can use absl (C++20) while nvcc compiles
// C++17, as the backend's kernels do.
#pragma once

#include <cuda_runtime.h>

namespace blurr::launch_bench {

enum class Kind {
  kEmpty,     // 1 block of 32 threads that does nothing
  kGrid,      // `blocks` blocks of 128 threads, each block writing one word of `out`
  kGridPdl,   // kGrid with programmatic dependent launch (trigger at entry, wait before the write)
  kGridSpin,  // kGrid whose blocks first spin `spin_ns` on the global timer
};

// Enqueues one launch of `kind` on `stream` (capturable); returns the launch's error.
cudaError_t Launch(Kind kind, int blocks, unsigned* out, unsigned long long spin_ns, cudaStream_t stream);

}  // namespace blurr::launch_bench
