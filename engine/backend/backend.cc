#include "engine/backend/backend.h"

#include <algorithm>
#include <utility>
#include <vector>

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
  for (size_t i = 0; i < copies.size(); ++i) {
    if (!copies[i].src.defined() || !copies[i].dst.defined()) {
      return absl::InvalidArgumentError(absl::StrCat("CopyMany: copy ", i, " has an undefined tensor"));
    }
  }
  // Every dst must be disjoint from every other copy's dst and src (they run together). Checked on
  // sorted ranges, O(n log n): a batch of 16 copies ~600 cache blocks (18 layers x K, V x 16), and
  // a check of all pairs took milliseconds of host time while the device waited for the copies.
  struct Range {
    const char* begin;
    const char* end;
    size_t copy;
  };
  auto range_of = [](const Tensor& t, size_t copy) {
    const char* p = static_cast<const char*>(t.raw());
    return Range{p, p + t.nbytes(), copy};
  };
  std::vector<Range> dsts;
  dsts.reserve(copies.size());
  for (size_t i = 0; i < copies.size(); ++i) {
    const Range d = range_of(copies[i].dst, i);
    if (d.begin != d.end) dsts.push_back(d);
  }
  std::sort(dsts.begin(), dsts.end(), [](const Range& x, const Range& y) { return x.begin < y.begin; });
  auto overlapping = [](size_t dst_copy, size_t other) {
    return absl::InvalidArgumentError(absl::StrCat("CopyMany: the dst of copy ", dst_copy, " overlaps copy ", other,
                                                   " (copies run together: give each its own bytes)"));
  };
  // Sorted by start, two dsts overlap iff one starts before the farthest end seen so far.
  size_t reach = 0;
  for (size_t k = 1; k < dsts.size(); ++k) {
    if (dsts[k].begin < dsts[reach].end) {
      return overlapping(std::min(dsts[k].copy, dsts[reach].copy), std::max(dsts[k].copy, dsts[reach].copy));
    }
    if (dsts[k].end > dsts[reach].end) reach = k;
  }
  // Disjoint and sorted by start, the dsts are sorted by end too: those a src overlaps are a run
  // from the first that ends after the src begins.
  for (size_t j = 0; j < copies.size(); ++j) {
    const Range src = range_of(copies[j].src, j);
    if (src.begin == src.end) continue;
    auto it = std::upper_bound(dsts.begin(), dsts.end(), src.begin,
                               [](const char* p, const Range& d) { return p < d.end; });
    for (; it != dsts.end() && it->begin < src.end; ++it) {
      if (it->copy != j) return overlapping(it->copy, j);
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

absl::Status Backend::AttentionOfQkv(const Tensor& qkv, int64_t problems, const AttentionMask& mask, int num_heads,
                                     int num_kv_heads, int head_dim, float scale, AttentionImpl impl, const Tensor& q,
                                     const Tensor& k, const Tensor& v, const Tensor& out) {
  BLURR_RETURN_IF_ERROR(op_checks::CheckAttentionOfQkv(qkv, problems, mask, num_heads, num_kv_heads, head_dim, scale,
                                                       impl, q, k, v, out));
  BLURR_RETURN_IF_ERROR(SplitQkvRope(qkv, Tensor(), num_heads, num_kv_heads, head_dim, 0.0f, q, k, v));
  const int64_t t = qkv.dim(0) / problems;
  std::vector<AttentionProblem> list;
  list.reserve(static_cast<size_t>(problems));
  for (int64_t i = 0; i < problems; ++i) {
    list.push_back({q.Slice(i * t, (i + 1) * t), k.Slice(i * t, (i + 1) * t), v.Slice(i * t, (i + 1) * t), mask,
                    out.Slice(i * t, (i + 1) * t)});
  }
  return AttentionBatch(list, num_heads, num_kv_heads, head_dim, scale, impl);
}

absl::Status Backend::GemmResidualNorm(const Tensor& in, const Tensor& w, const Tensor& bias, const Tensor& x,
                                       const Tensor& norm_w, const Tensor& norm_b, float eps, const Tensor& out) {
  // Every argument is checked before x changes.
  BLURR_RETURN_IF_ERROR(op_checks::CheckGemmResidualNorm(in, w, bias, x, norm_w, norm_b, eps, out));
  BLURR_RETURN_IF_ERROR(Gemm(in, w, bias, GemmEpilogue::kNone, GemmOutput::kAccumulate, x));
  if (!norm_w.defined()) return absl::OkStatus();
  return norm_b.defined() ? LayerNorm(x, norm_w, norm_b, eps, out) : RmsNorm(x, norm_w, eps, out);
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
  // h_ready is not used here (the first op normalizes x itself); next_attn_norm is honored.
  return GemmResidualNorm(op.act, op.down_w, Tensor(), op.x, op.next_attn_norm, Tensor(), op.eps, op.h);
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
