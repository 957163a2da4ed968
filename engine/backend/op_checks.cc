#include "engine/backend/op_checks.h"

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

absl::Status CheckGemm(absl::string_view kOp, const Tensor& x, const Tensor& w, const Tensor& bias,
                       GemmEpilogue epilogue, GemmOutput output, const Tensor& y, GemmShape* shape) {
  if (x.rank() != 2) return ShapeError(kOp, "x", "[M, K]", x);
  const int64_t m = x.dim(0), k = x.dim(1);
  if (!HasShape(w, {kAnyDim, k})) return ShapeError(kOp, "w", absl::StrCat("[N, K=", k, "]"), w);
  const int64_t n = w.dim(0);
  if (bias.defined() && !HasShape(bias, {n})) return ShapeError(kOp, "bias", absl::StrCat("[N=", n, "]"), bias);
  if (!IsKnown(epilogue)) return absl::InvalidArgumentError(absl::StrCat(kOp, ": unknown epilogue"));
  if (!IsKnown(output)) return absl::InvalidArgumentError(absl::StrCat(kOp, ": unknown output mode"));
  if (output == GemmOutput::kAccumulate && epilogue != GemmEpilogue::kNone) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": GemmOutput::kAccumulate requires GemmEpilogue::kNone"));
  }
  int64_t out_n = n;
  if (epilogue == GemmEpilogue::kGeluTanhGate) {
    if (n % 2 != 0) {
      return ShapeError(kOp, "w", "[2·F, K] (gate rows then up rows) for GemmEpilogue::kGeluTanhGate", w);
    }
    out_n = n / 2;
    if (!HasShape(y, {m, out_n})) {
      return ShapeError(kOp, "y", absl::StrCat("[M=", m, ", F=N/2=", out_n, "] for GemmEpilogue::kGeluTanhGate"), y);
    }
  } else if (!HasShape(y, {m, n})) {
    return ShapeError(kOp, "y", absl::StrCat("[M=", m, ", N=", n, "]"), y);
  }
  shape->m = m;
  shape->n = n;
  shape->k = k;
  shape->out_n = out_n;
  return absl::OkStatus();
}

absl::Status CheckQkvOutputs(absl::string_view op, int64_t t, int num_heads, int num_kv_heads, int head_dim,
                             const Tensor& q, const Tensor& k, const Tensor& v) {
  const int64_t q_width = int64_t{num_heads} * head_dim;
  const int64_t kv_width = int64_t{num_kv_heads} * head_dim;
  if (!HasShape(q, {t, q_width})) return ShapeError(op, "q", absl::StrCat("[T=", t, ", NH·HD=", q_width, "]"), q);
  if (!HasShape(k, {t, kv_width})) return ShapeError(op, "k", absl::StrCat("[T=", t, ", NKV·HD=", kv_width, "]"), k);
  if (!HasShape(v, {t, kv_width})) return ShapeError(op, "v", absl::StrCat("[T=", t, ", NKV·HD=", kv_width, "]"), v);
  return absl::OkStatus();
}

absl::Status CheckRope(absl::string_view op, int64_t t, const Tensor& positions, int head_dim, float max_wavelength) {
  if (!HasShape(positions, {t})) return ShapeError(op, "positions", absl::StrCat("[T=", t, "]"), positions);
  if (head_dim % 2 != 0) {
    return absl::InvalidArgumentError(absl::StrCat(op, ": RoPE needs an even head_dim, got ", head_dim));
  }
  if (!(max_wavelength > 0.0f) || !std::isfinite(max_wavelength)) {
    return absl::InvalidArgumentError(
        absl::StrCat(op, ": max_wavelength must be positive and finite, got ", max_wavelength));
  }
  return absl::OkStatus();
}

absl::Status CheckRmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& bias,
                              GemmEpilogue epilogue, const Tensor& y, GemmShape* shape) {
  constexpr absl::string_view kOp = "RmsNormGemm";
  BLURR_RETURN_IF_ERROR(CheckGemm(kOp, x, w, bias, epilogue, GemmOutput::kOverwrite, y, shape));
  if (!HasShape(norm_w, {shape->k})) return ShapeError(kOp, "norm_w", absl::StrCat("[K=", shape->k, "]"), norm_w);
  if (!(eps >= 0.0f) || !std::isfinite(eps)) {
    return absl::InvalidArgumentError(absl::StrCat(kOp, ": eps must be >= 0 and finite, got ", eps));
  }
  return absl::OkStatus();
}

}  // namespace blurr::op_checks
