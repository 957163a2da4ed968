// CudaBackend: validates every op's arguments on the host (dtypes, devices, alignment and the
// kernels' limits here; shapes, enums and scalars through op_checks.h, shared with the CPU
// reference), turns problems into InvalidArgument naming the op and the argument, dispatches the
// activation dtype to the kernel templates of kernels/kernels.h and the GEMMs to LtGemm, and turns
// CUDA and cuBLASLt failures into INTERNAL.
//
// Scratch: one backend-owned device buffer (32 MiB at creation) serves every op that needs
// temporary memory: an f32 x converted to bf16 for a GEMM, a bias converted to y's dtype, the
// im2col patches of PatchEmbed, the naive attention's F32 scores [NH, Tq, Tk], the fused
// attention's split-KV partials. Ops run in stream order, so one buffer is enough. It grows
// (doubling) when an op needs more, stream-ordered (the old block is released after the work that
// uses it), but never during graph capture: there the op fails with FAILED_PRECONDITION (the fused
// attention instead picks fewer key splits). A captured graph holds a reference to the scratch and
// the cuBLASLt workspace it recorded, so growing later cannot free memory a graph replays into.
#include "engine/backend/cuda/cuda_backend.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>
#include <library_types.h>

#include <algorithm>
#include <array>
#include <climits>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <initializer_list>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/string_view.h"
#include "engine/backend/cuda/cuda_device.h"
#include "engine/backend/cuda/kernels/attention_fused_impl.h"
#include "engine/backend/cuda/kernels/kernels.h"
#include "engine/backend/cuda/lt_gemm.h"
#include "engine/backend/op_checks.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

using op_checks::IsFloat;

using cuda_internal::AllocateDeviceStorage;
using cuda_internal::DeviceContext;
using cuda_internal::DeviceStorage;
using cuda_internal::LtGemm;
using cuda_internal::LtGemmArgs;
using cuda_internal::ScopedDevice;
using bf16 = __nv_bfloat16;

constexpr size_t kWorkspaceBytes = size_t{32} << 20;      // cuBLASLt workspace
constexpr size_t kInitialScratchBytes = size_t{32} << 20;  // covers pi0's naive attention (24 MB)
constexpr size_t kScratchGranule = size_t{1} << 20;
constexpr size_t kMaxSplitScratchBytes = size_t{256} << 20;  // the fused attention may grow scratch to this
constexpr size_t kScratchAlign = 256;

size_t AlignUp(size_t n, size_t a) { return (n + a - 1) / a * a; }

const void* RawOrNull(const Tensor& t) { return t.defined() ? t.raw() : nullptr; }

// Switches read once at backend creation:
//   BLURR_CUDA_LT_AUTOTUNE   cuBLASLt plans time the heuristic's candidates (on)
//   BLURR_CUDA_LT_SPLIT_K    plans of M <= 1024 also time split-K variants of them (on; needs autotuning)
//   BLURR_CUDA_TC_ATTENTION  the tensor-core kernel of the fused attention (on; off: the SIMT kernel)
//   BLURR_CUDA_ATTN_MIN_TILES_PER_SPLIT  1-64, the split-KV depth floor (default 2, measured)
//   BLURR_CUDA_ATTN_CLUSTER_COMBINE  the tensor-core attention's splits merge inside the kernel, a
//                            cluster per row block, instead of global partials and a combine
//                            kernel (on: with depth 2, -0.25 ms on pi0, -0.21 ms on blurr, H100)
//   BLURR_CUDA_ATTN_CLUSTER_MIN_BLOCKS  1-65535, the fewest row blocks that take the cluster combine
//                            (default 16: the expert's 7 keep the combine kernel)
//   BLURR_CUDA_SPLIT_RESIDUAL  0-16: bf16 DecoderLayer runs its o and down projections as that many
//                            K slices into fp32 partials, each summed into the residual by
//                            ResidualNorm with the norm after it (the MLP's, and the next layer's
//                            through DecoderLayerOp::h): no cuBLASLt split-K reduce, no separate
//                            RmsNorm (default 4; 0 turns it off. H200, session 19: pi0 11.25-11.34
//                            ms against 11.93 off; S = 2, 8, 16: 11.58, 11.42, 11.63)

// An on/off switch from the environment: unset means `default_on`; 0/off/false turn it off and
// 1/on/true turn it on (anything else counts as on).
bool EnvSwitch(const char* name, bool default_on) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return default_on;
  const absl::string_view s(v);
  return !(s == "0" || s == "off" || s == "OFF" || s == "false");
}

// An integer setting from the environment: unset means `default_value`; anything but an integer
// in [lo, hi] is INVALID_ARGUMENT naming the variable.
absl::StatusOr<int> EnvInt(const char* name, int default_value, int lo, int hi) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return default_value;
  int value = 0;
  if (!absl::SimpleAtoi(v, &value) || value < lo || value > hi) {
    return absl::InvalidArgumentError(
        absl::StrCat("CreateCudaBackend: ", name, " must be an integer in [", lo, ", ", hi, "], got '", v, "'"));
  }
  return value;
}

gpu::Act ToAct(GemmEpilogue epilogue) {
  switch (epilogue) {
    case GemmEpilogue::kNone:
      return gpu::Act::kNone;
    case GemmEpilogue::kGeluTanh:
      return gpu::Act::kGeluTanh;
    case GemmEpilogue::kSilu:
      return gpu::Act::kSilu;
    case GemmEpilogue::kGeluTanhGate:  // not an elementwise activation: RunGemm gates separately
      return gpu::Act::kNone;
  }
  return gpu::Act::kNone;
}

// The cuBLASLt type of a computing dtype (validation admits only F32 and BF16 here).
cudaDataType_t LtType(DType dtype) {
  switch (dtype) {
    case DType::kF32:
      return CUDA_R_32F;
    case DType::kBF16:
      return CUDA_R_16BF;
    case DType::kF16:
      return CUDA_R_16F;
    case DType::kI32:
      return CUDA_R_32I;
    case DType::kU8:
      return CUDA_R_8U;
  }
  return CUDA_R_32F;
}

// Calls fn(T{}) with T the element type of `dtype` (float or __nv_bfloat16).
template <typename Fn>
absl::Status WithElementType(DType dtype, Fn&& fn) {
  switch (dtype) {
    case DType::kF32:
      return fn(float{});
    case DType::kBF16:
      return fn(bf16{});
    case DType::kF16:
    case DType::kI32:
    case DType::kU8:
      break;
  }
  return absl::InternalError(absl::StrCat("cuda backend: no kernels for dtype ", DTypeName(dtype)));
}

template <typename T>
const T* Ptr(const Tensor& t) {
  return static_cast<const T*>(t.raw());
}
template <typename T>
T* MutPtr(const Tensor& t) {
  return static_cast<T*>(t.raw());
}

// Kernel grids and cuBLASLt leading dimensions are kept in the int range, as the CPU reference's BLAS.
absl::Status CheckIntDims(absl::string_view op, std::initializer_list<int64_t> dims) {
  for (int64_t d : dims) {
    if (d > INT_MAX) {
      return absl::InvalidArgumentError(absl::StrCat(op, ": dimension ", d, " exceeds the supported int range"));
    }
  }
  return absl::OkStatus();
}

// Where the resized image lands in the S x S output (the CPU reference's ComputeResizePadGeometry:
// ratio = max(w/S, h/S) in double, int() truncation, at least one row / column).
gpu::ResizeGeometry ResizeGeometryFor(int64_t h, int64_t w, int64_t size) {
  const double ratio = std::max(static_cast<double>(w) / static_cast<double>(size),
                                static_cast<double>(h) / static_cast<double>(size));
  gpu::ResizeGeometry g;
  g.h = h;
  g.w = w;
  g.size = size;
  g.resized_h = std::clamp<int64_t>(static_cast<int64_t>(static_cast<double>(h) / ratio), 1, size);
  g.resized_w = std::clamp<int64_t>(static_cast<int64_t>(static_cast<double>(w) / ratio), 1, size);
  g.pad_top = (size - g.resized_h) / 2;
  g.pad_left = (size - g.resized_w) / 2;
  return g;
}

// Host-side conversion between floating dtypes (exact RNE, engine/core/dtype.h).
void ConvertHost(DType src_dtype, const void* src, DType dst_dtype, void* dst, size_t count) {
  if (src_dtype == dst_dtype) {
    std::memcpy(dst, src, count * DTypeSize(src_dtype));
    return;
  }
  if (src_dtype == DType::kF32) {
    ConvertFromFloat(static_cast<const float*>(src), dst_dtype, dst, count);
    return;
  }
  if (dst_dtype == DType::kF32) {
    ConvertToFloat(src_dtype, src, static_cast<float*>(dst), count);
    return;
  }
  constexpr size_t kChunk = 4096;  // bf16 <-> f16 through a small float buffer
  std::vector<float> buffer(std::min(kChunk, count));
  const size_t src_size = DTypeSize(src_dtype);
  const size_t dst_size = DTypeSize(dst_dtype);
  for (size_t begin = 0; begin < count; begin += kChunk) {
    const size_t n = std::min(kChunk, count - begin);
    ConvertToFloat(src_dtype, static_cast<const char*>(src) + begin * src_size, buffer.data(), n);
    ConvertFromFloat(buffer.data(), dst_dtype, static_cast<char*>(dst) + begin * dst_size, n);
  }
}

// Pinned staging for host -> device copies. A pageable cudaMemcpyAsync is staged by the driver
// and returns only when the copy is done (a round trip per copy: the Act's half dozen small
// inputs and its images each paid one). Here the source is copied into a ring of pinned memory
// and the DMA from there is queued asynchronously, so the caller's buffer is free on return (the
// Backend contract) while the copies overlap. A region of the ring is reused only after the event
// recorded behind its copy has completed.
class PinnedStaging {
 public:
  static constexpr size_t kBytes = size_t{8} << 20;
  static constexpr size_t kMaxCopy = kBytes / 2;  // larger copies stay pageable
  static constexpr int kEvents = 64;

  PinnedStaging() = default;
  PinnedStaging(const PinnedStaging&) = delete;
  PinnedStaging& operator=(const PinnedStaging&) = delete;
  ~PinnedStaging() {
    for (const Pending& p : pending_) (void)cudaEventSynchronize(p.event);
    for (cudaEvent_t e : events_) (void)cudaEventDestroy(e);
    if (ring_ != nullptr) (void)cudaFreeHost(ring_);
  }

  cudaError_t Init() {
    if (cudaError_t e = cudaMallocHost(&ring_, kBytes); e != cudaSuccess) {
      ring_ = nullptr;
      return e;
    }
    events_.resize(kEvents);
    for (cudaEvent_t& e : events_) {
      if (cudaError_t err = cudaEventCreateWithFlags(&e, cudaEventDisableTiming); err != cudaSuccess) return err;
    }
    return cudaSuccess;
  }

  // Copies `bytes` (<= kMaxCopy) from src to dst through the ring on `stream`.
  cudaError_t Copy(const void* src, void* dst, size_t bytes, cudaStream_t stream) {
    const size_t size = (bytes + 255) / 256 * 256;
    size_t begin = head_;
    if (begin + size > kBytes) begin = 0;  // wrap: the tail of the ring is skipped
    const size_t end = begin + size;
    // Wait for the newest pending copy whose region the new one overlaps (copies complete in
    // stream order, so every older one is done too), or for the oldest when no event is free.
    size_t wait = 0;  // copies to retire from the front
    for (size_t i = 0; i < pending_.size(); ++i) {
      if (Overlaps(pending_[i], begin, end)) wait = i + 1;
    }
    if (wait == 0 && pending_.size() == events_.size()) wait = 1;
    if (wait > 0) {
      if (cudaError_t e = cudaEventSynchronize(pending_[wait - 1].event); e != cudaSuccess) return e;
      for (size_t i = 0; i < wait; ++i) {
        free_events_.push_back(pending_.front().event);
        pending_.pop_front();
      }
    }
    std::memcpy(static_cast<char*>(ring_) + begin, src, bytes);
    if (cudaError_t e = cudaMemcpyAsync(dst, static_cast<char*>(ring_) + begin, bytes, cudaMemcpyHostToDevice, stream);
        e != cudaSuccess) {
      return e;
    }
    cudaEvent_t event = nullptr;
    if (!free_events_.empty()) {
      event = free_events_.back();
      free_events_.pop_back();
    } else {
      event = events_[next_event_++];
    }
    if (cudaError_t e = cudaEventRecord(event, stream); e != cudaSuccess) return e;
    pending_.push_back(Pending{begin, end, event});
    head_ = end;
    return cudaSuccess;
  }

 private:
  struct Pending {
    size_t begin, end;
    cudaEvent_t event;
  };
  static bool Overlaps(const Pending& p, size_t begin, size_t end) { return p.begin < end && begin < p.end; }

  void* ring_ = nullptr;
  size_t head_ = 0;
  std::vector<cudaEvent_t> events_;
  std::vector<cudaEvent_t> free_events_;
  size_t next_event_ = 0;  // events_ never handed out yet
  std::deque<Pending> pending_;
};

// A recorded stream capture. Holds the device context and the backend buffers the recording
// reads and writes (scratch, cuBLASLt workspace), so they stay alive while it can be replayed.
class CudaGraph final : public CapturedGraph {
 public:
  CudaGraph(std::shared_ptr<DeviceContext> context, cudaGraphExec_t exec, std::vector<std::shared_ptr<Storage>> keep,
            int64_t kernel_nodes)
      : context_(std::move(context)), exec_(exec), keep_(std::move(keep)), kernel_nodes_(kernel_nodes) {}
  ~CudaGraph() override {
    ScopedDevice scoped(context_->device());
    if (cudaError_t e = cudaGraphExecDestroy(exec_); e != cudaSuccess && e != cudaErrorCudartUnloading) {
      BLURR_LOG(ERROR) << "cuda:" << context_->device() << ": cudaGraphExecDestroy: " << cudaGetErrorName(e);
    }
  }
  const DeviceContext* context() const { return context_.get(); }
  cudaGraphExec_t exec() const { return exec_; }
  int64_t kernel_nodes() const override { return kernel_nodes_; }

 private:
  std::shared_ptr<DeviceContext> context_;
  cudaGraphExec_t exec_;
  std::vector<std::shared_ptr<Storage>> keep_;
  int64_t kernel_nodes_;
};

// The kernel nodes of a captured graph (cuBLASLt's kernels included), or -1 if CUDA cannot list them.
int64_t CountKernelNodes(cudaGraph_t graph) {
  size_t count = 0;
  if (cudaGraphGetNodes(graph, nullptr, &count) != cudaSuccess) {
    (void)cudaGetLastError();
    return -1;
  }
  std::vector<cudaGraphNode_t> nodes(count);
  if (count > 0 && cudaGraphGetNodes(graph, nodes.data(), &count) != cudaSuccess) {
    (void)cudaGetLastError();
    return -1;
  }
  int64_t kernels = 0;
  for (size_t i = 0; i < count; ++i) {
    cudaGraphNodeType type = cudaGraphNodeTypeEmpty;
    if (cudaGraphNodeGetType(nodes[i], &type) != cudaSuccess) {
      (void)cudaGetLastError();
      return -1;
    }
    if (type == cudaGraphNodeTypeKernel) ++kernels;
  }
  return kernels;
}

class CudaBackend final : public Backend {
 public:
  static absl::StatusOr<std::unique_ptr<CudaBackend>> Create(int device_index, DType activation_dtype);
  ~CudaBackend() override;

  std::string Name() const override { return name_; }
  Device device() const override { return device_; }
  DType activation_dtype() const override { return act_; }

  CudaBackendInfo Info() const {
    CudaBackendInfo info;
    info.device_index = device_.index;
    info.multiprocessors = num_sms_;
    info.gemm_plans = lt_->num_plans();
    info.gemm_autotune = lt_autotune_;
    info.gemm_tuned_plans = lt_->num_tuned_plans();
    info.gemm_retuned_plans = lt_->num_retuned_plans();
    info.gemm_bucket_plans = lt_->num_bucket_plans();
    info.gemm_split_k = lt_split_k_;
    info.gemm_split_k_candidates = lt_->num_split_k_candidates();
    info.gemm_split_k_plans = lt_->num_split_k_plans();
    info.scratch_bytes = scratch_bytes_;
    info.workspace_bytes = kWorkspaceBytes;
    info.tc_attention = tc_attention_;
    info.attention_min_tiles_per_split = attention_min_tiles_;
    info.attention_cluster_combine = attention_cluster_combine_;
    info.attention_batch = attention_batch_;
    info.attention_batch_launches = attention_batch_launches_;
    info.split_residual = split_residual_;
    return info;
  }

  // ---- memory ---------------------------------------------------------------------------------
  absl::StatusOr<std::shared_ptr<Storage>> AllocateStorage(size_t bytes) override {
    if (ctx_->capturing()) {
      return absl::FailedPreconditionError(
          absl::StrCat("AllocateStorage: cannot allocate ", bytes, " bytes during graph capture on ", name_));
    }
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    BLURR_ASSIGN_OR_RETURN(std::shared_ptr<DeviceStorage> storage,
                           AllocateDeviceStorage(ctx_, bytes, /*counted=*/true, /*zero=*/true));
    return std::shared_ptr<Storage>(std::move(storage));
  }

  BackendMemoryStats MemoryStats() const override {
    BackendMemoryStats stats;
    stats.current_bytes = ctx_->current_bytes();
    stats.peak_bytes = ctx_->peak_bytes();
    return stats;
  }

  absl::Status CopyFromHost(const Tensor& host_src, const Tensor& dst) override {
    constexpr absl::string_view kOp = "CopyFromHost";
    BLURR_RETURN_IF_ERROR(CheckHostTensor(kOp, "host_src", host_src));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensor(kOp, "dst", dst));
    BLURR_RETURN_IF_ERROR(CheckCopyShapes(kOp, host_src, dst));
    BLURR_RETURN_IF_ERROR(CheckConvertible(kOp, host_src.dtype(), dst.dtype()));
    BLURR_RETURN_IF_ERROR(NotCapturing(kOp));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (dst.nbytes() == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    if (host_src.dtype() == dst.dtype()) return HostToDevice(kOp, host_src.raw(), dst.raw(), dst.nbytes());
    // Convert on the host into pageable staging: cudaMemcpyAsync has consumed it when it returns.
    std::vector<char> staging(dst.nbytes());
    ConvertHost(host_src.dtype(), host_src.raw(), dst.dtype(), staging.data(), static_cast<size_t>(dst.numel()));
    return HostToDevice(kOp, staging.data(), dst.raw(), dst.nbytes());
  }

  absl::Status CopyBytesFromHost(const void* src, const Tensor& dst) override {
    constexpr absl::string_view kOp = "CopyBytesFromHost";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensor(kOp, "dst", dst));
    BLURR_RETURN_IF_ERROR(NotCapturing(kOp));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (dst.nbytes() == 0) return absl::OkStatus();
    if (src == nullptr) return absl::InvalidArgumentError("CopyBytesFromHost: src is null");
    ScopedDevice scoped(device_.index);
    return HostToDevice(kOp, src, dst.raw(), dst.nbytes());
  }

  absl::Status CopyToHost(const Tensor& src, const Tensor& host_dst) override {
    constexpr absl::string_view kOp = "CopyToHost";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensor(kOp, "src", src));
    BLURR_RETURN_IF_ERROR(CheckHostTensor(kOp, "host_dst", host_dst));
    BLURR_RETURN_IF_ERROR(CheckCopyShapes(kOp, src, host_dst));
    BLURR_RETURN_IF_ERROR(CheckConvertible(kOp, src.dtype(), host_dst.dtype()));
    BLURR_RETURN_IF_ERROR(NotCapturing(kOp));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (src.nbytes() == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    if (src.dtype() == host_dst.dtype()) return DeviceToHost(kOp, src.raw(), host_dst.raw(), src.nbytes());
    std::vector<char> staging(src.nbytes());
    BLURR_RETURN_IF_ERROR(DeviceToHost(kOp, src.raw(), staging.data(), src.nbytes()));
    ConvertHost(src.dtype(), staging.data(), host_dst.dtype(), host_dst.raw(), static_cast<size_t>(src.numel()));
    return absl::OkStatus();
  }

  absl::Status Copy(const Tensor& src, const Tensor& dst) override {
    constexpr absl::string_view kOp = "Copy";
    BLURR_RETURN_IF_ERROR(CheckDeviceCopy(kOp, src, dst));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (src.nbytes() == 0 || src.raw() == dst.raw()) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    return ctx_->Check(cudaMemcpyAsync(dst.raw(), src.raw(), src.nbytes(), cudaMemcpyDeviceToDevice, stream()),
                       "Copy: cudaMemcpyAsync");
  }

 protected:
  // One kernel per kMaxCopyRegions copies (Backend::CopyMany has checked the overlaps).
  absl::Status CopyManyChecked(absl::Span<const CopyPair> copies) override {
    constexpr absl::string_view kOp = "CopyMany";
    std::vector<gpu::CopyRegion> regions;
    regions.reserve(copies.size());
    for (const CopyPair& c : copies) {
      BLURR_RETURN_IF_ERROR(CheckDeviceCopy(kOp, c.src, c.dst));
      if (c.src.nbytes() == 0 || c.src.raw() == c.dst.raw()) continue;
      regions.push_back({c.src.raw(), c.dst.raw(), static_cast<int64_t>(c.src.nbytes())});
    }
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    for (size_t i = 0; i < regions.size(); i += gpu::kMaxCopyRegions) {
      const int n = static_cast<int>(std::min<size_t>(gpu::kMaxCopyRegions, regions.size() - i));
      BLURR_RETURN_IF_ERROR(Launched(kOp, gpu::CopyRegions(regions.data() + i, n, stream())));
    }
    return absl::OkStatus();
  }

 public:

  absl::Status Synchronize() override {
    BLURR_RETURN_IF_ERROR(NotCapturing("Synchronize"));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return ctx_->Check(cudaStreamSynchronize(stream()), "Synchronize: cudaStreamSynchronize");
  }

  // ---- stage timing: CUDA events on the stream (no host wait when marking) -----------------------------
  absl::Status RecordMark(int slot) override {
    BLURR_RETURN_IF_ERROR(NotCapturing("MarkTime"));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return ctx_->Check(cudaEventRecord(time_marks_[slot], stream()), "MarkTime: cudaEventRecord");
  }

  absl::StatusOr<double> MarkSeconds(int from_slot, int to_slot) override {
    ScopedDevice scoped(device_.index);
    // A mark recorded after the last host wait (the chunk's download) may still be in flight.
    for (int slot : {from_slot, to_slot}) {
      BLURR_RETURN_IF_ERROR(ctx_->Check(cudaEventSynchronize(time_marks_[slot]), "SecondsBetween: cudaEventSynchronize"));
    }
    float ms = 0;
    BLURR_RETURN_IF_ERROR(ctx_->Check(cudaEventElapsedTime(&ms, time_marks_[from_slot], time_marks_[to_slot]),
                                      "SecondsBetween: cudaEventElapsedTime"));
    return static_cast<double>(ms) * 1e-3;
  }

  // ---- graphs -----------------------------------------------------------------------------------
  bool SupportsGraphs() const override { return true; }

  absl::Status BeginCapture() override {
    if (ctx_->capturing()) return absl::FailedPreconditionError("BeginCapture: a capture is already in progress");
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    ctx_->SetCapturing(true);
    // Relaxed: this backend's own rules (no allocation, host copy or sync while capturing) are
    // enforced above the CUDA calls; relaxed mode leaves first-use work of libraries (a cuBLASLt
    // heuristic query, lazy module loading) free to run during a capture.
    const cudaError_t e = cudaStreamBeginCapture(stream(), cudaStreamCaptureModeRelaxed);
    if (e != cudaSuccess) {
      ctx_->SetCapturing(false);
      return ctx_->Check(e, "BeginCapture: cudaStreamBeginCapture");
    }
    return absl::OkStatus();
  }

  absl::StatusOr<std::unique_ptr<CapturedGraph>> EndCapture() override {
    if (!ctx_->capturing()) return absl::FailedPreconditionError("EndCapture: no capture in progress");
    ScopedDevice scoped(device_.index);
    cudaGraph_t graph = nullptr;
    const cudaError_t end = cudaStreamEndCapture(stream(), &graph);
    ctx_->SetCapturing(false);
    if (end != cudaSuccess) {
      if (graph != nullptr) (void)cudaGraphDestroy(graph);
      return ctx_->Check(end, "EndCapture: cudaStreamEndCapture (an op during the capture failed or was not "
                              "capturable)");
    }
    const int64_t kernels = CountKernelNodes(graph);
    cudaGraphExec_t exec = nullptr;
    const cudaError_t instantiate = cudaGraphInstantiate(&exec, graph, 0);
    (void)cudaGraphDestroy(graph);
    BLURR_RETURN_IF_ERROR(ctx_->Check(instantiate, "EndCapture: cudaGraphInstantiate"));
    std::vector<std::shared_ptr<Storage>> keep = {workspace_, scratch_};
    return std::unique_ptr<CapturedGraph>(std::make_unique<CudaGraph>(ctx_, exec, std::move(keep), kernels));
  }

  absl::Status Replay(const CapturedGraph& graph) override {
    const auto* cuda_graph = dynamic_cast<const CudaGraph*>(&graph);
    if (cuda_graph == nullptr || cuda_graph->context() != ctx_.get()) {
      return absl::InvalidArgumentError(absl::StrCat("Replay: the graph was not captured by ", name_));
    }
    BLURR_RETURN_IF_ERROR(NotCapturing("Replay"));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return ctx_->Check(cudaGraphLaunch(cuda_graph->exec(), stream()), "Replay: cudaGraphLaunch");
  }

  // ---- ops ------------------------------------------------------------------------------------
  absl::Status Gemm(const Tensor& x, const Tensor& w, const Tensor& bias, GemmEpilogue epilogue, GemmOutput output,
                    const Tensor& y) override {
    constexpr absl::string_view kOp = "Gemm";
    BLURR_RETURN_IF_ERROR(CheckActOrF32(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckActOrF32(kOp, "y", y));
    if (bias.defined()) BLURR_RETURN_IF_ERROR(CheckActOrF32(kOp, "bias", bias));
    op_checks::GemmShape shape;
    BLURR_RETURN_IF_ERROR(op_checks::CheckGemm("Gemm", x, w, bias, epilogue, output, y, &shape));
    const int64_t m = shape.m, n = shape.n, k = shape.k;
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {m, n, k}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return RunGemm(kOp, x.raw(), x.dtype(), w.raw(), bias.defined() ? bias.raw() : nullptr,
                   bias.defined() ? bias.dtype() : y.dtype(), m, n, k, epilogue, output, y.raw(), y.dtype());
  }

  absl::Status RmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& bias,
                           GemmEpilogue epilogue, const Tensor& y) override {
    constexpr absl::string_view kOp = "RmsNormGemm";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "norm_w", norm_w));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckActOrF32(kOp, "y", y));
    if (bias.defined()) BLURR_RETURN_IF_ERROR(CheckActOrF32(kOp, "bias", bias));
    op_checks::GemmShape shape;
    BLURR_RETURN_IF_ERROR(op_checks::CheckRmsNormGemm(x, norm_w, eps, w, bias, epilogue, y, &shape));
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {shape.m, shape.n, shape.k}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    const GemmNorm norm{norm_w.raw(), eps};
    return RunGemm(kOp, x.raw(), x.dtype(), w.raw(), bias.defined() ? bias.raw() : nullptr,
                   bias.defined() ? bias.dtype() : y.dtype(), shape.m, shape.n, shape.k, epilogue,
                   GemmOutput::kOverwrite, y.raw(), y.dtype(), &norm);
  }

  absl::Status RmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& out) override {
    constexpr absl::string_view kOp = "RmsNorm";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckRmsNorm(x, w, eps, out));
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {x.dim(0)}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::RmsNorm<T>(Ptr<T>(x), Ptr<T>(w), eps, x.dim(0), x.dim(1), MutPtr<T>(out), stream()));
    });
  }

  absl::Status LayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps, const Tensor& out) override {
    constexpr absl::string_view kOp = "LayerNorm";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "b", b));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckLayerNorm(x, w, b, eps, out));
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {x.dim(0)}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::LayerNorm<T>(Ptr<T>(x), Ptr<T>(w), Ptr<T>(b), eps, x.dim(0), x.dim(1),
                                             MutPtr<T>(out), stream()));
    });
  }

  absl::Status Add(const Tensor& a, const Tensor& b, const Tensor& out) override {
    constexpr absl::string_view kOp = "Add";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "a", a));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "b", b));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    op_checks::AddShape shape;
    BLURR_RETURN_IF_ERROR(op_checks::CheckAdd(a, b, out, &shape));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::Add<T>(Ptr<T>(a), Ptr<T>(b), shape.rows, shape.cols, shape.broadcast, MutPtr<T>(out),
                                       stream()));
    });
  }

  absl::Status SplitQkvRope(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                            int head_dim, float max_wavelength, const Tensor& q, const Tensor& k,
                            const Tensor& v) override {
    constexpr absl::string_view kOp = "SplitQkvRope";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "qkv", qkv));
    BLURR_RETURN_IF_ERROR(CheckQkvSplitTensors(kOp, positions, q, k, v));
    BLURR_RETURN_IF_ERROR(
        op_checks::CheckSplitQkvRope(qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k, v));
    BLURR_RETURN_IF_ERROR(CheckGridHeads(kOp, num_heads));
    const int64_t t = qkv.dim(0);
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {t, qkv.dim(1)}));
    return LaunchSplit(kOp, qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k, v, Tensor());
  }

  absl::Status SplitQkvRopeScatter(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                                   int head_dim, float max_wavelength, const Tensor& q, const Tensor& k_cache,
                                   const Tensor& v_cache, const Tensor& kv_rows) override {
    constexpr absl::string_view kOp = "SplitQkvRopeScatter";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "qkv", qkv));
    BLURR_RETURN_IF_ERROR(CheckQkvSplitTensors(kOp, positions, q, k_cache, v_cache));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "kv_rows", kv_rows, {DType::kI32}));
    BLURR_RETURN_IF_ERROR(op_checks::CheckSplitQkvRopeScatter(qkv, positions, num_heads, num_kv_heads, head_dim,
                                                              max_wavelength, q, k_cache, v_cache, kv_rows));
    BLURR_RETURN_IF_ERROR(CheckGridHeads(kOp, num_heads));
    const int64_t t = qkv.dim(0);
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {t, qkv.dim(1), k_cache.dim(0)}));
    return LaunchSplit(kOp, qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k_cache, v_cache,
                       kv_rows);
  }

  // The split kernel of SplitQkvRope (kv_rows undefined) and SplitQkvRopeScatter, past their checks.
  absl::Status LaunchSplit(absl::string_view kOp, const Tensor& qkv, const Tensor& positions, int num_heads,
                           int num_kv_heads, int head_dim, float max_wavelength, const Tensor& q, const Tensor& k,
                           const Tensor& v, const Tensor& kv_rows) {
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::SplitQkvRope<T>(Ptr<T>(qkv), RopePositions(positions), RopeRotations(positions),
                                                qkv.dim(0), num_heads, num_kv_heads, head_dim, max_wavelength,
                                                MutPtr<T>(q), MutPtr<T>(k), MutPtr<T>(v), stream(),
                                                kv_rows.defined() ? Ptr<int32_t>(kv_rows) : nullptr, k.dim(0)));
    });
  }

  absl::Status RopeTable(const Tensor& positions, int head_dim, float max_wavelength, const Tensor& table) override {
    constexpr absl::string_view kOp = "RopeTable";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "positions", positions, {DType::kI32}));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "table", table, {DType::kU8}));
    BLURR_RETURN_IF_ERROR(op_checks::CheckRopeTable(positions, head_dim, max_wavelength, table));
    if (!gpu::Aligned16(table.raw())) return absl::InvalidArgumentError("RopeTable: table must be 16-byte aligned");
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return Launched(kOp, gpu::RopeTable(Ptr<int32_t>(positions), positions.dim(0), head_dim, max_wavelength,
                                        static_cast<double2*>(table.raw()), stream()));
  }

  // RmsNormGemm into scratch, then SplitQkvRope.
  absl::Status RmsNormQkvRope(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                              const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                              float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) override {
    constexpr absl::string_view kOp = "RmsNormQkvRope";
    BLURR_RETURN_IF_ERROR(CheckQkvRope(kOp, "x", x, norm_w, eps, w, positions, num_heads, num_kv_heads, head_dim,
                                       max_wavelength, q, k, v));
    const int64_t t = x.dim(0), kdim = x.dim(1), width = w.dim(0);
    if (t == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    // qkv [T, width] in scratch after the normalized x that RunGemm places at its start (so the
    // scratch, sized for both here, does not grow in RunGemm).
    const size_t xn_bytes = AlignUp(static_cast<size_t>(t * kdim) * DTypeSize(act_), kScratchAlign);
    const size_t qkv_bytes = static_cast<size_t>(t * width) * DTypeSize(act_);
    BLURR_ASSIGN_OR_RETURN(void* base, Scratch(kOp, xn_bytes + qkv_bytes));
    BLURR_ASSIGN_OR_RETURN(Tensor qkv, Tensor::FromStorage(scratch_, xn_bytes, act_, {t, width}));
    const GemmNorm norm{norm_w.raw(), eps};
    BLURR_RETURN_IF_ERROR(RunGemm(kOp, x.raw(), act_, w.raw(), nullptr, act_, t, width, kdim, GemmEpilogue::kNone,
                                  GemmOutput::kOverwrite, qkv.raw(), act_, &norm));
    if (scratch_->data() != base) return absl::InternalError("RmsNormQkvRope: the scratch moved under the op");
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::SplitQkvRope<T>(Ptr<T>(qkv), RopePositions(positions), RopeRotations(positions), t,
                                                num_heads, num_kv_heads, head_dim, max_wavelength, MutPtr<T>(q),
                                                MutPtr<T>(k), MutPtr<T>(v), stream()));
    });
  }

 private:
  // RmsNormQkvRope's argument checks (x named `x_name`: the input, or the normalized input that
  // QkvFromNormed projects), then the context's health.
  absl::Status CheckQkvRope(absl::string_view op, absl::string_view x_name, const Tensor& x, const Tensor& norm_w,
                            float eps, const Tensor& w, const Tensor& positions, int num_heads, int num_kv_heads,
                            int head_dim, float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) {
    BLURR_RETURN_IF_ERROR(CheckAct(op, x_name, x));
    BLURR_RETURN_IF_ERROR(CheckAct(op, "norm_w", norm_w));
    BLURR_RETURN_IF_ERROR(CheckAct(op, "w", w));
    BLURR_RETURN_IF_ERROR(CheckQkvSplitTensors(op, positions, q, k, v));
    BLURR_RETURN_IF_ERROR(op_checks::CheckRmsNormQkvRope(x, norm_w, eps, w, positions, num_heads, num_kv_heads,
                                                         head_dim, max_wavelength, q, k, v));
    BLURR_RETURN_IF_ERROR(CheckGridHeads(op, num_heads));
    BLURR_RETURN_IF_ERROR(CheckIntDims(op, {x.dim(0), w.dim(0), x.dim(1)}));
    return ctx_->Poisoned();
  }

 public:
  // Backend::DecoderLayer's composition of ops (each validating its arguments).
  absl::Status DecoderLayer(const DecoderLayerOp& op) override { return ComposedDecoderLayer(op); }

  absl::Status GeluTanhGate(const Tensor& gate_up, const Tensor& out) override {
    constexpr absl::string_view kOp = "GeluTanhGate";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "gate_up", gate_up));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckGeluTanhGate(gate_up, out));
    const int64_t m = gate_up.dim(0), f = gate_up.dim(1) / 2;
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::GeluTanhGate<T>(Ptr<T>(gate_up), m, f, MutPtr<T>(out), stream()));
    });
  }

  absl::Status Activation(const Tensor& x, GemmEpilogue act, const Tensor& out) override {
    constexpr absl::string_view kOp = "Activation";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckActivation(x, act, out));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::Activation<T>(Ptr<T>(x), x.numel(), ToAct(act), MutPtr<T>(out), stream()));
    });
  }

  absl::Status Softmax(const Tensor& x, const Tensor& out) override {
    constexpr absl::string_view kOp = "Softmax";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "x", x, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "out", out, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(op_checks::CheckSoftmax(x, out));
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {x.dim(0)}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return Launched(kOp, gpu::SoftmaxRows(Ptr<float>(x), x.dim(0), x.dim(1), MutPtr<float>(out), stream()));
  }

  // Attention's argument checks (also each problem of AttentionBatch's).
  absl::Status CheckAttentionCall(absl::string_view kOp, const Tensor& q, const Tensor& k, const Tensor& v,
                                  const AttentionMask& mask, int num_heads, int num_kv_heads, int head_dim, float scale,
                                  AttentionImpl impl, const Tensor& out) {
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "q", q));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "k", k));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "v", v));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "mask.kv_len", mask.kv_len, {DType::kI32}));
    if (mask.key_valid.defined()) {
      BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "mask.key_valid", mask.key_valid, {DType::kU8}));
    }
    BLURR_RETURN_IF_ERROR(
        op_checks::CheckAttention(q, k, v, mask, num_heads, num_kv_heads, head_dim, scale, impl, out));
    BLURR_RETURN_IF_ERROR(CheckGridHeads(kOp, num_heads));
    if (impl == AttentionImpl::kFused && !gpu::FusedAttentionSupportsHeadDim(head_dim)) {
      return absl::InvalidArgumentError(absl::StrCat(
          kOp, ": the fused kernel supports head_dim 16, 64, 72, 128 and 256, got ", head_dim,
          " (AttentionImpl::kNaive takes any head_dim)"));
    }
    return CheckIntDims(kOp, {q.dim(0), k.dim(0), q.dim(1), k.dim(1)});
  }

  absl::Status Attention(const Tensor& q, const Tensor& k, const Tensor& v, const AttentionMask& mask, int num_heads,
                         int num_kv_heads, int head_dim, float scale, AttentionImpl impl,
                         const Tensor& out) override {
    constexpr absl::string_view kOp = "Attention";
    BLURR_RETURN_IF_ERROR(CheckAttentionCall(kOp, q, k, v, mask, num_heads, num_kv_heads, head_dim, scale, impl, out));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (q.dim(0) == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) -> absl::Status {
      using T = decltype(tag);
      return LaunchAttention(kOp, AttentionArgsOf<T>(q, k, v, mask, out, num_heads, num_kv_heads, head_dim, scale),
                             impl);
    });
  }

  // In bf16 with the fused attention the problems run as launches of the tensor-core kernel of up
  // to gpu::kMaxAttentionBatch problems each (BLURR_CUDA_ATTN_BATCH, on by default); anything
  // else, one call each.
  absl::Status AttentionBatch(absl::Span<const AttentionProblem> problems, int num_heads, int num_kv_heads,
                              int head_dim, float scale, AttentionImpl impl) override {
    constexpr absl::string_view kOp = "AttentionBatch";
    if (!BatchesAttention(impl) || problems.size() < 2) {
      return Backend::AttentionBatch(problems, num_heads, num_kv_heads, head_dim, scale, impl);  // each checks itself
    }
    std::vector<gpu::AttentionBatchProblem> batch;
    batch.reserve(problems.size());
    for (const AttentionProblem& p : problems) {
      BLURR_RETURN_IF_ERROR(
          CheckAttentionCall(kOp, p.q, p.k, p.v, p.mask, num_heads, num_kv_heads, head_dim, scale, impl, p.out));
      if (p.q.dim(0) == 0) continue;
      batch.push_back(BatchProblemOf(
          AttentionArgsOf<bf16>(p.q, p.k, p.v, p.mask, p.out, num_heads, num_kv_heads, head_dim, scale)));
    }
    if (!BatchSupported(batch, num_heads, num_kv_heads, head_dim)) {
      return Backend::AttentionBatch(problems, num_heads, num_kv_heads, head_dim, scale, impl);
    }
    return LaunchAttentionBatch(kOp, batch, num_heads, num_kv_heads, head_dim, scale);
  }

  // q, k and v read in place as column views of qkv (row stride (NH + 2·NKV)·HD): no split kernel
  // and nothing written to the workspace q, k, v. Several problems run as AttentionBatch runs them
  // (one launch of the tensor-core kernel where it applies), otherwise one launch each.
  absl::Status AttentionOfQkv(const Tensor& qkv, int64_t problems, const AttentionMask& mask, int num_heads,
                              int num_kv_heads, int head_dim, float scale, AttentionImpl impl, const Tensor& q,
                              const Tensor& k, const Tensor& v, const Tensor& out) override {
    constexpr absl::string_view kOp = "AttentionOfQkv";
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "qkv", qkv));
    BLURR_RETURN_IF_ERROR(op_checks::CheckAttentionOfQkv(qkv, problems, mask, num_heads, num_kv_heads, head_dim, scale,
                                                         impl, q, k, v, out));
    const int64_t rows = qkv.dim(0);
    const int64_t t = rows / problems;
    BLURR_RETURN_IF_ERROR(CheckAttentionCall(kOp, q.Slice(0, t), k.Slice(0, t), v.Slice(0, t), mask, num_heads,
                                             num_kv_heads, head_dim, scale, impl, out.Slice(0, t)));
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {rows, qkv.dim(1)}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (t == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    const int64_t width = qkv.dim(1);
    const int64_t q_width = int64_t{num_heads} * head_dim;
    const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
    return WithElementType(act_, [&](auto tag) -> absl::Status {
      using T = decltype(tag);
      // Problem i: rows [i·T, (i+1)·T) of qkv's q, k and v columns, and of out.
      std::vector<gpu::AttentionArgs<T>> each(static_cast<size_t>(problems),
                                              AttentionArgsOf<T>(mask, t, t, num_heads, num_kv_heads, head_dim, scale));
      for (int64_t i = 0; i < problems; ++i) {
        gpu::AttentionArgs<T>& args = each[static_cast<size_t>(i)];
        args.q = Ptr<T>(qkv) + i * t * width;
        args.k = args.q + q_width;
        args.v = args.k + kv_width;
        args.out = MutPtr<T>(out) + i * t * q_width;
        args.q_row_stride = width;
        args.kv_row_stride = width;
      }
      if constexpr (std::is_same_v<T, bf16>) {
        if (BatchesAttention(impl) && problems >= 2) {
          std::vector<gpu::AttentionBatchProblem> batch;
          batch.reserve(each.size());
          for (const gpu::AttentionArgs<bf16>& args : each) batch.push_back(BatchProblemOf(args));
          if (BatchSupported(batch, num_heads, num_kv_heads, head_dim)) {
            return LaunchAttentionBatch(kOp, batch, num_heads, num_kv_heads, head_dim, scale);
          }
        }
      }
      for (const gpu::AttentionArgs<T>& args : each) BLURR_RETURN_IF_ERROR(LaunchAttention(kOp, args, impl));
      return absl::OkStatus();
    });
  }

  // Attention's arguments but the operands (q, k, v, out), from a checked call.
  template <typename T>
  gpu::AttentionArgs<T> AttentionArgsOf(const AttentionMask& mask, int64_t tq, int64_t tk, int num_heads,
                                        int num_kv_heads, int head_dim, float scale) const {
    gpu::AttentionArgs<T> args;
    args.kv_len = Ptr<int32_t>(mask.kv_len);
    args.key_valid = mask.key_valid.defined() ? Ptr<uint8_t>(mask.key_valid) : nullptr;
    args.tq = tq;
    args.tk = tk;
    args.num_heads = num_heads;
    args.num_kv_heads = num_kv_heads;
    args.head_dim = head_dim;
    args.scale = scale;
    args.tensor_cores = tc_attention_;
    return args;
  }

  // ... and with the operands of an Attention call.
  template <typename T>
  gpu::AttentionArgs<T> AttentionArgsOf(const Tensor& q, const Tensor& k, const Tensor& v, const AttentionMask& mask,
                                        const Tensor& out, int num_heads, int num_kv_heads, int head_dim,
                                        float scale) const {
    gpu::AttentionArgs<T> args = AttentionArgsOf<T>(mask, q.dim(0), k.dim(0), num_heads, num_kv_heads, head_dim, scale);
    args.q = Ptr<T>(q);
    args.k = Ptr<T>(k);
    args.v = Ptr<T>(v);
    args.out = MutPtr<T>(out);
    return args;
  }

  // One problem of the batch kernel: the operands, mask, lengths and row strides of `args`.
  static gpu::AttentionBatchProblem BatchProblemOf(const gpu::AttentionArgs<bf16>& args) {
    gpu::AttentionBatchProblem b;
    b.q = args.q;
    b.k = args.k;
    b.v = args.v;
    b.out = args.out;
    b.kv_len = args.kv_len;
    b.key_valid = args.key_valid;
    b.tq = args.tq;
    b.tk = args.tk;
    b.q_row_stride = args.q_row_stride;
    b.kv_row_stride = args.kv_row_stride;
    return b;
  }

  // One checked problem of at least one query (args complete, row strides included) with `impl`,
  // on the current device.
  template <typename T>
  absl::Status LaunchAttention(absl::string_view kOp, const gpu::AttentionArgs<T>& args, AttentionImpl impl) {
    switch (impl) {
      case AttentionImpl::kNaive: {
        float* scores = nullptr;
        if (args.tk > 0) {
          BLURR_ASSIGN_OR_RETURN(void* s,
                                 Scratch(kOp, gpu::AttentionNaiveScratchBytes(args.tq, args.tk, args.num_heads)));
          scores = static_cast<float*>(s);
        }
        return Launched(kOp, gpu::AttentionNaive<T>(args, scores, stream()));
      }
      case AttentionImpl::kFused: {
        const size_t limit = ctx_->capturing() ? scratch_bytes_ : std::max(scratch_bytes_, kMaxSplitScratchBytes);
        gpu::FusedAttentionPlanOptions options;
        options.min_tiles_per_split = attention_min_tiles_;
        options.cluster_combine = attention_cluster_combine_;
        options.cluster_min_blocks = attention_cluster_min_blocks_;
        const bool bf16_operands = tc_attention_ && act_ == DType::kBF16 &&
                                   gpu::MqaOperandsAligned(args.q, args.k, args.v, args.out) &&
                                   gpu::MqaRowStridesAligned(args.q_row_stride, args.kv_row_stride);
        const gpu::FusedAttentionPlan plan =
            gpu::PlanFusedAttention(args.tq, args.tk, args.num_heads, args.num_kv_heads, args.head_dim,
                                    bf16_operands, num_sms_, limit, options);
        float* partials = nullptr;
        if (plan.scratch_bytes > 0) {
          BLURR_ASSIGN_OR_RETURN(void* s, Scratch(kOp, plan.scratch_bytes));
          partials = static_cast<float*>(s);
        }
        return Launched(kOp, gpu::AttentionFused<T>(args, plan, partials, stream()));
      }
    }
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": unknown AttentionImpl"));
  }

  // Whether problems of `impl` may run as one launch of the batched tensor-core kernel.
  bool BatchesAttention(AttentionImpl impl) const {
    return attention_batch_ && impl == AttentionImpl::kFused && act_ == DType::kBF16 && tc_attention_;
  }

  // Whether the batch kernel takes `batch` (at least two problems) in chunks of gpu::kMaxAttentionBatch.
  static bool BatchSupported(const std::vector<gpu::AttentionBatchProblem>& batch, int num_heads, int num_kv_heads,
                             int head_dim) {
    const int count = static_cast<int>(batch.size());
    bool launches = count >= 2;
    for (int i = 0; launches && i < count; i += gpu::kMaxAttentionBatch) {
      launches = gpu::AttentionBatchSupported(batch.data() + i, std::min(gpu::kMaxAttentionBatch, count - i),
                                              num_heads, num_kv_heads, head_dim);
    }
    return launches;
  }

  // The checked, supported batch as launches of gpu::kMaxAttentionBatch problems.
  absl::Status LaunchAttentionBatch(absl::string_view kOp, const std::vector<gpu::AttentionBatchProblem>& batch,
                                    int num_heads, int num_kv_heads, int head_dim, float scale) {
    BLURR_RETURN_IF_ERROR(CheckGridHeads(kOp, num_heads));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    const int count = static_cast<int>(batch.size());
    for (int i = 0; i < count; i += gpu::kMaxAttentionBatch) {
      const int n = std::min(gpu::kMaxAttentionBatch, count - i);
      const gpu::AttentionBatchPlan plan = gpu::PlanAttentionBatch(
          batch.data() + i, n, num_heads, num_kv_heads, head_dim, num_sms_, attention_min_tiles_,
          attention_cluster_combine_);
      ++attention_batch_launches_;
      BLURR_RETURN_IF_ERROR(Launched(kOp, gpu::AttentionFusedBatch(batch.data() + i, n, num_heads, num_kv_heads,
                                                                   head_dim, scale, plan, stream())));
    }
    return absl::OkStatus();
  }

  absl::Status PatchEmbed(const Tensor& images, const Tensor& w, const Tensor& b, const Tensor& pos,
                          const Tensor& out) override {
    constexpr absl::string_view kOp = "PatchEmbed";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "images", images, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "b", b));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "pos", pos));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    op_checks::PatchEmbedShape shape;
    BLURR_RETURN_IF_ERROR(op_checks::CheckPatchEmbed(images, w, b, pos, out, &shape));
    const int64_t n = shape.n, s = shape.s, p = shape.p, d = shape.d, tokens = shape.tokens;
    const int64_t rows = n * tokens;
    const int64_t patch = 3 * p * p;
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {rows, d, patch}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (rows == 0 || d == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    // out = b + pos, then out += patches · wᵀ (w [D, 3, p, p] is the row-major [D, 3p²] matrix).
    // The GEMM's x is already the activation dtype and it has no bias: RunGemm takes no scratch,
    // so the patches stay valid in it.
    BLURR_ASSIGN_OR_RETURN(void* patches,
                           Scratch(kOp, static_cast<size_t>(rows * patch) * DTypeSize(act_)));
    BLURR_RETURN_IF_ERROR(WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      BLURR_RETURN_IF_ERROR(
          Launched(kOp, gpu::Im2Col<T>(Ptr<float>(images), n, s, p, static_cast<T*>(patches), stream())));
      return Launched(kOp, gpu::BiasPlusPositions<T>(Ptr<T>(b), Ptr<T>(pos), rows, tokens, d, MutPtr<T>(out),
                                                      stream()));
    }));
    return RunGemm(kOp, patches, act_, w.raw(), nullptr, act_, rows, d, patch, GemmEpilogue::kNone,
                   GemmOutput::kAccumulate, out.raw(), act_);
  }

  absl::Status ResizeWithPad(const Tensor& rgb, const Tensor& out) override {
    constexpr absl::string_view kOp = "ResizeWithPad";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "rgb", rgb, {DType::kU8}));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "out", out, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(op_checks::CheckResizeWithPad(rgb, out));
    BLURR_RETURN_IF_ERROR(CheckIntDims(kOp, {rgb.dim(0), rgb.dim(1), out.dim(1)}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    const gpu::ResizeGeometry g = ResizeGeometryFor(rgb.dim(0), rgb.dim(1), out.dim(1));
    return Launched(kOp, gpu::ResizeWithPad(Ptr<uint8_t>(rgb), g, MutPtr<float>(out), stream()));
  }

  absl::Status TimeEmbedding(const Tensor& times, float min_period, float max_period, const Tensor& out) override {
    constexpr absl::string_view kOp = "TimeEmbedding";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "times", times, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(CheckAct(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckTimeEmbedding(times, min_period, max_period, out));
    const int64_t count = times.dim(0);
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return WithElementType(act_, [&](auto tag) {
      using T = decltype(tag);
      return Launched(kOp, gpu::TimeEmbedding<T>(Ptr<float>(times), count, out.dim(1), min_period, max_period,
                                                 MutPtr<T>(out), stream()));
    });
  }

  absl::Status EulerUpdate(const Tensor& x, const Tensor& v, float dt) override {
    constexpr absl::string_view kOp = "EulerUpdate";
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "x", x, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(kOp, "v", v, {DType::kF32}));
    BLURR_RETURN_IF_ERROR(op_checks::CheckEulerUpdate(x, v));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    ScopedDevice scoped(device_.index);
    return Launched(kOp, gpu::EulerUpdate(MutPtr<float>(x), Ptr<float>(v), x.numel(), dt, stream()));
  }

 private:
  CudaBackend(int device_index, DType act, std::string name, int num_sms)
      : device_(Device::Cuda(device_index)), act_(act), name_(std::move(name)), num_sms_(num_sms) {}

  cudaStream_t stream() const { return ctx_->stream(); }

  absl::Status Launched(absl::string_view op, cudaError_t error) {
    return ctx_->Check(error, absl::StrCat(op, ": kernel launch"));
  }

  // Copy's arguments: device tensors of one dtype and equal shapes.
  absl::Status CheckDeviceCopy(absl::string_view op, const Tensor& src, const Tensor& dst) const {
    BLURR_RETURN_IF_ERROR(CheckDeviceTensor(op, "src", src));
    BLURR_RETURN_IF_ERROR(CheckDeviceTensor(op, "dst", dst));
    if (src.dtype() != dst.dtype()) {
      return absl::InvalidArgumentError(absl::StrCat(op, ": dtypes differ: src ", DTypeName(src.dtype()), ", dst ",
                                                     DTypeName(dst.dtype())));
    }
    return CheckCopyShapes(op, src, dst);
  }

  absl::Status NotCapturing(absl::string_view op) const {
    if (!ctx_->capturing()) return absl::OkStatus();
    return absl::FailedPreconditionError(
        absl::StrCat(op, ": not allowed during graph capture (only ops on device tensors are recorded)"));
  }

  // A device pointer to at least `bytes` of scratch (256-byte aligned), growing it outside capture.
  absl::StatusOr<void*> Scratch(absl::string_view op, size_t bytes) {
    if (bytes <= scratch_bytes_) return scratch_->data();
    if (ctx_->capturing()) {
      return absl::FailedPreconditionError(absl::StrCat(
          op, ": needs ", bytes, " bytes of scratch but ", scratch_bytes_,
          " are reserved, and the scratch cannot grow during graph capture (run the same op once before "
          "BeginCapture)"));
    }
    const size_t grown = AlignUp(std::max(bytes, 2 * scratch_bytes_), kScratchGranule);
    BLURR_ASSIGN_OR_RETURN(std::shared_ptr<DeviceStorage> storage,
                           AllocateDeviceStorage(ctx_, grown, /*counted=*/false, /*zero=*/false));
    scratch_ = std::move(storage);  // the old block is freed in stream order (or kept by a graph)
    scratch_bytes_ = grown;
    return scratch_->data();
  }

  // The RMSNorm RunGemm applies to x first (RmsNormGemm): weight [K] in act_, x in act_.
  struct GemmNorm {
    const void* w = nullptr;
    float eps = 0.0f;
  };

  // y = epilogue(x·wᵀ + bias) or y += x·wᵀ + bias (y [M, N/2] for the gated epilogue), of
  // RmsNorm(x) when `norm` is set. x in act_ or F32, w in act_, bias (may be null) in act_ or F32,
  // y in act_ or F32. The device is current. Takes scratch to convert an F32 x (to act_) or a bias
  // of another dtype than y, for the normalized x and for the gated epilogue's [M, N] product.
  //
  // Which GEMM runs: cuBLASLt, else the fallback kernel for what cuBLASLt declines. Three kernels
  // of our own for the action expert's small-M GEMMs lost to cuBLASLt in the Act and were removed:
  // a cluster split-K one (sessions 7-16; in git history before `Remove the opt-in small-M GEMM`),
  // a weight-streaming one (gemm_stream.cu, sessions 17-18; before `Remove the opt-in
  // weight-streaming GEMM`) and a weight-prefetching one (sessions 20-22, removed in session 22).
  absl::Status RunGemm(absl::string_view op, const void* x, DType x_dtype, const void* w, const void* bias,
                       DType bias_dtype, int64_t m, int64_t n, int64_t k, GemmEpilogue epilogue, GemmOutput output,
                       void* y, DType y_dtype, const GemmNorm* norm = nullptr) {
    if (m == 0 || n == 0) return absl::OkStatus();
    const bool accumulate = output == GemmOutput::kAccumulate;
    const bool gated = epilogue == GemmEpilogue::kGeluTanhGate;
    const bool convert_x = x_dtype != act_ && k > 0;
    const bool convert_bias = bias != nullptr && bias_dtype != y_dtype;
    const size_t x_bytes = convert_x ? AlignUp(static_cast<size_t>(m * k) * DTypeSize(act_), kScratchAlign) : 0;
    const size_t bias_bytes = convert_bias ? AlignUp(static_cast<size_t>(n) * DTypeSize(y_dtype), kScratchAlign) : 0;
    // The gated product h [M, N] and the normalized x go through scratch.
    const size_t h_bytes = gated ? AlignUp(static_cast<size_t>(m * n) * DTypeSize(y_dtype), kScratchAlign) : 0;
    const size_t norm_bytes =
        norm != nullptr ? AlignUp(static_cast<size_t>(m * k) * DTypeSize(act_), kScratchAlign) : 0;
    char* scratch = nullptr;
    if (x_bytes + bias_bytes + h_bytes + norm_bytes > 0) {
      BLURR_ASSIGN_OR_RETURN(void* sp, Scratch(op, x_bytes + bias_bytes + h_bytes + norm_bytes));
      scratch = static_cast<char*>(sp);
    }
    const void* x_ab = x;
    if (convert_x) {  // x_dtype is F32 and act_ BF16 (the only mismatch validation admits)
      BLURR_RETURN_IF_ERROR(Launched(op, gpu::Convert<float, bf16>(static_cast<const float*>(x), m * k,
                                                                   reinterpret_cast<bf16*>(scratch), stream())));
      x_ab = scratch;
    }
    const void* bias_y = bias;
    if (convert_bias) {
      void* dst = scratch + x_bytes;
      if (y_dtype == DType::kBF16) {
        BLURR_RETURN_IF_ERROR(Launched(op, gpu::Convert<float, bf16>(static_cast<const float*>(bias), n,
                                                                     static_cast<bf16*>(dst), stream())));
      } else {
        BLURR_RETURN_IF_ERROR(Launched(op, gpu::Convert<bf16, float>(static_cast<const bf16*>(bias), n,
                                                                     static_cast<float*>(dst), stream())));
      }
      bias_y = dst;
    }
    if (norm != nullptr) {  // x is act_ here (validation): normalize it into scratch
      void* xn = scratch + x_bytes + bias_bytes + h_bytes;
      BLURR_RETURN_IF_ERROR(WithElementType(act_, [&](auto tag) {
        using T = decltype(tag);
        return Launched(op, gpu::RmsNorm<T>(static_cast<const T*>(x_ab), static_cast<const T*>(norm->w), norm->eps, m,
                                            k, static_cast<T*>(xn), stream()));
      }));
      x_ab = xn;
    }
    if (!gated) return RunLibraryGemm(op, x_ab, w, bias_y, m, n, k, epilogue, accumulate, y, y_dtype);
    void* h = scratch + x_bytes + bias_bytes;
    BLURR_RETURN_IF_ERROR(RunLibraryGemm(op, x_ab, w, bias_y, m, n, k, GemmEpilogue::kNone, false, h, y_dtype));
    return WithElementType(y_dtype, [&](auto tag) {
      using T = decltype(tag);
      return Launched(op, gpu::GeluTanhGate<T>(static_cast<const T*>(h), m, n / 2, static_cast<T*>(y), stream()));
    });
  }

  // Backend::DecoderLayer's composition, which also takes op.h (h_ready: the q|k|v projection reads
  // it, no norm), and with BLURR_CUDA_SPLIT_RESIDUAL=S (bf16) runs o and down as S K-slices into
  // fp32 partials, each reduced into the residual by one ResidualNorm that also writes the norm
  // after it: the MLP's into op.q's storage (free after the attention; NH·HD >= W), the next
  // layer's into op.h. Per layer-step that is cuBLASLt's split-K reduce and one RmsNorm fewer.
  absl::Status ComposedDecoderLayer(const DecoderLayerOp& op) {
    BLURR_RETURN_IF_ERROR(op_checks::CheckDecoderLayerRows(op));
    const int64_t t = op.x.dim(0), width = op.x.dim(1);
    const Tensor k_rows = op.k_cache.Slice(op.cache_row0, op.cache_row0 + t);
    const Tensor v_rows = op.v_cache.Slice(op.cache_row0, op.cache_row0 + t);
    if (op.h_ready) {  // the projection reads h, which holds the norm
      BLURR_RETURN_IF_ERROR(QkvFromNormed(op.h, op.attn_norm, op.eps, op.qkv_w, op.positions, op.num_heads,
                                          op.num_kv_heads, op.head_dim, op.max_wavelength, op.q, k_rows, v_rows));
    } else {
      BLURR_RETURN_IF_ERROR(RmsNormQkvRope(op.x, op.attn_norm, op.eps, op.qkv_w, op.positions, op.num_heads,
                                           op.num_kv_heads, op.head_dim, op.max_wavelength, op.q, k_rows, v_rows));
    }
    BLURR_RETURN_IF_ERROR(Attention(op.q, op.k_cache.Slice(0, op.key_rows), op.v_cache.Slice(0, op.key_rows),
                                    op.mask, op.num_heads, op.num_kv_heads, op.head_dim, op.scale, op.attention,
                                    op.attn));
    const bool split = split_residual_ > 0 && act_ == DType::kBF16 && op.q.numel() >= t * width &&
                       op.o_w.rank() == 2 && op.o_w.dim(0) == width && op.down_w.rank() == 2 &&
                       op.down_w.dim(0) == width &&
                       gpu::ResidualNormTakes(width, {op.x.raw(), op.ffw_norm.raw(), op.q.raw()}) &&
                       gpu::ResidualNormTakes(width, {op.x.raw(), RawOrNull(op.next_attn_norm), RawOrNull(op.h)});
    if (!split) {
      BLURR_RETURN_IF_ERROR(Gemm(op.attn, op.o_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, op.x));
      BLURR_RETURN_IF_ERROR(RmsNormGemm(op.x, op.ffw_norm, op.eps, op.gate_up_w, Tensor(),
                                        GemmEpilogue::kGeluTanhGate, op.act));
      return Backend::GemmResidualNorm(op.act, op.down_w, Tensor(), op.x, op.next_attn_norm, Tensor(), op.eps, op.h);
    }
    // The MLP's normalized input in op.q's storage, as a [T, W] tensor of its own.
    BLURR_ASSIGN_OR_RETURN(const Tensor mlp_in, Tensor::FromStorage(op.q.storage(), op.q.byte_offset(), act_,
                                                                    {t, width}));
    BLURR_RETURN_IF_ERROR(SplitResidual("DecoderLayer o", op.attn, op.o_w, op.x, op.ffw_norm, op.eps, mlp_in,
                                        split_residual_));
    BLURR_RETURN_IF_ERROR(
        Gemm(mlp_in, op.gate_up_w, Tensor(), GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite, op.act));
    return SplitResidual("DecoderLayer down", op.act, op.down_w, op.x, op.next_attn_norm, op.eps, op.h,
                         split_residual_);
  }

  // x [T, W] += in [T, K] · wᵀ as `splits` K slices (KSplitGemm) into fp32 partials in scratch,
  // then ResidualNorm: x rounded once and, when norm_w is defined, out = RmsNorm(x, norm_w, eps).
  absl::Status SplitResidual(absl::string_view op, const Tensor& in, const Tensor& w, const Tensor& x,
                             const Tensor& norm_w, float eps, const Tensor& out, int splits) {
    BLURR_RETURN_IF_ERROR(CheckAct(op, "in", in));
    BLURR_RETURN_IF_ERROR(CheckAct(op, "w", w));
    BLURR_RETURN_IF_ERROR(CheckAct(op, "x", x));
    if (norm_w.defined()) {
      BLURR_RETURN_IF_ERROR(CheckAct(op, "norm_w", norm_w));
      BLURR_RETURN_IF_ERROR(CheckAct(op, "out", out));
    }
    BLURR_RETURN_IF_ERROR(op_checks::CheckGemmResidualNorm(in, w, Tensor(), x, norm_w, Tensor(), eps, out));
    const int64_t m = x.dim(0), n = x.dim(1), k = in.dim(1);
    BLURR_RETURN_IF_ERROR(CheckIntDims(op, {m, n, k}));
    BLURR_RETURN_IF_ERROR(ctx_->Poisoned());
    if (m == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    BLURR_ASSIGN_OR_RETURN(const SplitPartials parts, KSplitGemm(op, in.raw(), w.raw(), m, n, k, splits));
    gpu::ResidualNormArgs args;
    args.partials = parts.partials;
    args.splits = parts.splits;
    args.x = MutPtr<bf16>(x);
    args.w = norm_w.defined() ? Ptr<bf16>(norm_w) : nullptr;
    args.eps = eps;
    args.m = m;
    args.c = n;
    args.out = norm_w.defined() ? MutPtr<bf16>(out) : nullptr;
    return Launched(op, gpu::ResidualNorm(args, stream()));
  }

  // The cuBLASLt problem y [M, N] (y_dtype) = x [M, K] · w [N, K]ᵀ with operands in act_.
  LtGemmArgs LtArgs(int64_t m, int64_t n, int64_t k, const void* w, const void* x, void* y, DType y_dtype) const {
    LtGemmArgs args;
    args.m = m;
    args.n = n;
    args.k = k;
    args.ab_type = LtType(act_);
    args.cd_type = LtType(y_dtype);
    args.w = w;
    args.x = x;
    args.y = y;
    return args;
  }

  struct SplitPartials {
    const float* partials;  // [splits, M, N] in scratch
    int splits;
  };
  // y = x [M, K] · w [N, K]ᵀ as `splits` K-slices (fewer where K does not divide into slices of a
  // multiple of 8 elements, 16 bytes: SigLIP's fc2, K = 4304, takes 2) into fp32 partials at the
  // scratch's start: one strided-batched cuBLASLt matmul, or one slice through RunLibraryGemm (its
  // fallback kernel) where cuBLASLt has none.
  absl::StatusOr<SplitPartials> KSplitGemm(absl::string_view op, const void* x, const void* w, int64_t m, int64_t n,
                                           int64_t k, int splits) {
    while (splits > 1 && (k % splits != 0 || (k / splits) % 8 != 0)) --splits;
    const size_t part_bytes = static_cast<size_t>(m * n) * sizeof(float);
    BLURR_ASSIGN_OR_RETURN(void* partials, Scratch(op, part_bytes * static_cast<size_t>(splits)));
    LtGemmArgs args = LtArgs(m, n, k, w, x, partials, DType::kF32);
    args.k_splits = splits;
    absl::StatusOr<LtGemm::Outcome> outcome = k > 0 ? lt_->Run(args, stream()) : LtGemm::Outcome::kUnsupported;
    BLURR_RETURN_IF_ERROR(outcome.status());
    if (*outcome == LtGemm::Outcome::kUnsupported) {
      splits = 1;
      BLURR_RETURN_IF_ERROR(
          RunLibraryGemm(op, x, w, nullptr, m, n, k, GemmEpilogue::kNone, false, partials, DType::kF32));
    }
    return SplitPartials{static_cast<const float*>(partials), splits};
  }

  // RmsNormQkvRope's outputs from `normed` = RmsNorm(x, norm_w, eps) computed before: the
  // projection into scratch, then the split.
  absl::Status QkvFromNormed(const Tensor& normed, const Tensor& norm_w, float eps, const Tensor& w,
                             const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                             float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) {
    constexpr absl::string_view kOp = "DecoderLayer q|k|v";
    BLURR_RETURN_IF_ERROR(CheckQkvRope(kOp, "h", normed, norm_w, eps, w, positions, num_heads, num_kv_heads, head_dim,
                                       max_wavelength, q, k, v));
    const int64_t t = normed.dim(0), kdim = normed.dim(1), width = w.dim(0);
    if (t == 0) return absl::OkStatus();
    ScopedDevice scoped(device_.index);
    BLURR_ASSIGN_OR_RETURN(void* base, Scratch(kOp, static_cast<size_t>(t * width) * DTypeSize(act_)));
    BLURR_ASSIGN_OR_RETURN(Tensor qkv, Tensor::FromStorage(scratch_, 0, act_, {t, width}));
    BLURR_RETURN_IF_ERROR(RunGemm(kOp, normed.raw(), act_, w.raw(), nullptr, act_, t, width, kdim,
                                  GemmEpilogue::kNone, GemmOutput::kOverwrite, qkv.raw(), act_));
    if (scratch_->data() != base) return absl::InternalError("DecoderLayer: the scratch moved under the op");
    return LaunchSplit(kOp, qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k, v, Tensor());
  }

  // cuBLASLt (or the fallback kernel) with an elementwise epilogue; x_ab in act_, bias in y's dtype.
  absl::Status RunLibraryGemm(absl::string_view op, const void* x_ab, const void* w, const void* bias_y, int64_t m,
                              int64_t n, int64_t k, GemmEpilogue epilogue, bool accumulate, void* y, DType y_dtype) {
    const gpu::Act act = ToAct(epilogue);
    if (k > 0) {
      LtGemmArgs args = LtArgs(m, n, k, w, x_ab, y, y_dtype);
      args.bias = bias_y;
      args.accumulate = accumulate;
      // cuBLASLt's fused GELU is used for bf16 only: f32 applies the exact tanhf kernel below, so
      // f32 results stay within ~1e-6 of the CPU reference.
      args.gelu = epilogue == GemmEpilogue::kGeluTanh && act_ == DType::kBF16;
      absl::StatusOr<LtGemm::Outcome> outcome = lt_->Run(args, stream());
      if (!outcome.ok()) {
        // A cuBLASLt failure may hide a CUDA error (a sticky one poisons the context).
        const absl::Status cuda = ctx_->Check(cudaGetLastError(), absl::StrCat(op, ": after cuBLASLt"));
        return absl::Status(outcome.status().code(),
                            absl::StrCat(op, ": ", outcome.status().message(), cuda.ok() ? "" : "; ",
                                         cuda.ok() ? "" : cuda.message()));
      }
      switch (*outcome) {
        case LtGemm::Outcome::kDone:
        case LtGemm::Outcome::kDoneApplyActivation: {
          const bool post = *outcome == LtGemm::Outcome::kDoneApplyActivation || epilogue == GemmEpilogue::kSilu ||
                            (epilogue == GemmEpilogue::kGeluTanh && !args.gelu);
          if (!post) return absl::OkStatus();
          return WithElementType(y_dtype, [&](auto tag) {
            using T = decltype(tag);
            return Launched(op,
                            gpu::Activation<T>(static_cast<const T*>(y), m * n, act, static_cast<T*>(y), stream()));
          });
        }
        case LtGemm::Outcome::kUnsupported:
          if (!warned_gemm_fallback_) {
            BLURR_LOG(WARNING) << name_ << ": cuBLASLt has no algorithm for a GEMM M=" << m << " N=" << n
                               << " K=" << k << "; using the (slow) fallback kernel for such shapes";
            warned_gemm_fallback_ = true;
          }
          break;
      }
    }
    // K == 0 or no cuBLASLt algorithm: the plain kernel does the whole epilogue.
    return WithElementType(act_, [&](auto ab_tag) {
      using TAB = decltype(ab_tag);
      return WithElementType(y_dtype, [&](auto y_tag) {
        using TY = decltype(y_tag);
        if constexpr (std::is_same_v<TAB, float> && !std::is_same_v<TY, float>) {
          return absl::InternalError(absl::StrCat(op, ": no fallback GEMM for f32 operands into bf16"));
        } else {
          return Launched(op, gpu::GemmFallback<TAB, TY>(static_cast<const TAB*>(x_ab), static_cast<const TAB*>(w),
                                                         static_cast<const TY*>(bias_y), m, n, k, accumulate, act,
                                                         static_cast<TY*>(y), stream()));
        }
      });
    });
  }

  // ---- validation -----------------------------------------------------------------------------
  absl::Status CheckDeviceTensor(absl::string_view op, absl::string_view arg, const Tensor& t) const {
    if (!t.defined()) return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " is undefined"));
    if (t.device() != device_) {
      return absl::InvalidArgumentError(
          absl::StrCat(op, ": ", arg, " must be on ", device_.ToString(), ", got ", t.DebugString()));
    }
    if (t.nbytes() > 0 && reinterpret_cast<uintptr_t>(t.raw()) % DTypeSize(t.dtype()) != 0) {
      return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " (", t.DebugString(), ") at byte offset ",
                                                     t.byte_offset(), " is not aligned to its element size"));
    }
    return absl::OkStatus();
  }

  absl::Status CheckDeviceTensorOf(absl::string_view op, absl::string_view arg, const Tensor& t,
                                   std::initializer_list<DType> dtypes) const {
    BLURR_RETURN_IF_ERROR(CheckDeviceTensor(op, arg, t));
    std::vector<std::string> names;
    for (DType dtype : dtypes) {
      if (t.dtype() == dtype) return absl::OkStatus();
      names.emplace_back(DTypeName(dtype));
    }
    return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " must be ", absl::StrJoin(names, " or "), ", got ",
                                                   DTypeName(t.dtype()), " (", name_, " computes in ",
                                                   DTypeName(act_), ")"));
  }

  absl::Status CheckAct(absl::string_view op, absl::string_view arg, const Tensor& t) const {
    return CheckDeviceTensorOf(op, arg, t, {act_});
  }

  // Gemm's x and y may be F32 whatever the activation dtype (backend.h).
  absl::Status CheckActOrF32(absl::string_view op, absl::string_view arg, const Tensor& t) const {
    if (act_ == DType::kF32) return CheckDeviceTensorOf(op, arg, t, {DType::kF32});
    return CheckDeviceTensorOf(op, arg, t, {act_, DType::kF32});
  }

  static absl::Status CheckHostTensor(absl::string_view op, absl::string_view arg, const Tensor& t) {
    if (!t.defined()) return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " is undefined"));
    if (!t.device().is_cpu()) {
      return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " must be a host tensor, got ", t.DebugString()));
    }
    return absl::OkStatus();
  }

  static absl::Status CheckCopyShapes(absl::string_view op, const Tensor& src, const Tensor& dst) {
    if (src.shape() == dst.shape()) return absl::OkStatus();
    return absl::InvalidArgumentError(absl::StrCat(op, ": shapes differ: src ", ShapeToString(src.shape()), ", dst ",
                                                   ShapeToString(dst.shape())));
  }

  static absl::Status CheckConvertible(absl::string_view op, DType src, DType dst) {
    if (src == dst || (IsFloat(src) && IsFloat(dst))) return absl::OkStatus();
    return absl::InvalidArgumentError(absl::StrCat(op, ": cannot convert ", DTypeName(src), " to ", DTypeName(dst),
                                                   " (only floating dtypes convert; integers must match)"));
  }

  // The tensors of a q | k | v split: q, k, v in act_, positions (when defined) i32.
  absl::Status CheckQkvSplitTensors(absl::string_view op, const Tensor& positions, const Tensor& q, const Tensor& k,
                                    const Tensor& v) const {
    BLURR_RETURN_IF_ERROR(CheckAct(op, "q", q));
    BLURR_RETURN_IF_ERROR(CheckAct(op, "k", k));
    BLURR_RETURN_IF_ERROR(CheckAct(op, "v", v));
    if (!positions.defined()) return absl::OkStatus();
    BLURR_RETURN_IF_ERROR(CheckDeviceTensorOf(op, "positions", positions, {DType::kI32, DType::kU8}));
    if (positions.dtype() == DType::kU8 && !gpu::Aligned16(positions.raw())) {
      return absl::InvalidArgumentError(absl::StrCat(op, ": a RopeTable must be 16-byte aligned"));
    }
    return absl::OkStatus();
  }

  // SplitQkvRope's RoPE source: i32 positions, or a u8 RopeTable of (cos, sin) pairs.
  static const int32_t* RopePositions(const Tensor& positions) {
    return positions.defined() && positions.dtype() == DType::kI32 ? static_cast<const int32_t*>(positions.raw())
                                                                    : nullptr;
  }
  static const double2* RopeRotations(const Tensor& positions) {
    return positions.defined() && positions.dtype() == DType::kU8 ? static_cast<const double2*>(positions.raw())
                                                                   : nullptr;
  }

  // The kernels put the query heads on a grid dimension.
  static absl::Status CheckGridHeads(absl::string_view op, int num_heads) {
    if (num_heads <= 65535) return absl::OkStatus();
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": num_heads must be <= 65535 (a CUDA grid dimension), got ", num_heads));
  }

  // Host -> device. Pageable memory is staged by the driver before cudaMemcpyAsync returns; page-
  // locked memory is read asynchronously, so then wait: the caller may reuse `src` on return.
  absl::Status HostToDevice(absl::string_view op, const void* src, void* dst, size_t bytes) {
    if (bytes <= PinnedStaging::kMaxCopy && !IsPinned(src)) {
      return ctx_->Check(staging_->Copy(src, dst, bytes, stream()), absl::StrCat(op, ": staged cudaMemcpyAsync"));
    }
    BLURR_RETURN_IF_ERROR(
        ctx_->Check(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyHostToDevice, stream()), absl::StrCat(op, ": cudaMemcpyAsync")));
    cudaPointerAttributes attributes = {};
    const cudaError_t query = cudaPointerGetAttributes(&attributes, src);
    if (query != cudaSuccess) {
      (void)cudaGetLastError();
      return absl::OkStatus();  // not memory CUDA knows about: pageable
    }
    if (attributes.type == cudaMemoryTypeHost) {
      return ctx_->Check(cudaStreamSynchronize(stream()), absl::StrCat(op, ": cudaStreamSynchronize (pinned source)"));
    }
    return absl::OkStatus();
  }

  static bool IsPinned(const void* p) {
    cudaPointerAttributes attributes = {};
    if (cudaPointerGetAttributes(&attributes, p) != cudaSuccess) {
      (void)cudaGetLastError();
      return false;
    }
    return attributes.type == cudaMemoryTypeHost;
  }

  // Device -> host, complete on return.
  absl::Status DeviceToHost(absl::string_view op, const void* src, void* dst, size_t bytes) {
    BLURR_RETURN_IF_ERROR(
        ctx_->Check(cudaMemcpyAsync(dst, src, bytes, cudaMemcpyDeviceToHost, stream()), absl::StrCat(op, ": cudaMemcpyAsync")));
    return ctx_->Check(cudaStreamSynchronize(stream()), absl::StrCat(op, ": cudaStreamSynchronize"));
  }

  const Device device_;
  const DType act_;
  const std::string name_;
  const int num_sms_;
  // Destroyed bottom-up: the plans, then the buffers (freed through the context), then the context
  // reference (the last owner, backend, storage or graph, releases the stream and pool).
  std::shared_ptr<DeviceContext> ctx_;
  std::shared_ptr<DeviceStorage> workspace_;
  std::shared_ptr<DeviceStorage> scratch_;
  size_t scratch_bytes_ = 0;
  std::unique_ptr<LtGemm> lt_;
  std::unique_ptr<PinnedStaging> staging_;
  bool lt_autotune_ = true;
  bool lt_split_k_ = true;
  int attention_min_tiles_ = 2;  // BLURR_CUDA_ATTN_MIN_TILES_PER_SPLIT: key tiles per split at least
  bool tc_attention_ = true;
  bool attention_cluster_combine_ = true;  // BLURR_CUDA_ATTN_CLUSTER_COMBINE
  bool attention_batch_ = true;            // BLURR_CUDA_ATTN_BATCH: AttentionBatch as one launch
  int64_t attention_batch_launches_ = 0;
  int attention_cluster_min_blocks_ = gpu::kClusterCombineMinBlocks;  // BLURR_CUDA_ATTN_CLUSTER_MIN_BLOCKS
  int split_residual_ = 4;                 // BLURR_CUDA_SPLIT_RESIDUAL: K slices of o / down (0: off)
  bool warned_gemm_fallback_ = false;
  std::array<cudaEvent_t, kTimeSlots> time_marks_{};  // MarkTime's events (timing enabled)
};

absl::StatusOr<std::unique_ptr<CudaBackend>> CudaBackend::Create(int device_index, DType activation_dtype) {
  if (activation_dtype != DType::kF32 && activation_dtype != DType::kBF16) {
    return absl::InvalidArgumentError(absl::StrCat("CreateCudaBackend: the activation dtype must be f32 or bf16, got ",
                                                   DTypeName(activation_dtype)));
  }
  int count = 0;
  if (cudaError_t e = cudaGetDeviceCount(&count); e != cudaSuccess) {
    (void)cudaGetLastError();
    return absl::UnavailableError(absl::StrCat("CreateCudaBackend: no usable CUDA device (", cudaGetErrorName(e), ": ",
                                               cudaGetErrorString(e), ")"));
  }
  if (count == 0) return absl::UnavailableError("CreateCudaBackend: no CUDA device");
  if (device_index < 0 || device_index >= count) {
    return absl::InvalidArgumentError(absl::StrCat("CreateCudaBackend: device index ", device_index,
                                                   " out of range (", count, " CUDA device(s))"));
  }
  ScopedDevice scoped(device_index);
  cudaDeviceProp prop = {};
  BLURR_RETURN_IF_ERROR(cuda_internal::CudaStatus(cudaGetDeviceProperties(&prop, device_index),
                                                  absl::StrCat("cudaGetDeviceProperties(", device_index, ")")));
  const std::string name = absl::StrCat("cuda:", device_index, " (", prop.name, ")");
  if (cudaError_t e = gpu::CheckKernelImage(); e != cudaSuccess) {
    (void)cudaGetLastError();
    return absl::FailedPreconditionError(absl::StrCat("CreateCudaBackend: ", name, " is compute capability ",
                                                      prop.major, ".", prop.minor,
                                                      " but this build has no machine code for it (built for "
                                                      "CMAKE_CUDA_ARCHITECTURES, sm_90a by default): ",
                                                      cudaGetErrorName(e)));
  }
  BLURR_RETURN_IF_ERROR(cuda_internal::CudaStatus(gpu::InitFusedAttention(),
                                                  absl::StrCat("CreateCudaBackend: ", name,
                                                               ": setting the fused attention's shared memory")));
  std::unique_ptr<CudaBackend> backend(new CudaBackend(device_index, activation_dtype, name, prop.multiProcessorCount));
  BLURR_ASSIGN_OR_RETURN(backend->ctx_, DeviceContext::Create(device_index));
  BLURR_ASSIGN_OR_RETURN(backend->workspace_, AllocateDeviceStorage(backend->ctx_, kWorkspaceBytes, false, false));
  BLURR_ASSIGN_OR_RETURN(backend->scratch_, AllocateDeviceStorage(backend->ctx_, kInitialScratchBytes, false, false));
  backend->scratch_bytes_ = kInitialScratchBytes;
  backend->staging_ = std::make_unique<PinnedStaging>();
  BLURR_RETURN_IF_ERROR(cuda_internal::CudaStatus(backend->staging_->Init(),
                                                  absl::StrCat("CreateCudaBackend: ", name, ": pinned staging")));
  backend->tc_attention_ = EnvSwitch("BLURR_CUDA_TC_ATTENTION", /*default_on=*/true);
  BLURR_ASSIGN_OR_RETURN(backend->split_residual_,
                         EnvInt("BLURR_CUDA_SPLIT_RESIDUAL", backend->split_residual_, 0, 16));
  backend->attention_cluster_combine_ = EnvSwitch("BLURR_CUDA_ATTN_CLUSTER_COMBINE", /*default_on=*/true);
  backend->attention_batch_ = EnvSwitch("BLURR_CUDA_ATTN_BATCH", /*default_on=*/true);
  BLURR_ASSIGN_OR_RETURN(backend->attention_cluster_min_blocks_,
                         EnvInt("BLURR_CUDA_ATTN_CLUSTER_MIN_BLOCKS", backend->attention_cluster_min_blocks_, 1, 65535));
  BLURR_ASSIGN_OR_RETURN(backend->attention_min_tiles_,
                         EnvInt("BLURR_CUDA_ATTN_MIN_TILES_PER_SPLIT", backend->attention_min_tiles_, 1, 64));
  backend->lt_autotune_ = EnvSwitch("BLURR_CUDA_LT_AUTOTUNE", /*default_on=*/true);
  backend->lt_split_k_ = EnvSwitch("BLURR_CUDA_LT_SPLIT_K", /*default_on=*/true);
  BLURR_ASSIGN_OR_RETURN(backend->lt_, LtGemm::Create(backend->workspace_->data(), kWorkspaceBytes,
                                                      backend->lt_autotune_, backend->lt_split_k_));
  for (cudaEvent_t& event : backend->time_marks_) {
    BLURR_RETURN_IF_ERROR(backend->ctx_->Check(cudaEventCreate(&event), "CreateCudaBackend: cudaEventCreate"));
  }
  BLURR_RETURN_IF_ERROR(backend->ctx_->Check(cudaStreamSynchronize(backend->ctx_->stream()),
                                             "CreateCudaBackend: cudaStreamSynchronize"));
  return backend;
}

CudaBackend::~CudaBackend() {
  if (ctx_ == nullptr) return;
  ScopedDevice scoped(device_.index);
  if (ctx_->capturing()) {
    cudaGraph_t graph = nullptr;
    if (cudaStreamEndCapture(stream(), &graph) == cudaSuccess && graph != nullptr) (void)cudaGraphDestroy(graph);
    (void)cudaGetLastError();
    ctx_->SetCapturing(false);
  }
  if (cudaError_t e = cudaStreamSynchronize(stream()); e != cudaSuccess && e != cudaErrorCudartUnloading) {
    BLURR_LOG(ERROR) << name_ << ": synchronizing at teardown: " << cudaGetErrorName(e) << ": "
                     << cudaGetErrorString(e);
  }
  for (cudaEvent_t event : time_marks_) {
    if (event != nullptr) (void)cudaEventDestroy(event);
  }
  lt_.reset();
  staging_.reset();  // after the stream synchronize above: no copy reads the ring any more
  scratch_.reset();
  workspace_.reset();
}

}  // namespace

absl::StatusOr<std::unique_ptr<Backend>> CreateCudaBackend(int device_index, DType activation_dtype) {
  BLURR_ASSIGN_OR_RETURN(std::unique_ptr<CudaBackend> backend, CudaBackend::Create(device_index, activation_dtype));
  return std::unique_ptr<Backend>(std::move(backend));
}

absl::StatusOr<CudaBackendInfo> GetCudaBackendInfo(const Backend& backend) {
  const auto* cuda = dynamic_cast<const CudaBackend*>(&backend);
  if (cuda == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat("GetCudaBackendInfo: ", backend.Name(), " is not a CUDA backend"));
  }
  return cuda->Info();
}

}  // namespace blurr
