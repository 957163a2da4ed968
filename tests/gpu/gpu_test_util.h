// Shared helpers of the GPU tests: skipping without a device, host <-> device tensors, poisoned
// and guarded outputs, bf16 rounding of reference inputs, and the relative-L2 comparison.
//
// Poison and guards: an output is a view into a bigger device block whose every byte is 0xFF
// (an f32 or bf16 NaN) before the op runs. After it, every element of the view must be finite
// (written) and the kGuardBytes before and after it must still be 0xFF (nothing written outside).
#pragma once

#include <cuda_runtime.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/core/dtype.h"
#include "engine/core/logging.h"
#include "engine/core/random.h"
#include "engine/core/tensor.h"

namespace blurr::gpu_test {

// True when CUDA reports at least one device; otherwise why not.
inline bool HaveCudaDevice(std::string* why) {
  int count = 0;
  const cudaError_t e = cudaGetDeviceCount(&count);
  if (e != cudaSuccess) {
    (void)cudaGetLastError();
    *why = absl::StrCat("no usable CUDA device (", cudaGetErrorName(e), ")");
    return false;
  }
  if (count == 0) {
    *why = "no CUDA device";
    return false;
  }
  return true;
}

// In a test body or SetUp(): skips the test without a CUDA device.
#define BLURR_SKIP_WITHOUT_CUDA()                                                \
  do {                                                                           \
    std::string blurr_skip_why_;                                                 \
    if (!::blurr::gpu_test::HaveCudaDevice(&blurr_skip_why_)) {                  \
      GTEST_SKIP() << blurr_skip_why_;                                           \
    }                                                                            \
  } while (false)

inline constexpr size_t kGuardBytes = 512;  // keeps the view 256-byte aligned

// ‖a − b‖ / ‖b‖ in double; +inf if any value is NaN or the sizes differ.
// ‖a − b‖ / ‖scale‖: the error of `a` against the reference `b` relative to another reference
// norm. For an activation epilogue pass the pre-activation: a bf16 kernel may round it before the
// activation (gelu, silu: Lipschitz ~1.1), an error relative to it and not to the output, which is
// tiny where the activation is (one element of gelu(−2) = −0.045 came out 1.2% off, session 16).
inline double RelL2Scaled(const std::vector<float>& a, const std::vector<float>& b, const std::vector<float>& scale) {
  if (a.size() != b.size()) return INFINITY;
  double num = 0, den = 0, alt = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    if (std::isnan(a[i]) || std::isnan(b[i])) return INFINITY;
    const double d = static_cast<double>(a[i]) - b[i];
    num += d * d;
    den += static_cast<double>(b[i]) * b[i];
  }
  for (float v : scale) alt += static_cast<double>(v) * v;
  den = std::max(den, alt);
  if (den == 0) return num == 0 ? 0.0 : INFINITY;
  return std::sqrt(num / den);
}

inline double RelL2(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size()) return INFINITY;
  double num = 0, den = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    if (std::isnan(a[i]) || std::isnan(b[i])) return INFINITY;
    const double d = static_cast<double>(a[i]) - b[i];
    num += d * d;
    den += static_cast<double>(b[i]) * b[i];
  }
  if (den == 0) return num == 0 ? 0.0 : INFINITY;
  return std::sqrt(num / den);
}

inline size_t CountNonFinite(const std::vector<float>& v) {
  size_t n = 0;
  for (float x : v) n += std::isfinite(x) ? 0 : 1;
  return n;
}

inline float RoundBf16(float v) { return Bf16ToFloat(FloatToBf16(v)); }
inline std::vector<float> RoundBf16(std::vector<float> v) {
  for (float& x : v) x = RoundBf16(x);
  return v;
}

// Values as a backend of `dtype` holds them (bf16-rounded for kBF16).
inline std::vector<float> AsStored(std::vector<float> v, DType dtype) {
  return dtype == DType::kBF16 ? RoundBf16(std::move(v)) : v;
}

inline std::vector<float> RandomValues(Rng& rng, size_t n, float stddev = 1.0f, float mean = 0.0f) {
  std::vector<float> v(n);
  for (float& x : v) x = mean + stddev * rng.Normal();
  return v;
}

inline Tensor HostF32(const Shape& shape, const std::vector<float>& values) {
  Tensor t = Tensor::Host(DType::kF32, shape).value();
  BLURR_CHECK(static_cast<size_t>(t.numel()) == values.size()) << ShapeToString(shape) << " vs " << values.size();
  if (!values.empty()) std::memcpy(t.raw(), values.data(), values.size() * sizeof(float));
  return t;
}

inline std::vector<float> HostValues(const Tensor& t) {
  return std::vector<float>(t.data<float>(), t.data<float>() + t.numel());
}

// A device tensor of `dtype` holding `values` (converted from f32 by CopyFromHost).
inline Tensor Upload(Backend& backend, DType dtype, const Shape& shape, const std::vector<float>& values) {
  Tensor t = backend.Allocate(dtype, shape).value();
  const absl::Status s = backend.CopyFromHost(HostF32(shape, values), t);
  BLURR_CHECK(s.ok()) << s;
  return t;
}

// Raw bytes (integers: i32 positions, u8 masks and images).
template <typename T>
inline Tensor UploadRaw(Backend& backend, DType dtype, const Shape& shape, const std::vector<T>& values) {
  Tensor t = backend.Allocate(dtype, shape).value();
  BLURR_CHECK(t.nbytes() == values.size() * sizeof(T));
  const absl::Status s = backend.CopyBytesFromHost(values.data(), t);
  BLURR_CHECK(s.ok()) << s;
  return t;
}

// A device tensor's values as f32.
inline std::vector<float> Download(Backend& backend, const Tensor& t) {
  Tensor host = Tensor::Host(DType::kF32, t.shape()).value();
  const absl::Status s = backend.CopyToHost(t, host);
  EXPECT_TRUE(s.ok()) << s;
  if (!s.ok()) return std::vector<float>(static_cast<size_t>(t.numel()), NAN);
  return HostValues(host);
}

// An output view with poisoned contents and guard bytes on both sides.
struct Guarded {
  std::shared_ptr<Storage> storage;
  Tensor view;
  size_t view_bytes = 0;
};

inline Guarded MakeGuarded(Backend& backend, DType dtype, const Shape& shape) {
  Guarded g;
  g.view_bytes = static_cast<size_t>(ShapeNumel(shape)) * DTypeSize(dtype);
  const size_t total = 2 * kGuardBytes + g.view_bytes;
  g.storage = backend.AllocateStorage(total).value();
  const Tensor whole = Tensor::FromStorage(g.storage, 0, DType::kU8, {static_cast<int64_t>(total)}).value();
  const std::vector<uint8_t> poison(total, 0xFF);
  const absl::Status s = backend.CopyBytesFromHost(poison.data(), whole);
  BLURR_CHECK(s.ok()) << s;
  g.view = Tensor::FromStorage(g.storage, kGuardBytes, dtype, shape).value();
  return g;
}

// Guarded view pre-filled with `values` (for in-place ops and accumulating GEMMs).
inline Guarded MakeGuardedWith(Backend& backend, DType dtype, const Shape& shape, const std::vector<float>& values) {
  Guarded g = MakeGuarded(backend, dtype, shape);
  const absl::Status s = backend.CopyFromHost(HostF32(shape, values), g.view);
  BLURR_CHECK(s.ok()) << s;
  return g;
}

// Number of guard bytes that are no longer 0xFF.
inline size_t DamagedGuardBytes(Backend& backend, const Guarded& g) {
  const size_t total = 2 * kGuardBytes + g.view_bytes;
  const Tensor whole = Tensor::FromStorage(g.storage, 0, DType::kU8, {static_cast<int64_t>(total)}).value();
  Tensor host = Tensor::Host(DType::kU8, {static_cast<int64_t>(total)}).value();
  const absl::Status s = backend.CopyToHost(whole, host);
  EXPECT_TRUE(s.ok()) << s;
  const uint8_t* p = host.data<uint8_t>();
  size_t damaged = 0;
  for (size_t i = 0; i < kGuardBytes; ++i) damaged += p[i] != 0xFF;
  for (size_t i = kGuardBytes + g.view_bytes; i < total; ++i) damaged += p[i] != 0xFF;
  return damaged;
}

// Reads a guarded output: expects every element written (finite) and the guards intact.
inline std::vector<float> ReadChecked(Backend& backend, const Guarded& g, const std::string& what) {
  std::vector<float> values = Download(backend, g.view);
  EXPECT_EQ(CountNonFinite(values), 0u) << what << ": elements left unwritten (poison) or non-finite";
  EXPECT_EQ(DamagedGuardBytes(backend, g), 0u) << what << ": bytes written outside the output";
  return values;
}

inline std::string DTypeTestName(DType dtype) { return std::string(DTypeName(dtype)); }

// Sets an environment variable for its lifetime (the backend reads its switches at creation).
class ScopedEnv {
 public:
  ScopedEnv(const char* name, const char* value) : name_(name) {
    const char* old = std::getenv(name);
    had_ = old != nullptr;
    if (had_) old_ = old;
    setenv(name, value, 1);
  }
  ~ScopedEnv() {
    if (had_) {
      setenv(name_, old_.c_str(), 1);
    } else {
      unsetenv(name_);
    }
  }

 private:
  const char* name_;
  bool had_ = false;
  std::string old_;
};

}  // namespace blurr::gpu_test
