// CpuBackend: validates every op's arguments (dtypes, devices and mask values here; shapes, enums
// and scalars through op_checks.h, as every backend does), turns problems into InvalidArgument
// naming the op and the argument, then calls the kernels of cpu_kernels.h.
// Activations and weights are F32 only. Memory is host memory from AllocateHostStorage, wrapped so
// that the backend counts live and peak bytes.
#include "engine/backend/cpu/cpu_backend.h"

#include <algorithm>
#include <atomic>
#include <climits>
#include <cstring>
#include <initializer_list>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "engine/backend/cpu/cpu_kernels.h"
#include "engine/backend/op_checks.h"
#include "engine/core/status.h"

namespace blurr {
namespace {

using op_checks::IsFloat;

// ---- memory accounting ----------------------------------------------------------------------

// Shared between the backend and every storage it made, so a storage may outlive the backend.
struct MemoryCounters {
  std::atomic<size_t> current_bytes{0};
  std::atomic<size_t> peak_bytes{0};
};

class TrackedStorage final : public Storage {
 public:
  TrackedStorage(std::shared_ptr<Storage> inner, std::shared_ptr<MemoryCounters> counters)
      : Storage(inner->data(), inner->bytes(), Device::Cpu()),
        inner_(std::move(inner)),
        counters_(std::move(counters)) {}
  ~TrackedStorage() override { counters_->current_bytes.fetch_sub(bytes(), std::memory_order_relaxed); }

 private:
  std::shared_ptr<Storage> inner_;  // owns the bytes
  std::shared_ptr<MemoryCounters> counters_;
};

// ---- validation helpers ---------------------------------------------------------------------

absl::Status CheckTensor(absl::string_view op, absl::string_view arg, const Tensor& t, DType dtype) {
  if (!t.defined()) return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " is undefined"));
  if (!t.device().is_cpu()) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": ", arg, " must be on cpu, got ", t.DebugString()));
  }
  if (t.dtype() != dtype) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": ", arg, " must be ", DTypeName(dtype), ", got ", DTypeName(t.dtype()),
                     dtype == DType::kF32 ? " (the cpu backend computes in f32 only)" : ""));
  }
  return absl::OkStatus();
}

absl::Status CheckF32(absl::string_view op, absl::string_view arg, const Tensor& t) {
  return CheckTensor(op, arg, t, DType::kF32);
}

// A u8 RopeTable on the cpu, read as doubles: 8-byte aligned.
absl::Status CheckRopeTableTensor(absl::string_view op, absl::string_view arg, const Tensor& table) {
  BLURR_RETURN_IF_ERROR(CheckTensor(op, arg, table, DType::kU8));
  if (reinterpret_cast<uintptr_t>(table.raw()) % alignof(double) != 0) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": a RopeTable must be 8-byte aligned"));
  }
  return absl::OkStatus();
}

// RoPE's positions: i32 positions, or a u8 RopeTable.
absl::Status CheckRopeInput(absl::string_view op, const Tensor& positions) {
  if (positions.defined() && positions.dtype() == DType::kU8) {
    return CheckRopeTableTensor(op, "positions (a RopeTable)", positions);
  }
  return CheckTensor(op, "positions", positions, DType::kI32);
}

// sgemm takes int dimensions.
absl::Status CheckBlasDims(absl::string_view op, std::initializer_list<int64_t> dims) {
  for (int64_t d : dims) {
    if (d > INT_MAX) {
      return absl::InvalidArgumentError(absl::StrCat(op, ": dimension ", d, " exceeds the BLAS int range"));
    }
  }
  return absl::OkStatus();
}

// Copies src into dst (equal shapes), converting between floating dtypes; integers must match.
absl::Status ConvertCopy(absl::string_view op, const Tensor& src, const Tensor& dst) {
  if (!src.defined()) return absl::InvalidArgumentError(absl::StrCat(op, ": src is undefined"));
  if (!dst.defined()) return absl::InvalidArgumentError(absl::StrCat(op, ": dst is undefined"));
  if (!src.device().is_cpu() || !dst.device().is_cpu()) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": both tensors must be on cpu, got ", src.DebugString(), " and ", dst.DebugString()));
  }
  if (src.shape() != dst.shape()) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": shapes differ: src ", ShapeToString(src.shape()), ", dst ", ShapeToString(dst.shape())));
  }
  if (src.dtype() == dst.dtype()) {
    std::memmove(dst.raw(), src.raw(), src.nbytes());
    return absl::OkStatus();
  }
  if (!IsFloat(src.dtype()) || !IsFloat(dst.dtype())) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": cannot convert ", DTypeName(src.dtype()), " to ",
                                                   DTypeName(dst.dtype()),
                                                   " (only floating dtypes convert; integers must match)"));
  }
  const size_t count = static_cast<size_t>(src.numel());
  if (src.dtype() == DType::kF32) {
    ConvertFromFloat(src.data<float>(), dst.dtype(), dst.raw(), count);
  } else if (dst.dtype() == DType::kF32) {
    ConvertToFloat(src.dtype(), src.raw(), dst.data<float>(), count);
  } else {  // bf16 <-> f16 through a small float buffer
    constexpr size_t kChunk = 4096;
    float buffer[kChunk];
    const size_t src_size = DTypeSize(src.dtype());
    const size_t dst_size = DTypeSize(dst.dtype());
    for (size_t begin = 0; begin < count; begin += kChunk) {
      const size_t n = std::min(kChunk, count - begin);
      ConvertToFloat(src.dtype(), static_cast<const char*>(src.raw()) + begin * src_size, buffer, n);
      ConvertFromFloat(buffer, dst.dtype(), static_cast<char*>(dst.raw()) + begin * dst_size, n);
    }
  }
  return absl::OkStatus();
}

// ---- the backend ------------------------------------------------------------------------------

class CpuBackend final : public Backend {
 public:
  CpuBackend() : counters_(std::make_shared<MemoryCounters>()) {}

  std::string Name() const override { return "cpu"; }
  Device device() const override { return Device::Cpu(); }
  DType activation_dtype() const override { return DType::kF32; }

  absl::StatusOr<std::shared_ptr<Storage>> AllocateStorage(size_t bytes) override {
    BLURR_ASSIGN_OR_RETURN(std::shared_ptr<Storage> inner, AllocateHostStorage(bytes));
    const size_t now = counters_->current_bytes.fetch_add(bytes, std::memory_order_relaxed) + bytes;
    size_t peak = counters_->peak_bytes.load(std::memory_order_relaxed);
    while (peak < now && !counters_->peak_bytes.compare_exchange_weak(peak, now, std::memory_order_relaxed)) {
    }
    return std::shared_ptr<Storage>(std::make_shared<TrackedStorage>(std::move(inner), counters_));
  }

  BackendMemoryStats MemoryStats() const override {
    BackendMemoryStats stats;
    stats.current_bytes = counters_->current_bytes.load(std::memory_order_relaxed);
    stats.peak_bytes = counters_->peak_bytes.load(std::memory_order_relaxed);
    return stats;
  }

  absl::Status CopyFromHost(const Tensor& host_src, const Tensor& dst) override {
    return ConvertCopy("CopyFromHost", host_src, dst);
  }

  absl::Status CopyBytesFromHost(const void* src, const Tensor& dst) override {
    if (!dst.defined()) return absl::InvalidArgumentError("CopyBytesFromHost: dst is undefined");
    if (!dst.device().is_cpu()) {
      return absl::InvalidArgumentError(absl::StrCat("CopyBytesFromHost: dst must be on cpu, got ", dst.DebugString()));
    }
    if (dst.nbytes() == 0) return absl::OkStatus();
    if (src == nullptr) return absl::InvalidArgumentError("CopyBytesFromHost: src is null");
    std::memmove(dst.raw(), src, dst.nbytes());
    return absl::OkStatus();
  }

  absl::Status CopyToHost(const Tensor& src, const Tensor& host_dst) override {
    return ConvertCopy("CopyToHost", src, host_dst);
  }

  absl::Status Copy(const Tensor& src, const Tensor& dst) override {
    if (src.defined() && dst.defined() && src.dtype() != dst.dtype()) {
      return absl::InvalidArgumentError(
          absl::StrCat("Copy: dtypes differ: src ", DTypeName(src.dtype()), ", dst ", DTypeName(dst.dtype())));
    }
    return ConvertCopy("Copy", src, dst);
  }

  absl::Status Synchronize() override { return absl::OkStatus(); }

  absl::Status Gemm(const Tensor& x, const Tensor& w, const Tensor& bias, GemmEpilogue epilogue, GemmOutput output,
                    const Tensor& y) override {
    BLURR_RETURN_IF_ERROR(CheckF32("Gemm", "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32("Gemm", "w", w));
    BLURR_RETURN_IF_ERROR(CheckF32("Gemm", "y", y));
    if (bias.defined()) BLURR_RETURN_IF_ERROR(CheckF32("Gemm", "bias", bias));
    op_checks::GemmShape s;
    BLURR_RETURN_IF_ERROR(op_checks::CheckGemm("Gemm", x, w, bias, epilogue, output, y, &s));
    const int64_t m = s.m, n = s.n, k = s.k;
    BLURR_RETURN_IF_ERROR(CheckBlasDims("Gemm", {m, n, k}));
    if (epilogue == GemmEpilogue::kGeluTanhGate) {
      std::vector<float> h(static_cast<size_t>(m * n));
      cpu::Gemm(x.data<float>(), w.data<float>(), bias.defined() ? bias.data<float>() : nullptr, m, n, k,
                GemmEpilogue::kNone, GemmOutput::kOverwrite, h.data());
      cpu::GeluTanhGate(h.data(), m, s.out_n, y.data<float>());
      return absl::OkStatus();
    }
    cpu::Gemm(x.data<float>(), w.data<float>(), bias.defined() ? bias.data<float>() : nullptr, m, n, k, epilogue,
              output, y.data<float>());
    return absl::OkStatus();
  }

  absl::Status RmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& bias,
                           GemmEpilogue epilogue, const Tensor& y) override {
    constexpr absl::string_view kOp = "RmsNormGemm";
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "norm_w", norm_w));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "y", y));
    if (bias.defined()) BLURR_RETURN_IF_ERROR(CheckF32(kOp, "bias", bias));
    op_checks::GemmShape s;
    BLURR_RETURN_IF_ERROR(op_checks::CheckRmsNormGemm(x, norm_w, eps, w, bias, epilogue, y, &s));
    BLURR_RETURN_IF_ERROR(CheckBlasDims(kOp, {s.m, s.n, s.k}));
    BLURR_ASSIGN_OR_RETURN(Tensor h, Tensor::Host(DType::kF32, {s.m, s.k}));
    cpu::RmsNorm(x.data<float>(), norm_w.data<float>(), eps, s.m, s.k, h.data<float>());
    return Gemm(h, w, bias, epilogue, GemmOutput::kOverwrite, y);
  }

  absl::Status RmsNormQkvRope(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                              const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                              float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) override {
    constexpr absl::string_view kOp = "RmsNormQkvRope";
    BLURR_RETURN_IF_ERROR(CheckRopeInput(kOp, positions));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "norm_w", norm_w));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "q", q));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "k", k));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "v", v));
    BLURR_RETURN_IF_ERROR(op_checks::CheckRmsNormQkvRope(x, norm_w, eps, w, positions, num_heads, num_kv_heads,
                                                         head_dim, max_wavelength, q, k, v));
    // The two ops it is defined as (they check again, under their own names).
    BLURR_ASSIGN_OR_RETURN(Tensor qkv, Tensor::Host(DType::kF32, {x.dim(0), w.dim(0)}));
    BLURR_RETURN_IF_ERROR(RmsNormGemm(x, norm_w, eps, w, Tensor(), GemmEpilogue::kNone, qkv));
    return SplitQkvRope(qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k, v);
  }

  absl::Status RmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& out) override {
    BLURR_RETURN_IF_ERROR(CheckF32("RmsNorm", "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32("RmsNorm", "w", w));
    BLURR_RETURN_IF_ERROR(CheckF32("RmsNorm", "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckRmsNorm(x, w, eps, out));
    cpu::RmsNorm(x.data<float>(), w.data<float>(), eps, x.dim(0), x.dim(1), out.data<float>());
    return absl::OkStatus();
  }

  absl::Status LayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps, const Tensor& out) override {
    BLURR_RETURN_IF_ERROR(CheckF32("LayerNorm", "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32("LayerNorm", "w", w));
    BLURR_RETURN_IF_ERROR(CheckF32("LayerNorm", "b", b));
    BLURR_RETURN_IF_ERROR(CheckF32("LayerNorm", "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckLayerNorm(x, w, b, eps, out));
    cpu::LayerNorm(x.data<float>(), w.data<float>(), b.data<float>(), eps, x.dim(0), x.dim(1), out.data<float>());
    return absl::OkStatus();
  }

  absl::Status Add(const Tensor& a, const Tensor& b, const Tensor& out) override {
    BLURR_RETURN_IF_ERROR(CheckF32("Add", "a", a));
    BLURR_RETURN_IF_ERROR(CheckF32("Add", "b", b));
    BLURR_RETURN_IF_ERROR(CheckF32("Add", "out", out));
    op_checks::AddShape s;
    BLURR_RETURN_IF_ERROR(op_checks::CheckAdd(a, b, out, &s));
    // b is one row either way: [C] broadcast, or a's shape walked as a single [1, numel] row.
    cpu::Add(a.data<float>(), b.data<float>(), s.rows, s.cols, 1, out.data<float>());
    return absl::OkStatus();
  }

  absl::Status SplitQkvRope(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                            float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) override {
    constexpr absl::string_view kOp = "SplitQkvRope";
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "qkv", qkv));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "q", q));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "k", k));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "v", v));
    if (positions.defined()) BLURR_RETURN_IF_ERROR(CheckRopeInput(kOp, positions));
    BLURR_RETURN_IF_ERROR(
        op_checks::CheckSplitQkvRope(qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k, v));
    const int64_t t = qkv.dim(0);
    const bool table = positions.defined() && positions.dtype() == DType::kU8;
    cpu::SplitQkvRope(qkv.data<float>(), positions.defined() && !table ? positions.data<int32_t>() : nullptr,
                      table ? static_cast<const double*>(positions.raw()) : nullptr, t, num_heads, num_kv_heads,
                      head_dim, max_wavelength, q.data<float>(), k.data<float>(), v.data<float>());
    return absl::OkStatus();
  }

  absl::Status SplitQkvRopeScatter(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                                   int head_dim, float max_wavelength, const Tensor& q, const Tensor& k_cache,
                                   const Tensor& v_cache, const Tensor& kv_rows) override {
    constexpr absl::string_view kOp = "SplitQkvRopeScatter";
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "qkv", qkv));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "q", q));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "k_cache", k_cache));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "v_cache", v_cache));
    BLURR_RETURN_IF_ERROR(CheckTensor(kOp, "kv_rows", kv_rows, DType::kI32));
    if (positions.defined()) BLURR_RETURN_IF_ERROR(CheckRopeInput(kOp, positions));
    BLURR_RETURN_IF_ERROR(op_checks::CheckSplitQkvRopeScatter(qkv, positions, num_heads, num_kv_heads, head_dim,
                                                              max_wavelength, q, k_cache, v_cache, kv_rows));
    const int64_t t = qkv.dim(0);
    const int64_t tk = k_cache.dim(0);
    const int32_t* rows = kv_rows.data<int32_t>();
    std::vector<bool> taken(static_cast<size_t>(tk), false);
    for (int64_t r = 0; r < t; ++r) {
      if (rows[r] < 0 || rows[r] >= tk || taken[rows[r]]) {
        return absl::InvalidArgumentError(absl::StrCat(kOp, ": kv_rows[", r, "] = ", rows[r],
                                                       rows[r] >= 0 && rows[r] < tk ? " is repeated" : "",
                                                       "; the rows must be distinct rows of a cache of ", tk));
      }
      taken[rows[r]] = true;
    }
    const bool table = positions.defined() && positions.dtype() == DType::kU8;
    cpu::SplitQkvRope(qkv.data<float>(), positions.defined() && !table ? positions.data<int32_t>() : nullptr,
                      table ? static_cast<const double*>(positions.raw()) : nullptr, t, num_heads, num_kv_heads,
                      head_dim, max_wavelength, q.data<float>(), k_cache.data<float>(), v_cache.data<float>(), rows);
    return absl::OkStatus();
  }

  absl::Status RopeTable(const Tensor& positions, int head_dim, float max_wavelength, const Tensor& table) override {
    constexpr absl::string_view kOp = "RopeTable";
    BLURR_RETURN_IF_ERROR(CheckTensor(kOp, "positions", positions, DType::kI32));
    BLURR_RETURN_IF_ERROR(CheckRopeTableTensor(kOp, "table", table));
    BLURR_RETURN_IF_ERROR(op_checks::CheckRopeTable(positions, head_dim, max_wavelength, table));
    cpu::RopeTable(positions.data<int32_t>(), positions.dim(0), head_dim, max_wavelength,
                   static_cast<double*>(table.raw()));
    return absl::OkStatus();
  }

  absl::Status GeluTanhGate(const Tensor& gate_up, const Tensor& out) override {
    BLURR_RETURN_IF_ERROR(CheckF32("GeluTanhGate", "gate_up", gate_up));
    BLURR_RETURN_IF_ERROR(CheckF32("GeluTanhGate", "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckGeluTanhGate(gate_up, out));
    const int64_t m = gate_up.dim(0), f = gate_up.dim(1) / 2;
    cpu::GeluTanhGate(gate_up.data<float>(), m, f, out.data<float>());
    return absl::OkStatus();
  }

  absl::Status Activation(const Tensor& x, GemmEpilogue act, const Tensor& out) override {
    BLURR_RETURN_IF_ERROR(CheckF32("Activation", "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32("Activation", "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckActivation(x, act, out));
    cpu::Activation(x.data<float>(), x.numel(), act, out.data<float>());
    return absl::OkStatus();
  }

  absl::Status Softmax(const Tensor& x, const Tensor& out) override {
    BLURR_RETURN_IF_ERROR(CheckF32("Softmax", "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32("Softmax", "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckSoftmax(x, out));
    cpu::Softmax(x.data<float>(), x.dim(0), x.dim(1), out.data<float>());
    return absl::OkStatus();
  }

  absl::Status Attention(const Tensor& q, const Tensor& k, const Tensor& v, const AttentionMask& mask, int num_heads,
                         int num_kv_heads, int head_dim, float scale, AttentionImpl impl, const Tensor& out) override {
    constexpr absl::string_view kOp = "Attention";
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "q", q));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "k", k));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "v", v));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(CheckTensor(kOp, "mask.kv_len", mask.kv_len, DType::kI32));
    if (mask.key_valid.defined()) {
      BLURR_RETURN_IF_ERROR(CheckTensor(kOp, "mask.key_valid", mask.key_valid, DType::kU8));
    }
    BLURR_RETURN_IF_ERROR(
        op_checks::CheckAttention(q, k, v, mask, num_heads, num_kv_heads, head_dim, scale, impl, out));
    const int64_t tq = q.dim(0), tk = k.dim(0);
    const int32_t* kv_len = mask.kv_len.data<int32_t>();
    for (int64_t i = 0; i < tq; ++i) {
      if (kv_len[i] < 0 || kv_len[i] > tk) {
        return absl::InvalidArgumentError(
            absl::StrCat(kOp, ": mask.kv_len[", i, "] = ", kv_len[i], " is outside [0, Tk=", tk, "]"));
      }
    }
    BLURR_RETURN_IF_ERROR(CheckBlasDims(kOp, {tq, tk, q.dim(1), k.dim(1)}));
    // The reference computes both implementations as materialized scores.
    cpu::Attention(q.data<float>(), k.data<float>(), v.data<float>(), kv_len,
                   mask.key_valid.defined() ? mask.key_valid.data<uint8_t>() : nullptr, tq, tk, num_heads, num_kv_heads,
                   head_dim, scale, out.data<float>());
    return absl::OkStatus();
  }

  absl::Status PatchEmbed(const Tensor& images, const Tensor& w, const Tensor& b, const Tensor& pos,
                          const Tensor& out) override {
    constexpr absl::string_view kOp = "PatchEmbed";
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "images", images));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "w", w));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "b", b));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "pos", pos));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "out", out));
    op_checks::PatchEmbedShape s;
    BLURR_RETURN_IF_ERROR(op_checks::CheckPatchEmbed(images, w, b, pos, out, &s));
    BLURR_RETURN_IF_ERROR(CheckBlasDims(kOp, {s.n * s.tokens, s.d, 3 * s.p * s.p}));
    cpu::PatchEmbed(images.data<float>(), w.data<float>(), b.data<float>(), pos.data<float>(), s.n, s.s, s.p, s.d,
                    out.data<float>());
    return absl::OkStatus();
  }

  absl::Status ResizeWithPad(const Tensor& rgb, const Tensor& out) override {
    constexpr absl::string_view kOp = "ResizeWithPad";
    BLURR_RETURN_IF_ERROR(CheckTensor(kOp, "rgb", rgb, DType::kU8));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckResizeWithPad(rgb, out));
    cpu::ResizeWithPad(rgb.data<uint8_t>(), rgb.dim(0), rgb.dim(1), out.dim(1), out.data<float>());
    return absl::OkStatus();
  }

  absl::Status TimeEmbedding(const Tensor& times, float min_period, float max_period, const Tensor& out) override {
    constexpr absl::string_view kOp = "TimeEmbedding";
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "times", times));
    BLURR_RETURN_IF_ERROR(CheckF32(kOp, "out", out));
    BLURR_RETURN_IF_ERROR(op_checks::CheckTimeEmbedding(times, min_period, max_period, out));
    cpu::TimeEmbedding(times.data<float>(), times.dim(0), out.dim(1), min_period, max_period, out.data<float>());
    return absl::OkStatus();
  }

  absl::Status EulerUpdate(const Tensor& x, const Tensor& v, float dt) override {
    BLURR_RETURN_IF_ERROR(CheckF32("EulerUpdate", "x", x));
    BLURR_RETURN_IF_ERROR(CheckF32("EulerUpdate", "v", v));
    BLURR_RETURN_IF_ERROR(op_checks::CheckEulerUpdate(x, v));
    cpu::EulerUpdate(x.data<float>(), v.data<float>(), x.numel(), dt);
    return absl::OkStatus();
  }

 private:
  std::shared_ptr<MemoryCounters> counters_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<Backend>> CreateCpuBackend() {
  return std::unique_ptr<Backend>(std::make_unique<CpuBackend>());
}

}  // namespace blurr
