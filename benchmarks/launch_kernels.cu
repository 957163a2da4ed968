#include "benchmarks/launch_kernels.h"

namespace blurr::launch_bench {
namespace {

__global__ void EmptyKernel() {}

__global__ void GridKernel(unsigned* out) {
  if (threadIdx.x == 0) out[blockIdx.x] += 1u;
}

__global__ void GridPdlKernel(unsigned* out) {
  asm volatile("griddepcontrol.launch_dependents;");
  asm volatile("griddepcontrol.wait;" ::: "memory");
  if (threadIdx.x == 0) out[blockIdx.x] += 1u;
}

__device__ __forceinline__ unsigned long long GlobalNs() {
  unsigned long long t;
  asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
  return t;
}

__global__ void GridSpinKernel(unsigned* out, unsigned long long spin_ns) {
  const unsigned long long t0 = GlobalNs();
  while (GlobalNs() - t0 < spin_ns) {
  }
  if (threadIdx.x == 0) out[blockIdx.x] += 1u;
}

// Streams n16 16-byte words of src: each thread four loads in flight per step, XOR-folded.
__global__ void __launch_bounds__(256) ReadKernel(const uint4* __restrict__ src, size_t n16, unsigned* out,
                                                  bool dependent) {
  if (dependent) asm volatile("griddepcontrol.launch_dependents;");
  const size_t stride = static_cast<size_t>(gridDim.x) * blockDim.x;
  size_t i = static_cast<size_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  unsigned acc = 0;
  for (; i + 3 * stride < n16; i += 4 * stride) {
    const uint4 a = __ldcs(src + i);
    const uint4 b = __ldcs(src + i + stride);
    const uint4 c = __ldcs(src + i + 2 * stride);
    const uint4 d = __ldcs(src + i + 3 * stride);
    acc ^= a.x ^ a.y ^ a.z ^ a.w ^ b.x ^ b.y ^ b.z ^ b.w ^ c.x ^ c.y ^ c.z ^ c.w ^ d.x ^ d.y ^ d.z ^ d.w;
  }
  for (; i < n16; i += stride) {
    const uint4 a = __ldcs(src + i);
    acc ^= a.x ^ a.y ^ a.z ^ a.w;
  }
  // The predecessor's writes (none here) would be visible after this: the reads above overlapped it.
  if (dependent) asm volatile("griddepcontrol.wait;" ::: "memory");
  if (acc == 0x9e3779b9u) out[blockIdx.x] = acc;
}

// `kernel` on `blocks` x `threads` as a programmatic dependent launch (it may start before the
// kernel ahead of it in the stream ends; griddepcontrol.wait in it waits for that kernel).
template <typename... Params, typename... Args>
cudaError_t LaunchDependent(void (*kernel)(Params...), int blocks, int threads, cudaStream_t stream, Args... args) {
  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(static_cast<unsigned>(blocks));
  config.blockDim = dim3(static_cast<unsigned>(threads));
  config.stream = stream;
  cudaLaunchAttribute attribute = {};
  attribute.id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attribute.val.programmaticStreamSerializationAllowed = 1;
  config.attrs = &attribute;
  config.numAttrs = 1;
  return cudaLaunchKernelEx(&config, kernel, args...);
}

}  // namespace

cudaError_t LaunchRead(const void* src, size_t bytes, int blocks, unsigned* out, bool dependent, cudaStream_t stream) {
  if (bytes % 16 != 0 || blocks < 1) return cudaErrorInvalidValue;
  const auto* words = static_cast<const uint4*>(src);
  if (!dependent) {
    ReadKernel<<<blocks, 256, 0, stream>>>(words, bytes / 16, out, false);
    return cudaGetLastError();
  }
  return LaunchDependent(ReadKernel, blocks, 256, stream, words, bytes / 16, out, true);
}

cudaError_t Launch(Kind kind, int blocks, unsigned* out, unsigned long long spin_ns, cudaStream_t stream) {
  const dim3 grid(static_cast<unsigned>(blocks));
  switch (kind) {
    case Kind::kEmpty:
      EmptyKernel<<<1, 32, 0, stream>>>();
      break;
    case Kind::kGrid:
      GridKernel<<<grid, 128, 0, stream>>>(out);
      break;
    case Kind::kGridPdl:
      return LaunchDependent(GridPdlKernel, blocks, 128, stream, out);
    case Kind::kGridSpin:
      GridSpinKernel<<<grid, 128, 0, stream>>>(out, spin_ns);
      break;
  }
  return cudaGetLastError();
}

}  // namespace blurr::launch_bench
