// Argument checks shared by every backend's host code, so each op validates the same way and
// reports the same message: "<Op>: <arg> must be <expected>, got <shape>".
//
// One Check<Op> per op of backend.h checks the backend-independent part of its contract: shapes,
// enums, head counts, finite scalars. What is the backend's own business stays in the backend and
// runs first: that every tensor is defined, on the backend's device and of an accepted dtype (the
// checks here read shapes only, so an undefined tensor would be reported as shape []), and its own
// limits (int ranges, grid sizes, supported head dims).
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

// ---- one check per op -----------------------------------------------------------------------

// The Gemm contract of backend.h on shapes, enums and their combinations (dtypes are the
// backend's business): x [M, K], w [N, K], bias [N] or undefined, y [M, N] ([M, N/2] gated, N
// even), accumulate only without an epilogue. Sets the problem size on success.
struct GemmShape {
  int64_t m = 0, n = 0, k = 0;  // n = rows of w
  int64_t out_n = 0;            // columns of y
};
absl::Status CheckGemm(absl::string_view op, const Tensor& x, const Tensor& w, const Tensor& bias,
                       GemmEpilogue epilogue, GemmOutput output, const Tensor& y, GemmShape* shape);

// RmsNormGemm: the Gemm contract (kOverwrite) plus norm_w [K] and a finite eps >= 0.
absl::Status CheckRmsNormGemm(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w, const Tensor& bias,
                              GemmEpilogue epilogue, const Tensor& y, GemmShape* shape);

// RmsNorm: x [M, C], w [C], out [M, C], a finite eps >= 0.
absl::Status CheckRmsNorm(const Tensor& x, const Tensor& w, float eps, const Tensor& out);
// LayerNorm: RmsNorm's contract plus b [C].
absl::Status CheckLayerNorm(const Tensor& x, const Tensor& w, const Tensor& b, float eps, const Tensor& out);
// GemmResidualNorm's shapes: the accumulating Gemm's, then RmsNorm's (norm_b undefined) or
// LayerNorm's of x into out when norm_w is defined; norm_b needs norm_w; out may not alias x.
absl::Status CheckGemmResidualNorm(const Tensor& in, const Tensor& w, const Tensor& bias, const Tensor& x,
                                   const Tensor& norm_w, const Tensor& norm_b, float eps, const Tensor& out);

// Add: out the shape of a; b the shape of a, or b [C] broadcast over the rows of a [M, C].
// Sets a as the matrix the kernels walk on success.
struct AddShape {
  int64_t rows = 0, cols = 0;  // [1, numel] when b is a's shape, [M, C] when it broadcasts
  bool broadcast = false;      // b [C] is added to every row
};
absl::Status CheckAdd(const Tensor& a, const Tensor& b, const Tensor& out, AddShape* shape);

// SplitQkvRope: num_heads >= 0, num_kv_heads, head_dim >= 1, qkv [T, (NH + 2·NKV)·HD],
// q [T, NH·HD], k, v [T, NKV·HD]; with positions defined, RoPE's arguments: positions i32 [T] or
// a RopeTable u8 [T, RopeTableBytes(HD)], an even
// head_dim, a positive finite max_wavelength.
absl::Status CheckSplitQkvRope(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                               int head_dim, float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v);

// SplitQkvRopeScatter: as SplitQkvRope with k_cache, v_cache [Tk >= T, NKV·HD] and kv_rows i32 [T]
// (its values are the backend's to check where it can read them).
absl::Status CheckSplitQkvRopeScatter(const Tensor& qkv, const Tensor& positions, int num_heads, int num_kv_heads,
                                      int head_dim, float max_wavelength, const Tensor& q, const Tensor& k_cache,
                                      const Tensor& v_cache, const Tensor& kv_rows);

// RmsNormQkvRope: positions defined (RoPE always), the heads, q, k, v and RoPE as SplitQkvRope,
// x [T, K], w [(NH + 2·NKV)·HD, K], norm_w [K] and a finite eps >= 0.
absl::Status CheckRmsNormQkvRope(const Tensor& x, const Tensor& norm_w, float eps, const Tensor& w,
                                 const Tensor& positions, int num_heads, int num_kv_heads, int head_dim,
                                 float max_wavelength, const Tensor& q, const Tensor& k, const Tensor& v);

// RopeTable: positions i32 [T], table u8 [T, RopeTableBytes(HD)], an even head_dim >= 2 and a
// positive finite max_wavelength.
absl::Status CheckRopeTable(const Tensor& positions, int head_dim, float max_wavelength, const Tensor& table);

// GeluTanhGate: gate_up [M, 2·F], out [M, F].
absl::Status CheckGeluTanhGate(const Tensor& gate_up, const Tensor& out);

// Activation: out the shape of x, an elementwise act.
absl::Status CheckActivation(const Tensor& x, GemmEpilogue act, const Tensor& out);

// Softmax: x [R, N], out [R, N].
absl::Status CheckSoftmax(const Tensor& x, const Tensor& out);

// Attention: a known impl, num_heads >= 1 a multiple of num_kv_heads >= 1, head_dim >= 1, a
// finite scale; q [Tq, NH·HD], k, v [Tk, NKV·HD], out [Tq, NH·HD], mask.kv_len [Tq] and
// mask.key_valid [Tk] when defined. The values of kv_len (in [0, Tk]) are device data: a backend
// that can read them checks them.
absl::Status CheckAttention(const Tensor& q, const Tensor& k, const Tensor& v, const AttentionMask& mask,
                            int num_heads, int num_kv_heads, int head_dim, float scale, AttentionImpl impl,
                            const Tensor& out);

// AttentionOfQkv: qkv [R, (NH + 2·NKV)·HD] of `problems` >= 1 problems of T = R / problems rows
// each (R a multiple; at most one problem when R is 0), the workspace q [R, NH·HD], k, v [R, NKV·HD], out [R, NH·HD], and each
// problem's operands as CheckAttention checks them (mask.kv_len [T], mask.key_valid [T]).
absl::Status CheckAttentionOfQkv(const Tensor& qkv, int64_t problems, const AttentionMask& mask, int num_heads,
                                 int num_kv_heads, int head_dim, float scale, AttentionImpl impl, const Tensor& q,
                                 const Tensor& k, const Tensor& v, const Tensor& out);

// DecoderLayer's row layout: x [T, W], k_cache and v_cache [Tk, ·] of equal rank 2, and the rows
// [cache_row0, cache_row0 + T) inside the key rows [0, key_rows) of the cache (the ops it is made
// of check the rest).
absl::Status CheckDecoderLayerRows(const DecoderLayerOp& op);

// PatchEmbed: images [N, 3, S, S], w [D, 3, p, p] with p >= 1 dividing S, b [D], pos [T, D] and
// out [N·T, D] with T = (S/p)². Sets the sizes on success.
struct PatchEmbedShape {
  int64_t n = 0, s = 0;  // images, image side
  int64_t p = 0, d = 0;  // patch side, embedding width
  int64_t tokens = 0;    // T = (S/p)² per image
};
absl::Status CheckPatchEmbed(const Tensor& images, const Tensor& w, const Tensor& b, const Tensor& pos,
                             const Tensor& out, PatchEmbedShape* shape);

// ResizeWithPad: rgb [h, w, 3] with h, w >= 1, out [3, S, S] with S >= 1.
absl::Status CheckResizeWithPad(const Tensor& rgb, const Tensor& out);

// TimeEmbedding: times [K], out [K, dim] with dim even and >= 2, positive finite periods.
absl::Status CheckTimeEmbedding(const Tensor& times, float min_period, float max_period, const Tensor& out);

// EulerUpdate: x [H, A], v the shape of x.
absl::Status CheckEulerUpdate(const Tensor& x, const Tensor& v);

// ---- helpers --------------------------------------------------------------------------------

// Whether t has exactly these dims; kAnyDim matches any size.
bool HasShape(const Tensor& t, std::initializer_list<int64_t> dims);

// InvalidArgument "<op>: <arg> must be <expected>, got [dims]".
absl::Status ShapeError(absl::string_view op, absl::string_view arg, absl::string_view expected, const Tensor& t);

}  // namespace blurr::op_checks
