#include "engine/backend/backend.h"

#include <utility>

#include "absl/strings/str_cat.h"
#include "engine/backend/op_checks.h"
#include "engine/core/status.h"

namespace blurr {

absl::StatusOr<Tensor> Backend::Allocate(DType dtype, Shape shape) {
  for (int64_t d : shape) {
    if (d < 0) return absl::InvalidArgumentError("Allocate: negative dimension in " + ShapeToString(shape));
  }
  const size_t bytes = static_cast<size_t>(ShapeNumel(shape)) * DTypeSize(dtype);
  BLURR_ASSIGN_OR_RETURN(std::shared_ptr<Storage> storage, AllocateStorage(bytes));
  return Tensor::FromStorage(std::move(storage), 0, dtype, std::move(shape));
}

namespace {

absl::Status CheckTimeSlot(absl::string_view op, int slot) {
  if (slot < 0 || slot >= Backend::kTimeSlots) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": slot must be in [0, ", Backend::kTimeSlots, "), got ", slot));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status Backend::MarkTime(int slot) {
  BLURR_RETURN_IF_ERROR(CheckTimeSlot("MarkTime", slot));
  BLURR_RETURN_IF_ERROR(RecordMark(slot));
  marked_[slot] = true;
  return absl::OkStatus();
}

absl::StatusOr<double> Backend::SecondsBetween(int from_slot, int to_slot) {
  BLURR_RETURN_IF_ERROR(CheckTimeSlot("SecondsBetween", from_slot));
  BLURR_RETURN_IF_ERROR(CheckTimeSlot("SecondsBetween", to_slot));
  if (!marked_[from_slot] || !marked_[to_slot]) {
    return absl::FailedPreconditionError("SecondsBetween: a slot was never marked");
  }
  return MarkSeconds(from_slot, to_slot);
}

absl::Status Backend::CopyMany(absl::Span<const CopyPair> copies) {
  auto bytes_of = [](const Tensor& t) {
    const char* p = static_cast<const char*>(t.raw());
    return std::pair<const char*, const char*>(p, p + t.nbytes());
  };
  auto overlap = [](std::pair<const char*, const char*> a, std::pair<const char*, const char*> b) {
    return a.first < b.second && b.first < a.second;
  };
  for (size_t i = 0; i < copies.size(); ++i) {
    if (!copies[i].src.defined() || !copies[i].dst.defined()) {
      return absl::InvalidArgumentError(absl::StrCat("CopyMany: copy ", i, " has an undefined tensor"));
    }
  }
  for (size_t i = 0; i < copies.size(); ++i) {
    const auto dst = bytes_of(copies[i].dst);
    if (dst.first == dst.second) continue;
    for (size_t j = 0; j < copies.size(); ++j) {
      if (j == i) continue;
      if (overlap(dst, bytes_of(copies[j].dst)) || overlap(dst, bytes_of(copies[j].src))) {
        return absl::InvalidArgumentError(absl::StrCat("CopyMany: the dst of copy ", i, " overlaps copy ", j,
                                                       " (copies run together: give each its own bytes)"));
      }
    }
  }
  return CopyManyChecked(copies);
}

absl::Status Backend::AttentionBatch(absl::Span<const AttentionProblem> problems, int num_heads, int num_kv_heads,
                                     int head_dim, float scale, AttentionImpl impl) {
  for (const AttentionProblem& p : problems) {
    BLURR_RETURN_IF_ERROR(Attention(p.q, p.k, p.v, p.mask, num_heads, num_kv_heads, head_dim, scale, impl, p.out));
  }
  return absl::OkStatus();
}

absl::Status Backend::DecoderLayer(const DecoderLayerOp& op) {
  BLURR_RETURN_IF_ERROR(op_checks::CheckDecoderLayerRows(op));
  const int64_t t = op.x.dim(0);
  const Tensor k_rows = op.k_cache.Slice(op.cache_row0, op.cache_row0 + t);
  const Tensor v_rows = op.v_cache.Slice(op.cache_row0, op.cache_row0 + t);
  BLURR_RETURN_IF_ERROR(RmsNormQkvRope(op.x, op.attn_norm, op.eps, op.qkv_w, op.positions, op.num_heads,
                                       op.num_kv_heads, op.head_dim, op.max_wavelength, op.q, k_rows, v_rows));
  BLURR_RETURN_IF_ERROR(Attention(op.q, op.k_cache.Slice(0, op.key_rows), op.v_cache.Slice(0, op.key_rows), op.mask,
                                  op.num_heads, op.num_kv_heads, op.head_dim, op.scale, op.attention, op.attn));
  BLURR_RETURN_IF_ERROR(Gemm(op.attn, op.o_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, op.x));
  BLURR_RETURN_IF_ERROR(RmsNormGemm(op.x, op.ffw_norm, op.eps, op.gate_up_w, Tensor(), GemmEpilogue::kGeluTanhGate,
                                    op.act));
  return Gemm(op.act, op.down_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, op.x);
}

absl::Status Backend::CopyManyChecked(absl::Span<const CopyPair> copies) {
  for (const CopyPair& c : copies) BLURR_RETURN_IF_ERROR(Copy(c.src, c.dst));
  return absl::OkStatus();
}

absl::Status Backend::RecordMark(int slot) {
  BLURR_RETURN_IF_ERROR(Synchronize());
  host_marks_[slot] = std::chrono::steady_clock::now();
  return absl::OkStatus();
}

absl::StatusOr<double> Backend::MarkSeconds(int from_slot, int to_slot) {
  return std::chrono::duration<double>(host_marks_[to_slot] - host_marks_[from_slot]).count();
}

}  // namespace blurr
