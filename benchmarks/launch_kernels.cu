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

}  // namespace

cudaError_t Launch(Kind kind, int blocks, unsigned* out, unsigned long long spin_ns, cudaStream_t stream) {
  const dim3 grid(static_cast<unsigned>(blocks));
  switch (kind) {
    case Kind::kEmpty:
      EmptyKernel<<<1, 32, 0, stream>>>();
      break;
    case Kind::kGrid:
      GridKernel<<<grid, 128, 0, stream>>>(out);
      break;
    case Kind::kGridPdl: {
      cudaLaunchConfig_t config = {};
      config.gridDim = grid;
      config.blockDim = dim3(128);
      config.stream = stream;
      cudaLaunchAttribute attribute = {};
      attribute.id = cudaLaunchAttributeProgrammaticStreamSerialization;
      attribute.val.programmaticStreamSerializationAllowed = 1;
      config.attrs = &attribute;
      config.numAttrs = 1;
      return cudaLaunchKernelEx(&config, GridPdlKernel, out);
    }
    case Kind::kGridSpin:
      GridSpinKernel<<<grid, 128, 0, stream>>>(out, spin_ns);
      break;
  }
  return cudaGetLastError();
}

}  // namespace blurr::launch_bench
