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

// Enqueues a kernel of `blocks` blocks of 256 threads that reads `bytes` (a multiple of 16) from
// `src` in 16-byte streaming loads, four in flight per thread, and keeps nothing but a word per block
// in `out` (written only on an impossible checksum, so the loads stay live): how fast a kernel
// that only streams weights can read that many bytes. With `dependent`, it is a programmatic
// dependent launch that issues its loads before waiting for its predecessor (weights do not depend
// on it), the most that overlapping a GEMM's weight stream with the kernel before it could give.
cudaError_t LaunchRead(const void* src, size_t bytes, int blocks, unsigned* out, bool dependent, cudaStream_t stream);

}  // namespace blurr::launch_bench
