#include "engine/backend/op_checks.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "engine/core/status.h"

namespace blurr::op_checks {

bool IsFloat(DType dtype) {
  switch (dtype) {
    case DType::kF32:
    case DType::kBF16:
    case DType::kF16:
      return true;
    case DType::kI32:
    case DType::kU8:
      return false;
  }
  return false;
}

bool IsKnown(GemmEpilogue epilogue) {
  switch (epilogue) {
    case GemmEpilogue::kNone:
    case GemmEpilogue::kGeluTanh:
    case GemmEpilogue::kSilu:
    case GemmEpilogue::kGeluTanhGate:
      return true;
  }
  return false;
}

bool IsElementwise(GemmEpilogue epilogue) { return IsKnown(epilogue) && epilogue != GemmEpilogue::kGeluTanhGate; }

bool IsKnown(GemmOutput output) {
  switch (output) {
    case GemmOutput::kOverwrite:
    case GemmOutput::kAccumulate:
      return true;
  }
  return false;
}

bool IsKnown(AttentionImpl impl) {
  switch (impl) {
    case AttentionImpl::kNaive:
    case AttentionImpl::kFused:
      return true;
  }
  return false;
}

bool HasShape(const Tensor& t, std::initializer_list<int64_t> dims) {
  if (t.rank() != static_cast<int>(dims.size())) return false;
  int i = 0;
  for (int64_t d : dims) {
    if (d != kAnyDim && t.dim(i) != d) return false;
    ++i;
  }
  return true;
}

absl::Status ShapeError(absl::string_view op, absl::string_view arg, absl::string_view expected, const Tensor& t) {
  return absl::InvalidArgumentError(
      absl::StrCat(op, ": ", arg, " must be ", expected, ", got ", ShapeToString(t.shape())));
}

namespace {

// num_heads >= min_heads (SplitQkvRope allows 0, a K/V-only projection; Attention needs 1),
// num_kv_heads >= 1, head_dim >= 1.
absl::Status CheckHeads(absl::string_view op, int num_heads, int min_heads, int num_kv_heads, int head_dim) {
  if (num_heads < min_heads || num_kv_heads <= 0 || head_dim <= 0) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": need num_heads >= ", min_heads, ", num_kv_heads >= 1 and ",
                                                   "head_dim >= 1, got ", num_heads, ", ", num_kv_heads, ", ",
                                                   head_dim));
  }
  return absl::OkStatus();
}

// The width of a fused q | k | v projection: (NH + 2·NKV)·HD.
int64_t QkvWidth(int num_heads, int num_kv_heads, int head_dim) {
  return (int64_t{num_heads} + 2 * int64_t{num_kv_heads}) * head_dim;
}

// The heads (num_heads >= min_heads) and a fused projection qkv [rows, (NH + 2·NKV)·HD] (`rows`
// names its row count in the message).
absl::Status CheckQkvProjection(absl::string_view op, const Tensor& qkv, absl::string_view rows, int num_heads,
                                int min_heads, int num_kv_heads, int head_dim) {
  BLURR_RETURN_IF_ERROR(CheckHeads(op, num_heads, min_heads, num_kv_heads, head_dim));
  const int64_t width = QkvWidth(num_heads, num_kv_heads, head_dim);
  if (!HasShape(qkv, {kAnyDim, width})) {
    return ShapeError(op, "qkv", absl::StrCat("[", rows, ", (NH + 2·NKV)·HD=", width, "]"), qkv);
  }
  return absl::OkStatus();
}

// The outputs of a q | k | v split for T rows: q [T, NH·HD], k, v [T, NKV·HD].
absl::Status CheckQkvOutputs(absl::string_view op, int64_t t, int num_heads, int num_kv_heads, int head_dim,
                             const Tensor& q, const Tensor& k, const Tensor& v) {
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  if (!HasShape(q, {t, q_width})) return ShapeError(op, "q", absl::StrCat("[T=", t, ", NH·HD=", q_width, "]"), q);
  if (!HasShape(k, {t, kv_width})) return ShapeError(op, "k", absl::StrCat("[T=", t, ", NKV·HD=", kv_width, "]"), k);
  if (!HasShape(v, {t, kv_width})) return ShapeError(op, "v", absl::StrCat("[T=", t, ", NKV·HD=", kv_width, "]"), v);
  return absl::OkStatus();
}

// RoPE's arguments for T rows: positions i32 [T] or a RopeTable u8 [T, HD/2·16], an even
// head_dim, a positive finite max_wavelength.
absl::Status CheckRope(absl::string_view op, int64_t t, const Tensor& positions, int head_dim, float max_wavelength) {
  if (positions.dtype() == DType::kU8) {
    const int64_t bytes = Backend::RopeTableBytes(head_dim);
    if (!HasShape(positions, {t, bytes})) {
      return ShapeError(op, "positions (a RopeTable)", absl::StrCat("[T=", t, ", HD/2·16=", bytes, "]"), positions);
    }
  } else if (positions.dtype() != DType::kI32) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": positions must be i32 positions or a u8 RopeTable, got ",
                                                   DTypeName(positions.dtype())));
  } else if (!HasShape(positions, {t})) {
    return ShapeError(op, "positions", absl::StrCat("[T=", t, "]"), positions);
  }
  if (head_dim % 2 != 0) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": RoPE needs an even head_dim, got ", head_dim));
  }
  if (!(max_wavelength > 0.0f) || !std::isfinite(max_wavelength)) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": max_wavelength must be positive and finite, got ", max_wavelength));
  }
  return absl::OkStatus();
}

// The norms' variance offset: finite and >= 0.
absl::Status CheckEps(absl::string_view op, float eps) {
  if (!(eps >= 0.0f) || !std::isfinite(eps)) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": eps must be >= 0 and finite, got ", eps));
  }
  return absl::OkStatus();
}

// The RMSNorm folded into a projection of x [M, K]: norm_w [K], a finite eps >= 0.
absl::Status CheckInputNorm(absl::string_view op, const Tensor& norm_w, int64_t k, float eps) {
  if (!HasShape(norm_w, {k})) return ShapeError(op, "norm_w", absl::StrCat("[K=", k, "]"), norm_w);
  return CheckEps(op, eps);
}

// RmsNorm and LayerNorm: x [M, C], w [C] (and b [C] when defined), out [M, C], a finite eps >= 0.
absl::Status CheckRowNorm(absl::string_view op, const Tensor& x, const Tensor& w, const Tensor& b, float eps,
                          const Tensor& out) {
  if (x.rank() != 2) return ShapeError(op, "x", "[M, C]", x);
  const int64_t c = x.dim(1);
  if (!HasShape(w, {c})) return ShapeError(op, "w", absl::StrCat("[C=", c, "]"), w);
  if (b.defined() && !HasShape(b, {c})) return ShapeError(op, "b", absl::StrCat("[C=", c, "]"), b);
  if (out.shape() != x.shape()) return ShapeError(op, "out", ShapeToString(x.shape()), out);
  return CheckEps(op, eps);
}

}  // namespace

absl::Status CheckGemm(absl::string_view op, const Tensor& x, const Tensor& w, const Tensor& bias,
                       GemmEpilogue epilogue, GemmOutput output, const Tensor& y, GemmShape* shape) {
  if (x.rank() != 2) return ShapeError(op, "x", "[M, K]", x);
  const int64_t m = x.dim(0), k = x.dim(1);
  if (!HasShape(w, {kAnyDim, k})) return ShapeError(op, "w", absl::StrCat("[N, K=", k, "]"), w);
  const int64_t n = w.dim(0);
  if (bias.defined() && !HasShape(bias, {n})) return ShapeError(op, "bias", absl::StrCat("[N=", n, "]"), bias);
  if (!IsKnown(epilogue)) return absl::InvalidArgumentError(absl::StrCat(op, ": unknown epilogue"));
  if (!IsKnown(output)) return absl::InvalidArgumentError(absl::StrCat(op, ": unknown output mode"));
  if (output == GemmOutput::kAccumulate && epilogue != GemmEpilogue::kNone) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": GemmOutput::kAccumulate requires GemmEpilogue::kNone"));
  }
  int64_t out_n = n;
  if (epilogue == GemmEpilogue::kGeluTanhGate) {
    if (n % 2 != 0) {
      return ShapeError(op, "w", "[2·F, K] (gate rows then up rows) for GemmEpilogue::kGeluTanhGate", w);
    }
    out_n = n / 2;
    if (!HasShape(y, {m, out_n})) {
      return ShapeError(op, "y", absl::StrCat("[M=", m, ", F=N/2=", out_n, "] for GemmEpilogue::kGeluTanhGate"), y);
    }
  } else if (!HasShape(y, {m, n})) {
    return ShapeError(op, "y", absl::StrCat("[M=", m, ", N=", n, "]"), y);
  }
  shape->m = m;
  shape->n = n;
  shape->k = k;
  shape->out_n = out_n;
  return absl::OkStatus();
}

absl::Status CheckRmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& bias,
                              GemmEpilogue epilogue, const Tensor& y, GemmShape* shape) {
  constexpr absl::string_view kOp = "RmsNormGemm";
  BLURR_RETURN_IF_ERROR(CheckGemm(kOp, x, w, bias, epilogue, GemmOutput::kOverwrite, y, shape));
  return CheckInputNorm(kOp, norm_w, shape->k, eps);
}

absl::Status CheckRmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& out) {
  return CheckRowNorm("RmsNorm", x, w, Tensor(), eps, out);
}

absl::Status CheckLayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps, const Tensor& out) {
  constexpr absl::string_view kOp = "LayerNorm";
  if (!b.defined()) return absl::InvalidArgumentError(absl::StrCat(kOp, ": b is undefined"));
  return CheckRowNorm(kOp, x, w, b, eps, out);
}

absl::Status CheckGemmResidualNorm(const Tensor& in, const Tensor& w, const Tensor& bias, const Tensor& x,
                                   const Tensor& norm_w, const Tensor& norm_b, float eps, const Tensor& out) {
  constexpr absl::string_view kOp = "GemmResidualNorm";
  GemmShape shape;
  BLURR_RETURN_IF_ERROR(CheckGemm(kOp, in, w, bias, GemmEpilogue::kNone, GemmOutput::kAccumulate, x, &shape));
  if (!norm_w.defined()) {
    if (norm_b.defined()) return absl::InvalidArgumentError(absl::StrCat(kOp, ": norm_b is defined but norm_w is not"));
    return absl::OkStatus();
  }
  if (!out.defined()) return absl::InvalidArgumentError(absl::StrCat(kOp, ": out is undefined (norm_w is defined)"));
  if (out.raw() == x.raw()) return absl::InvalidArgumentError(absl::StrCat(kOp, ": out may not alias x"));
  if (norm_b.defined()) return CheckLayerNorm(x, norm_w, norm_b, eps, out);
  return CheckRmsNorm(x, norm_w, eps, out);
}

absl::Status CheckAdd(const Tensor& a, const Tensor& b, const Tensor& out, AddShape* shape) {
  constexpr absl::string_view kOp = "Add";
  if (out.shape() != a.shape()) return ShapeError(kOp, "out", ShapeToString(a.shape()), out);
  if (b.shape() == a.shape()) {
    *shape = AddShape{1, a.numel(), false};
    return absl::OkStatus();
  }
  if (a.rank() == 2 && HasShape(b, {a.dim(1)})) {
    *shape = AddShape{a.dim(0), a.dim(1), true};
    return absl::OkStatus();
  }
  return ShapeError(
      kOp, "b", absl::StrCat(ShapeToString(a.shape()), a.rank() == 2 ? absl::StrCat(" or [C=", a.dim(1), "]") : ""), b);
}

absl::Status CheckSplitQkvRope(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                               int head_dim, float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) {
  constexpr absl::string_view kOp = "SplitQkvRope";
  BLURR_RETURN_IF_ERROR(CheckQkvProjection(kOp, qkv, "T", num_heads, 0, num_kv_heads, head_dim));
  const int64_t t = qkv.dim(0);
  BLURR_RETURN_IF_ERROR(CheckQkvOutputs(kOp, t, num_heads, num_kv_heads, head_dim, q, k, v));
  if (!positions.defined()) return absl::OkStatus();
  return CheckRope(kOp, t, positions, head_dim, max_wavelength);
}

absl::Status CheckSplitQkvRopeScatter(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                                      int head_dim, float max_wavelength, const Tensor& q, const Tensor& k_cache,
                                      const Tensor& v_cache, const Tensor& kv_rows) {
  constexpr absl::string_view kOp = "SplitQkvRopeScatter";
  if (!qkv.defined() || qkv.rank() != 2) return ShapeError(kOp, "qkv", "[T, (NH + 2·NKV)·HD]", qkv);
  const int64_t t = qkv.dim(0);
  if (!kv_rows.defined() || kv_rows.dtype() != DType::kI32 || !HasShape(kv_rows, {t})) {
    return ShapeError(kOp, "kv_rows", absl::StrCat("i32 [T=", t, "]"), kv_rows);
  }
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  for (const auto& [name, cache] : {std::pair<const char*, const Tensor*>{"k_cache", &k_cache}, {"v_cache", &v_cache}}) {
    if (!cache->defined() || !HasShape(*cache, {kAnyDim, kv_width}) || cache->dim(0) < t) {
      return ShapeError(kOp, name, absl::StrCat("[Tk >= T=", t, ", NKV·HD=", kv_width, "]"), *cache);
    }
  }
  if (k_cache.dim(0) != v_cache.dim(0)) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": k_cache and v_cache differ in rows (", k_cache.dim(0),
                                                   " vs ", v_cache.dim(0), ")"));
  }
  return CheckSplitQkvRope(qkv, positions, num_heads, num_kv_heads, head_dim, max_wavelength, q, k_cache.Slice(0, t),
                           v_cache.Slice(0, t));
}

absl::Status CheckDecoderLayerRows(const DecoderLayerOp& op) {
  if (!op.x.defined() || op.x.rank() != 2) return absl::InvalidArgumentError("DecoderLayer: x must be [T, W]");
  const int64_t t = op.x.dim(0);
  if (!op.k_cache.defined() || !op.v_cache.defined() || op.k_cache.rank() != 2) {
    return absl::InvalidArgumentError("DecoderLayer: k_cache and v_cache must be [Tk, NKV·HD]");
  }
  if (op.cache_row0 < 0 || op.key_rows < op.cache_row0 + t || op.key_rows > op.k_cache.dim(0)) {
    return absl::InvalidArgumentError(absl::StrCat("DecoderLayer: cache rows [", op.cache_row0, ", ",
                                                   op.cache_row0 + t, ") must lie in the key rows [0, ", op.key_rows,
                                                   ") of a cache of ", op.k_cache.dim(0), " rows"));
  }
  if (op.h_ready || op.next_attn_norm.defined()) {
    if (!HasShape(op.h, {t, op.x.dim(1)}) || op.h.dtype() != op.x.dtype()) {
      return ShapeError("DecoderLayer", "h (h_ready or next_attn_norm)",
                        absl::StrCat("[T=", t, ", W=", op.x.dim(1), "] of x's dtype"), op.h);
    }
    if (op.next_attn_norm.defined() && !HasShape(op.next_attn_norm, {op.x.dim(1)})) {
      return ShapeError("DecoderLayer", "next_attn_norm", absl::StrCat("[W=", op.x.dim(1), "]"), op.next_attn_norm);
    }
  }
  return absl::OkStatus();
}

absl::Status CheckRmsNormQkvRope(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                                 const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                                 float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v) {
  constexpr absl::string_view kOp = "RmsNormQkvRope";
  if (!positions.defined()) return absl::InvalidArgumentError(absl::StrCat(kOp, ": positions is undefined"));
  BLURR_RETURN_IF_ERROR(CheckHeads(kOp, num_heads, 0, num_kv_heads, head_dim));
  if (x.rank() != 2) return ShapeError(kOp, "x", "[T, K]", x);
  const int64_t t = x.dim(0), kdim = x.dim(1);
  const int64_t width = QkvWidth(num_heads, num_kv_heads, head_dim);
  if (!HasShape(w, {width, kdim})) {
    return ShapeError(kOp, "w", absl::StrCat("[(NH + 2·NKV)·HD=", width, ", K=", kdim, "]"), w);
  }
  BLURR_RETURN_IF_ERROR(CheckInputNorm(kOp, norm_w, kdim, eps));
  BLURR_RETURN_IF_ERROR(CheckQkvOutputs(kOp, t, num_heads, num_kv_heads, head_dim, q, k, v));
  return CheckRope(kOp, t, positions, head_dim, max_wavelength);
}

absl::Status CheckRopeTable(const Tensor& positions, int head_dim, float max_wavelength, const Tensor& table) {
  constexpr absl::string_view kOp = "RopeTable";
  if (!positions.defined() || !table.defined()) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": positions and table must be defined"));
  }
  if (positions.dtype() != DType::kI32 || positions.rank() != 1) {
    return ShapeError(kOp, "positions", "i32 [T]", positions);
  }
  if (table.dtype() != DType::kU8) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": table must be u8, got ", DTypeName(table.dtype())));
  }
  if (head_dim < 2) return absl::InvalidArgumentError(absl::StrCat(kOp, ": head_dim must be >= 2, got ", head_dim));
  return CheckRope(kOp, positions.dim(0), table, head_dim, max_wavelength);
}

absl::Status CheckGeluTanhGate(const Tensor& gate_up, const Tensor& out) {
  constexpr absl::string_view kOp = "GeluTanhGate";
  if (gate_up.rank() != 2 || gate_up.dim(1) % 2 != 0) return ShapeError(kOp, "gate_up", "[M, 2·F]", gate_up);
  const int64_t m = gate_up.dim(0), f = gate_up.dim(1) / 2;
  if (!HasShape(out, {m, f})) return ShapeError(kOp, "out", absl::StrCat("[M=", m, ", F=", f, "]"), out);
  return absl::OkStatus();
}

absl::Status CheckActivation(const Tensor& x, GemmEpilogue act, const Tensor& out) {
  constexpr absl::string_view kOp = "Activation";
  if (out.shape() != x.shape()) return ShapeError(kOp, "out", ShapeToString(x.shape()), out);
  if (!IsElementwise(act)) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": unknown or non-elementwise activation"));
  }
  return absl::OkStatus();
}

absl::Status CheckSoftmax(const Tensor& x, const Tensor& out) {
  constexpr absl::string_view kOp = "Softmax";
  if (x.rank() != 2) return ShapeError(kOp, "x", "[R, N]", x);
  if (out.shape() != x.shape()) return ShapeError(kOp, "out", ShapeToString(x.shape()), out);
  return absl::OkStatus();
}

absl::Status CheckAttention(const Tensor& q, const Tensor& k, const Tensor& v, const AttentionMask& mask,
                            int num_heads, int num_kv_heads, int head_dim, float scale, AttentionImpl impl,
                            const Tensor& out) {
  constexpr absl::string_view kOp = "Attention";
  if (!IsKnown(impl)) return absl::InvalidArgumentError(absl::StrCat(kOp, ": unknown AttentionImpl"));
  BLURR_RETURN_IF_ERROR(CheckHeads(kOp, num_heads, 1, num_kv_heads, head_dim));
  if (num_heads % num_kv_heads != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(kOp, ": num_heads (", num_heads, ") must be a multiple of num_kv_heads (", num_kv_heads, ")"));
  }
  if (!std::isfinite(scale)) return absl::InvalidArgumentError(absl::StrCat(kOp, ": scale must be finite"));
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  if (!HasShape(q, {kAnyDim, q_width})) return ShapeError(kOp, "q", absl::StrCat("[Tq, NH·HD=", q_width, "]"), q);
  const int64_t tq = q.dim(0);
  if (!HasShape(k, {kAnyDim, kv_width})) {
    return ShapeError(kOp, "k", absl::StrCat("[Tk, NKV·HD=", kv_width, "]"), k);
  }
  const int64_t tk = k.dim(0);
  if (!HasShape(v, {tk, kv_width})) {
    return ShapeError(kOp, "v", absl::StrCat("[Tk=", tk, ", NKV·HD=", kv_width, "]"), v);
  }
  if (!HasShape(out, {tq, q_width})) {
    return ShapeError(kOp, "out", absl::StrCat("[Tq=", tq, ", NH·HD=", q_width, "]"), out);
  }
  if (!HasShape(mask.kv_len, {tq})) {
    return ShapeError(kOp, "mask.kv_len", absl::StrCat("[Tq=", tq, "]"), mask.kv_len);
  }
  if (mask.key_valid.defined() && !HasShape(mask.key_valid, {tk})) {
    return ShapeError(kOp, "mask.key_valid", absl::StrCat("[Tk=", tk, "]"), mask.key_valid);
  }
  return absl::OkStatus();
}

absl::Status CheckAttentionOfQkv(const Tensor& qkv, int64_t problems, const AttentionMask& mask, int num_heads,
                                 int num_kv_heads, int head_dim, float scale, AttentionImpl impl, const Tensor& q,
                                 const Tensor& k, const Tensor& v, const Tensor& out) {
  constexpr absl::string_view kOp = "AttentionOfQkv";
  BLURR_RETURN_IF_ERROR(CheckQkvProjection(kOp, qkv, "R", num_heads, 1, num_kv_heads, head_dim));
  const int64_t rows = qkv.dim(0);
  if (problems < 1 || rows % problems != 0 || problems > std::max<int64_t>(rows, 1)) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": qkv's ", rows, " rows must split into `problems` (",
                                                   problems, ", at least 1) problems of equal rows"));
  }
  BLURR_RETURN_IF_ERROR(CheckQkvOutputs(kOp, rows, num_heads, num_kv_heads, head_dim, q, k, v));
  const int64_t q_width = int64_t{num_heads} * head_dim;
  if (!HasShape(out, {rows, q_width})) {
    return ShapeError(kOp, "out", absl::StrCat("[R=", rows, ", NH·HD=", q_width, "]"), out);
  }
  const int64_t t = rows / problems;
  if (absl::Status s = CheckAttention(q.Slice(0, t), k.Slice(0, t), v.Slice(0, t), mask, num_heads, num_kv_heads,
                                      head_dim, scale, impl, out.Slice(0, t));
      !s.ok()) {
    return absl::Status(s.code(), absl::StrCat(kOp, " (each problem of ", t, " rows): ", s.message()));
  }
  return absl::OkStatus();
}

absl::Status CheckPatchEmbed(const Tensor& images, const Tensor& w, const Tensor& b, const Tensor& pos,
                             const Tensor& out, PatchEmbedShape* shape) {
  constexpr absl::string_view kOp = "PatchEmbed";
  if (images.rank() != 4 || images.dim(1) != 3 || images.dim(2) != images.dim(3)) {
    return ShapeError(kOp, "images", "[N, 3, S, S]", images);
  }
  const int64_t n = images.dim(0), s = images.dim(2);
  if (w.rank() != 4 || w.dim(1) != 3 || w.dim(2) != w.dim(3) || w.dim(2) == 0) {
    return ShapeError(kOp, "w", "[D, 3, p, p] with p >= 1", w);
  }
  const int64_t d = w.dim(0), p = w.dim(2);
  if (s % p != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(kOp, ": image side ", s, " is not a multiple of the patch size ", p));
  }
  const int64_t tokens = (s / p) * (s / p);
  if (!HasShape(b, {d})) return ShapeError(kOp, "b", absl::StrCat("[D=", d, "]"), b);
  if (!HasShape(pos, {tokens, d})) {
    return ShapeError(kOp, "pos", absl::StrCat("[T=", tokens, ", D=", d, "]"), pos);
  }
  if (!HasShape(out, {n * tokens, d})) {
    return ShapeError(kOp, "out", absl::StrCat("[N·T=", n * tokens, ", D=", d, "]"), out);
  }
  *shape = PatchEmbedShape{n, s, p, d, tokens};
  return absl::OkStatus();
}

absl::Status CheckResizeWithPad(const Tensor& rgb, const Tensor& out) {
  constexpr absl::string_view kOp = "ResizeWithPad";
  if (!HasShape(rgb, {kAnyDim, kAnyDim, 3}) || rgb.dim(0) == 0 || rgb.dim(1) == 0) {
    return ShapeError(kOp, "rgb", "[h, w, 3] with h, w >= 1", rgb);
  }
  if (out.rank() != 3 || out.dim(0) != 3 || out.dim(1) != out.dim(2) || out.dim(1) == 0) {
    return ShapeError(kOp, "out", "[3, S, S] with S >= 1", out);
  }
  return absl::OkStatus();
}

absl::Status CheckTimeEmbedding(const Tensor& times, float min_period, float max_period, const Tensor& out) {
  constexpr absl::string_view kOp = "TimeEmbedding";
  if (times.rank() != 1) return ShapeError(kOp, "times", "[K]", times);
  const int64_t count = times.dim(0);
  if (out.rank() != 2 || out.dim(0) != count || out.dim(1) < 2 || out.dim(1) % 2 != 0) {
    return ShapeError(kOp, "out", absl::StrCat("[K=", count, ", dim] with dim even and >= 2"), out);
  }
  if (!(min_period > 0.0f) || !(max_period > 0.0f) || !std::isfinite(min_period) || !std::isfinite(max_period)) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": periods must be positive and finite, got min_period ",
                                                   min_period, ", max_period ", max_period));
  }
  return absl::OkStatus();
}

absl::Status CheckEulerUpdate(const Tensor& x, const Tensor& v) {
  constexpr absl::string_view kOp = "EulerUpdate";
  if (x.rank() != 2) return ShapeError(kOp, "x", "[H, A]", x);
  if (v.shape() != x.shape()) return ShapeError(kOp, "v", ShapeToString(x.shape()), v);
  return absl::OkStatus();
}

}  // namespace blurr::op_checks
