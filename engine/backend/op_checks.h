// Argument checks shared by every backend's host code, so each op validates the same way and
// reports the same message: "<Op>: <arg> must be <expected>, got <shape>".
#pragma once

#include <cstdint>
#include <initializer_list>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"
#include "engine/backend/backend.h"
#include "engine/core/tensor.h"

namespace blurr::op_checks {

// A dimension HasShape accepts at any size.
inline constexpr int64_t kAnyDim = -1;

bool IsFloat(DType dtype);
// Enum values that arrived from a cast may be out of range.
bool IsKnown(GemmEpilogue epilogue);
bool IsKnown(GemmOutput output);
bool IsKnown(AttentionImpl impl);
// Whether the epilogue is an elementwise activation (what Activation applies): not the gated form.
bool IsElementwise(GemmEpilogue epilogue);

// The Gemm contract of backend.h on shapes, enums and their combinations (dtypes are the
// backend's business): x [M, K], w [N, K], bias [N] or undefined, y [M, N] ([M, N/2] gated, N
// even), accumulate only without an epilogue. Sets the problem size on success.
struct GemmShape {
  int64_t m = 0, n = 0, k = 0;  // n = rows of w
  int64_t out_n = 0;            // columns of y
};
absl::Status CheckGemm(absl::string_view op, const Tensor& x, const Tensor& w, const Tensor& bias,
                       GemmEpilogue epilogue, GemmOutput output, const Tensor& y, GemmShape* shape);
// The outputs of SplitQkvRope for T rows: q [T, NH·HD], k, v [T, NKV·HD].
absl::Status CheckQkvOutputs(absl::string_view op, int64_t t, int num_heads, int num_kv_heads, int head_dim,
                             const Tensor& q, const Tensor& k, const Tensor& v);
// RoPE's arguments (positions defined; its dtype and device are the backend's to check):
// positions [T], an even head_dim, a positive finite max_wavelength.
absl::Status CheckRope(absl::string_view op, int64_t t, const Tensor& positions, int head_dim, float max_wavelength);

// RmsNormGemm: the Gemm contract (kOverwrite) plus norm_w [K] and a finite eps >= 0.
absl::Status CheckRmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& bias,
                              GemmEpilogue epilogue, const Tensor& y, GemmShape* shape);

// Whether t has exactly these dims; kAnyDim matches any size.
bool HasShape(const Tensor& t, std::initializer_list<int64_t> dims);

// InvalidArgument "<op>: <arg> must be <expected>, got [dims]".
absl::Status ShapeError(absl::string_view op, absl::string_view arg, absl::string_view expected, const Tensor& t);

}  // namespace blurr::op_checks
