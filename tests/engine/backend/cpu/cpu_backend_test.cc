// Tests of the CPU reference backend. Every op is checked against a naive double-precision loop
// written here, on fresh random inputs at awkward sizes. Outputs are poisoned with NaN before the
// op runs and sit between guard rows holding a sentinel, so a missed element fails the NaN check
// and a stray write fails the guard check. Tolerance: relative L2 error 1e-5 (fp32 ops).
#include "engine/backend/cpu/cpu_backend.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <initializer_list>
#include <limits>
#include <memory>
#include <numbers>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/backend/cpu/cpu_kernels.h"
#include "engine/core/dtype.h"
#include "engine/core/logging.h"
#include "engine/core/random.h"
#include "engine/core/tensor.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"

namespace blurr {
namespace {

using ::testing::HasSubstr;

constexpr double kTol = 1e-5;
constexpr int64_t kGuardRows = 2;
constexpr uint32_t kGuardBits = 0x7fa5a5a5u;  // a NaN with a payload no op produces

// ---- reference math (double) -------------------------------------------------------------------

double RefGelu(double x) {
  return 0.5 * x * (1.0 + std::tanh(std::sqrt(2.0 / std::numbers::pi) * (x + 0.044715 * x * x * x)));
}
double RefSilu(double x) { return x / (1.0 + std::exp(-x)); }

// ---- fixture and helpers ---------------------------------------------------------------------

// An output tensor of `shape` viewed as rows [kGuardRows, kGuardRows + dim0) of a bigger tensor
// whose other rows hold the guard sentinel.
struct Guarded {
  Tensor full;
  Tensor out;
};

class CpuBackendTest : public ::testing::Test {
 protected:
  // Each test draws its own stream; --gtest_random_seed=N gives fresh inputs everywhere.
  CpuBackendTest() : rng_(TestSeed()) {
    auto backend = CreateCpuBackend();
    BLURR_CHECK(backend.ok()) << backend.status();
    backend_ = *std::move(backend);
  }

  static uint64_t TestSeed() {
    const ::testing::UnitTest* unit = ::testing::UnitTest::GetInstance();
    const std::string name = unit->current_test_info()->name();
    return DeriveSeed(static_cast<uint64_t>(unit->random_seed()), name.data(), name.size());
  }

  Tensor Alloc(DType dtype, Shape shape) {
    auto t = backend_->Allocate(dtype, std::move(shape));
    BLURR_CHECK(t.ok()) << t.status();
    return *std::move(t);
  }

  Tensor Random(Shape shape, float stddev = 1.0f, float mean = 0.0f) {
    Tensor t = Alloc(DType::kF32, std::move(shape));
    float* p = t.data<float>();
    for (int64_t i = 0; i < t.numel(); ++i) p[i] = mean + stddev * rng_.Normal();
    return t;
  }

  Tensor RandomU8(Shape shape, int lo = 0, int hi = 255) {
    Tensor t = Alloc(DType::kU8, std::move(shape));
    uint8_t* p = t.data<uint8_t>();
    for (int64_t i = 0; i < t.numel(); ++i) {
      p[i] = static_cast<uint8_t>(lo + static_cast<int>(rng_.NextU64() % static_cast<uint64_t>(hi - lo + 1)));
    }
    return t;
  }

  Tensor I32(const std::vector<int32_t>& values) {
    Tensor t = Alloc(DType::kI32, {static_cast<int64_t>(values.size())});
    std::memcpy(t.raw(), values.data(), values.size() * sizeof(int32_t));
    return t;
  }

  Tensor U8(const std::vector<uint8_t>& values) {
    Tensor t = Alloc(DType::kU8, {static_cast<int64_t>(values.size())});
    std::memcpy(t.raw(), values.data(), values.size());
    return t;
  }

  // A NaN-poisoned F32 output between guard rows.
  Guarded Output(Shape shape) {
    Shape full_shape = shape;
    full_shape[0] += 2 * kGuardRows;
    Guarded g;
    g.full = Alloc(DType::kF32, full_shape);
    auto* bits = g.full.data<uint32_t>();
    for (int64_t i = 0; i < g.full.numel(); ++i) bits[i] = kGuardBits;
    g.out = g.full.Slice(kGuardRows, kGuardRows + shape[0]);
    float* out = g.out.data<float>();
    for (int64_t i = 0; i < g.out.numel(); ++i) out[i] = std::numeric_limits<float>::quiet_NaN();
    return g;
  }

  // Same, but the output starts with random values (for ops that read their output).
  Guarded RandomOutput(Shape shape) {
    Guarded g = Output(std::move(shape));
    float* out = g.out.data<float>();
    for (int64_t i = 0; i < g.out.numel(); ++i) out[i] = rng_.Normal();
    return g;
  }

  std::unique_ptr<Backend> backend_;
  Rng rng_;
};

std::vector<double> Values(const Tensor& t) {
  std::vector<double> v(static_cast<size_t>(t.numel()));
  const float* p = t.data<float>();
  for (size_t i = 0; i < v.size(); ++i) v[i] = p[i];
  return v;
}

// Relative L2 error of `out` against `ref`; any non-finite output element fails.
void ExpectClose(const Tensor& out, const std::vector<double>& ref, double tol = kTol) {
  ASSERT_EQ(out.dtype(), DType::kF32);
  ASSERT_EQ(static_cast<size_t>(out.numel()), ref.size());
  const float* o = out.data<float>();
  double err = 0.0, norm = 0.0;
  for (size_t i = 0; i < ref.size(); ++i) {
    if (!std::isfinite(o[i])) {
      ADD_FAILURE() << "element " << i << " of " << out.DebugString() << " is " << o[i] << " (expected " << ref[i]
                    << ")";
      return;
    }
    err += (o[i] - ref[i]) * (o[i] - ref[i]);
    norm += ref[i] * ref[i];
  }
  const double rel = norm > 0.0 ? std::sqrt(err / norm) : std::sqrt(err);
  EXPECT_LE(rel, tol) << "relative L2 error of " << out.DebugString();
}

void ExpectGuardsIntact(const Guarded& g) {
  const int64_t row = g.full.dim(0) == 0 ? 0 : g.full.numel() / g.full.dim(0);
  const int64_t rows = g.full.dim(0);
  const auto* bits = g.full.data<uint32_t>();
  for (int64_t r = 0; r < rows; ++r) {
    if (r >= kGuardRows && r < rows - kGuardRows) continue;
    for (int64_t j = 0; j < row; ++j) {
      ASSERT_EQ(bits[r * row + j], kGuardBits) << "guard row " << r << " element " << j << " was overwritten";
    }
  }
}

void ExpectInvalid(const absl::Status& status, std::initializer_list<const char*> substrings) {
  EXPECT_EQ(status.code(), absl::StatusCode::kInvalidArgument) << status;
  for (const char* s : substrings) EXPECT_THAT(std::string(status.message()), HasSubstr(s));
}

// ---- basics ----------------------------------------------------------------------------------

TEST_F(CpuBackendTest, Identity) {
  EXPECT_EQ(backend_->Name(), "cpu");
  EXPECT_EQ(backend_->device(), Device::Cpu());
  EXPECT_EQ(backend_->activation_dtype(), DType::kF32);
  EXPECT_TRUE(backend_->Synchronize().ok());
  auto via_factory = CreateCpuBackend();
  ASSERT_TRUE(via_factory.ok());
  EXPECT_EQ((*via_factory)->Name(), "cpu");
}

TEST_F(CpuBackendTest, TimeMarksMeasureForwardAndRejectBadSlots) {
  ASSERT_TRUE(backend_->MarkTime(0).ok());
  ASSERT_TRUE(backend_->MarkTime(3).ok());
  auto forward = backend_->SecondsBetween(0, 3);
  ASSERT_TRUE(forward.ok()) << forward.status();
  EXPECT_GE(*forward, 0.0);
  auto same = backend_->SecondsBetween(3, 3);
  ASSERT_TRUE(same.ok());
  EXPECT_EQ(*same, 0.0);
  EXPECT_EQ(backend_->SecondsBetween(0, 5).status().code(), absl::StatusCode::kFailedPrecondition);
  for (int bad : {-1, Backend::kTimeSlots}) {
    EXPECT_EQ(backend_->MarkTime(bad).code(), absl::StatusCode::kInvalidArgument) << bad;
    EXPECT_EQ(backend_->SecondsBetween(0, bad).status().code(), absl::StatusCode::kInvalidArgument) << bad;
  }
}

TEST_F(CpuBackendTest, MemoryStatsTrackCurrentAndPeak) {
  EXPECT_EQ(backend_->MemoryStats().current_bytes, 0u);
  EXPECT_EQ(backend_->MemoryStats().peak_bytes, 0u);
  auto a = backend_->AllocateStorage(1000);
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ((*a)->bytes(), 1000u);
  EXPECT_TRUE((*a)->device().is_cpu());
  auto b = backend_->AllocateStorage(24);
  ASSERT_TRUE(b.ok());
  EXPECT_EQ(backend_->MemoryStats().current_bytes, 1024u);
  EXPECT_EQ(backend_->MemoryStats().peak_bytes, 1024u);
  a->reset();
  EXPECT_EQ(backend_->MemoryStats().current_bytes, 24u);
  EXPECT_EQ(backend_->MemoryStats().peak_bytes, 1024u);
  {
    Tensor t = Alloc(DType::kF32, {2, 3});  // 24 bytes, zero-filled
    for (int i = 0; i < 6; ++i) EXPECT_EQ(t.data<float>()[i], 0.0f);
    EXPECT_EQ(backend_->MemoryStats().current_bytes, 48u);
    const Tensor view = t.Slice(1, 2);
    t = view;  // the view alone keeps the storage alive
    EXPECT_EQ(backend_->MemoryStats().current_bytes, 48u);
  }
  EXPECT_EQ(backend_->MemoryStats().current_bytes, 24u);
  b->reset();
  EXPECT_EQ(backend_->MemoryStats().current_bytes, 0u);
  EXPECT_EQ(backend_->MemoryStats().peak_bytes, 1024u);
  auto c = backend_->AllocateStorage(4096);
  EXPECT_EQ(backend_->MemoryStats().peak_bytes, 4096u);
  // A storage may outlive its backend.
  backend_.reset();
  c->reset();
}

TEST_F(CpuBackendTest, MemoryStatsAreThreadSafe) {
  constexpr int kThreads = 4;
  constexpr int kIterations = 2000;
  std::atomic<bool> failed{false};
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&, t] {
      for (int i = 0; i < kIterations; ++i) {
        auto s = backend_->AllocateStorage(static_cast<size_t>(1 + (i * 37 + t * 11) % 500));
        if (!s.ok()) failed = true;
      }
    });
  }
  for (auto& thread : threads) thread.join();
  EXPECT_FALSE(failed);
  EXPECT_EQ(backend_->MemoryStats().current_bytes, 0u);
  EXPECT_GE(backend_->MemoryStats().peak_bytes, 500u);
  EXPECT_LE(backend_->MemoryStats().peak_bytes, static_cast<size_t>(kThreads * 500));
}

TEST_F(CpuBackendTest, CopyFromHostConvertsFloats) {
  const Shape shape = {3, 5};
  auto host_f32 = *Tensor::Host(DType::kF32, shape);
  for (int i = 0; i < 15; ++i) host_f32.data<float>()[i] = rng_.Normal() * 100.0f;
  auto host_bf16 = *Tensor::Host(DType::kBF16, shape);
  auto host_f16 = *Tensor::Host(DType::kF16, shape);
  ConvertFromFloat(host_f32.data<float>(), DType::kBF16, host_bf16.raw(), 15);
  ConvertFromFloat(host_f32.data<float>(), DType::kF16, host_f16.raw(), 15);

  Tensor dst = Alloc(DType::kF32, shape);
  ASSERT_TRUE(backend_->CopyFromHost(host_f32, dst).ok());
  EXPECT_EQ(std::memcmp(dst.raw(), host_f32.raw(), 60), 0);
  ASSERT_TRUE(backend_->CopyFromHost(host_bf16, dst).ok());
  for (int i = 0; i < 15; ++i) EXPECT_EQ(dst.data<float>()[i], Bf16ToFloat(host_bf16.data<uint16_t>()[i]));
  ASSERT_TRUE(backend_->CopyFromHost(host_f16, dst).ok());
  for (int i = 0; i < 15; ++i) EXPECT_EQ(dst.data<float>()[i], F16ToFloat(host_f16.data<uint16_t>()[i]));

  // Converting to a half dst rounds to nearest even; bf16 -> f16 goes through float.
  Tensor dst_bf16 = Alloc(DType::kBF16, shape);
  ASSERT_TRUE(backend_->CopyFromHost(host_f32, dst_bf16).ok());
  for (int i = 0; i < 15; ++i) {
    EXPECT_EQ(dst_bf16.data<uint16_t>()[i], FloatToBf16(host_f32.data<float>()[i]));
  }
  Tensor dst_f16 = Alloc(DType::kF16, shape);
  ASSERT_TRUE(backend_->CopyFromHost(host_bf16, dst_f16).ok());
  for (int i = 0; i < 15; ++i) {
    EXPECT_EQ(dst_f16.data<uint16_t>()[i], FloatToF16(Bf16ToFloat(host_bf16.data<uint16_t>()[i])));
  }

  // And back to the host.
  auto back = *Tensor::Host(DType::kBF16, shape);
  ASSERT_TRUE(backend_->CopyToHost(dst, back).ok());
  for (int i = 0; i < 15; ++i) EXPECT_EQ(back.data<uint16_t>()[i], FloatToBf16(dst.data<float>()[i]));
}

TEST_F(CpuBackendTest, CopyIntegersAsIs) {
  auto host_i32 = *Tensor::Host(DType::kI32, {4});
  for (int i = 0; i < 4; ++i) host_i32.data<int32_t>()[i] = -7 + 1000000 * i;
  Tensor dst = Alloc(DType::kI32, {4});
  ASSERT_TRUE(backend_->CopyFromHost(host_i32, dst).ok());
  for (int i = 0; i < 4; ++i) EXPECT_EQ(dst.data<int32_t>()[i], -7 + 1000000 * i);
  auto host_u8 = *Tensor::Host(DType::kU8, {2, 3});
  for (int i = 0; i < 6; ++i) host_u8.data<uint8_t>()[i] = static_cast<uint8_t>(250 + i);
  Tensor dst_u8 = Alloc(DType::kU8, {2, 3});
  ASSERT_TRUE(backend_->CopyFromHost(host_u8, dst_u8).ok());
  EXPECT_EQ(std::memcmp(dst_u8.raw(), host_u8.raw(), 6), 0);

  ExpectInvalid(backend_->CopyFromHost(host_i32, Alloc(DType::kF32, {4})), {"CopyFromHost", "i32", "f32"});
  ExpectInvalid(backend_->CopyFromHost(*Tensor::Host(DType::kF32, {4}), dst), {"CopyFromHost", "f32", "i32"});
  ExpectInvalid(backend_->CopyFromHost(host_i32, Alloc(DType::kI32, {5})), {"CopyFromHost", "[4]", "[5]"});
  ExpectInvalid(backend_->CopyToHost(dst, *Tensor::Host(DType::kI32, {2, 2})), {"CopyToHost", "[2, 2]"});
  ExpectInvalid(backend_->CopyFromHost(Tensor(), dst), {"CopyFromHost", "undefined"});
}

TEST_F(CpuBackendTest, CopyBytesAndDeviceCopy) {
  const std::vector<int32_t> values = {3, 1, 4, 1, 5, 9};
  Tensor dst = Alloc(DType::kI32, {2, 3});
  ASSERT_TRUE(backend_->CopyBytesFromHost(values.data(), dst).ok());
  for (int i = 0; i < 6; ++i) EXPECT_EQ(dst.data<int32_t>()[i], values[i]);
  ExpectInvalid(backend_->CopyBytesFromHost(nullptr, dst), {"CopyBytesFromHost"});
  EXPECT_TRUE(backend_->CopyBytesFromHost(nullptr, dst.Slice(0, 0)).ok());

  Tensor src = Random({4, 7});
  Guarded out = Output({4, 7});
  ASSERT_TRUE(backend_->Copy(src, out.out).ok());
  EXPECT_EQ(std::memcmp(src.raw(), out.out.raw(), src.nbytes()), 0);
  ExpectGuardsIntact(out);
  ExpectInvalid(backend_->Copy(src, Alloc(DType::kF32, {4, 6})), {"Copy", "[4, 7]", "[4, 6]"});
  ExpectInvalid(backend_->Copy(src, Alloc(DType::kBF16, {4, 7})), {"Copy", "f32", "bf16"});
}

TEST_F(CpuBackendTest, CopyManyCopiesEachPairAndRejectsOverlaps) {
  Tensor a = Random({3, 5});
  Tensor b = Random({2, 4});
  Tensor block = Alloc(DType::kF32, {8, 4});  // two destinations in one storage
  Guarded out = Output({3, 5});
  ASSERT_TRUE(backend_->CopyMany({{a, out.out}, {b, block.Slice(1, 3)}, {b, block.Slice(5, 7)}}).ok());
  EXPECT_EQ(std::memcmp(a.raw(), out.out.raw(), a.nbytes()), 0);
  ExpectGuardsIntact(out);
  EXPECT_EQ(std::memcmp(b.raw(), block.Slice(1, 3).raw(), b.nbytes()), 0);
  EXPECT_EQ(std::memcmp(b.raw(), block.Slice(5, 7).raw(), b.nbytes()), 0);
  for (int64_t r : {0, 3, 4, 7}) {
    for (int64_t j = 0; j < 4; ++j) EXPECT_EQ(block.data<float>()[r * 4 + j], 0.0f) << "row " << r;
  }
  EXPECT_TRUE(backend_->CopyMany({}).ok());

  // Overlapping destinations, or a destination over another copy's source: refused, nothing copied.
  Tensor fresh = Alloc(DType::kF32, {8, 4});
  ExpectInvalid(backend_->CopyMany({{b, fresh.Slice(0, 2)}, {b, fresh.Slice(1, 3)}}), {"CopyMany", "overlaps"});
  ExpectInvalid(backend_->CopyMany({{b, fresh.Slice(4, 6)}, {fresh.Slice(5, 7), block.Slice(0, 2)}}),
                {"CopyMany", "overlaps"});
  for (int64_t i = 0; i < fresh.numel(); ++i) ASSERT_EQ(fresh.data<float>()[i], 0.0f);
  ExpectInvalid(backend_->CopyMany({{b, Tensor()}}), {"CopyMany", "undefined"});
  ExpectInvalid(backend_->CopyMany({{a, Alloc(DType::kF32, {3, 4})}}), {"Copy", "[3, 5]", "[3, 4]"});
}

// The overlap rule (no dst shares a byte with another copy's dst or src) on random row ranges of
// one block, against the check of every pair: same verdict, and a refused set copies nothing.
TEST_F(CpuBackendTest, CopyManyOverlapCheckAgreesWithEveryPairOnRandomRanges) {
  Rng rng(17);
  auto pick = [&rng](int n) { return static_cast<int64_t>(rng.NextU64() % static_cast<uint64_t>(n)); };
  constexpr int64_t kRows = 64;
  int refused = 0;
  for (int trial = 0; trial < 400; ++trial) {
    Tensor block = Random({kRows, 4});
    const std::vector<float> before(block.data<float>(), block.data<float>() + block.numel());
    std::vector<Backend::CopyPair> copies;
    std::vector<std::pair<int64_t, int64_t>> dst_rows, src_rows;
    const int n = 1 + static_cast<int>(pick(10));
    for (int i = 0; i < n; ++i) {
      const int64_t rows = pick(4);  // 0 rows: an empty copy, never in conflict
      const int64_t d0 = pick(static_cast<int>(kRows - rows) + 1);
      const int64_t s0 = pick(static_cast<int>(kRows - rows) + 1);
      copies.push_back({block.Slice(s0, s0 + rows), block.Slice(d0, d0 + rows)});
      dst_rows.push_back({d0, d0 + rows});
      src_rows.push_back({s0, s0 + rows});
    }
    auto meet = [](std::pair<int64_t, int64_t> x, std::pair<int64_t, int64_t> y) {
      return x.first < x.second && y.first < y.second && x.first < y.second && y.first < x.second;
    };
    bool conflict = false;
    for (int i = 0; i < n; ++i) {
      for (int j = 0; j < n; ++j) {
        if (i != j && (meet(dst_rows[i], dst_rows[j]) || meet(dst_rows[i], src_rows[j]))) conflict = true;
      }
    }
    const absl::Status s = backend_->CopyMany(copies);
    ASSERT_EQ(s.ok(), !conflict) << "trial " << trial << ": " << s;
    if (!conflict) continue;
    ++refused;
    EXPECT_THAT(std::string(s.message()), HasSubstr("overlaps copy"));
    ASSERT_EQ(std::memcmp(before.data(), block.raw(), block.nbytes()), 0) << "trial " << trial;
  }
  EXPECT_GT(refused, 40);  // both verdicts were exercised
  EXPECT_LT(refused, 360);
}

// ---- GEMM --------------------------------------------------------------------------------------

struct GemmShape {
  int64_t m, n, k;
};

std::vector<double> RefGemm(const Tensor& x, const Tensor& w, const Tensor& bias, GemmEpilogue epilogue,
                            const std::vector<double>* y0) {
  const int64_t m = x.dim(0), k = x.dim(1), n = w.dim(0);
  std::vector<double> ref(static_cast<size_t>(m * n));
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t j = 0; j < n; ++j) {
      double acc = bias.defined() ? bias.data<float>()[j] : 0.0;
      for (int64_t l = 0; l < k; ++l) {
        acc += static_cast<double>(x.data<float>()[i * k + l]) * w.data<float>()[j * k + l];
      }
      switch (epilogue) {
        case GemmEpilogue::kNone:
          break;
        case GemmEpilogue::kGeluTanh:
          acc = RefGelu(acc);
          break;
        case GemmEpilogue::kSilu:
          acc = RefSilu(acc);
          break;
        case GemmEpilogue::kGeluTanhGate:  // RefGatedGemm
          break;
      }
      if (y0 != nullptr) acc += (*y0)[i * n + j];
      ref[i * n + j] = acc;
    }
  }
  return ref;
}

TEST_F(CpuBackendTest, GemmMatchesReference) {
  const GemmShape shapes[] = {{1, 5, 17}, {3, 64, 72}, {51, 33, 17}, {67, 128, 72}, {3, 16, 2048}, {2, 7, 0}};
  for (const GemmShape& s : shapes) {
    for (bool with_bias : {false, true}) {
      for (GemmEpilogue epilogue : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanh, GemmEpilogue::kSilu}) {
        SCOPED_TRACE(absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " bias=", with_bias,
                                  " epilogue=", static_cast<int>(epilogue)));
        Tensor x = Random({s.m, s.k});
        Tensor w = Random({s.n, s.k}, 1.0f / std::sqrt(static_cast<float>(std::max<int64_t>(s.k, 1))));
        Tensor bias = with_bias ? Random({s.n}) : Tensor();
        Guarded y = Output({s.m, s.n});
        ASSERT_TRUE(backend_->Gemm(x, w, bias, epilogue, GemmOutput::kOverwrite, y.out).ok());
        ExpectClose(y.out, RefGemm(x, w, bias, epilogue, nullptr));
        ExpectGuardsIntact(y);
      }
    }
  }
}

// y [M, F] = gelu_tanh(h[:, :F]) · h[:, F:] for h = x·wᵀ + bias, in double.
std::vector<double> RefGatedGemm(const Tensor& x, const Tensor& w, const Tensor& bias) {
  const std::vector<double> h = RefGemm(x, w, bias, GemmEpilogue::kNone, nullptr);
  const int64_t m = x.dim(0), f = w.dim(0) / 2;
  std::vector<double> ref(static_cast<size_t>(m * f));
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t j = 0; j < f; ++j) ref[i * f + j] = RefGelu(h[i * 2 * f + j]) * h[i * 2 * f + f + j];
  }
  return ref;
}

// Each element's size before cancellation: |gelu(a)|·|b|_abs + max|gelu'|·|a|_abs·|b| for a, b the
// gate and up halves of h, with |·|_abs the product over |x|, |w| and |bias| (the sums' terms
// added without their signs). fp32 rounding of the dot products scales with these, not with
// |gelu(a)·b|, which can be near 0 (one output element of K = 3 is, sometimes).
std::vector<double> GatedGemmScale(const Tensor& x, const Tensor& w, const Tensor& bias) {
  auto abs_of = [](const Tensor& t) {
    if (!t.defined()) return Tensor();
    absl::StatusOr<Tensor> a = Tensor::Host(DType::kF32, t.shape());
    BLURR_CHECK(a.ok()) << a.status();
    const float* from = t.data<float>();
    float* to = a->data<float>();
    for (int64_t i = 0; i < a->numel(); ++i) to[i] = std::fabs(from[i]);
    return *std::move(a);
  };
  const std::vector<double> h = RefGemm(x, w, bias, GemmEpilogue::kNone, nullptr);
  const std::vector<double> h_abs = RefGemm(abs_of(x), abs_of(w), abs_of(bias), GemmEpilogue::kNone, nullptr);
  const int64_t m = x.dim(0), f = w.dim(0) / 2;
  std::vector<double> scale(static_cast<size_t>(m * f));
  for (int64_t i = 0; i < m; ++i) {
    for (int64_t j = 0; j < f; ++j) {
      const int64_t a = i * 2 * f + j, b = a + f;
      scale[i * f + j] = std::fabs(RefGelu(h[a])) * h_abs[b] + 1.13 * h_abs[a] * std::fabs(h[b]);
    }
  }
  return scale;
}

TEST_F(CpuBackendTest, GemmGatedEpilogueIsGeluGateOfTheProduct) {
  const GemmShape shapes[] = {{1, 2, 3}, {51, 64, 72}, {67, 130, 17}, {3, 8, 0}};
  for (const GemmShape& s : shapes) {
    for (bool with_bias : {false, true}) {
      SCOPED_TRACE(absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " bias=", with_bias));
      Tensor x = Random({s.m, s.k});
      Tensor w = Random({s.n, s.k}, 0.3f);
      Tensor bias = with_bias ? Random({s.n}) : Tensor();
      Guarded y = Output({s.m, s.n / 2});
      ASSERT_TRUE(backend_->Gemm(x, w, bias, GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite, y.out).ok());
      {
        // Relative L2 against the reference, with room for fp32 rounding of the uncancelled sizes.
        const std::vector<double> ref = RefGatedGemm(x, w, bias);
        const std::vector<double> scale = GatedGemmScale(x, w, bias);
        const float* o = y.out.data<float>();
        double err = 0, norm = 0, size = 0;
        for (size_t i = 0; i < ref.size(); ++i) {
          ASSERT_TRUE(std::isfinite(o[i])) << "element " << i;
          err += (o[i] - ref[i]) * (o[i] - ref[i]);
          norm += ref[i] * ref[i];
          size += scale[i] * scale[i];
        }
        EXPECT_LE(std::sqrt(err), kTol * std::sqrt(norm) + 1e-6 * std::sqrt(size))
            << "L2 error " << std::sqrt(err) << " against a reference of L2 " << std::sqrt(norm);
      }
      ExpectGuardsIntact(y);
      // The same as the two-op form.
      Tensor h = Alloc(DType::kF32, {s.m, s.n});
      ASSERT_TRUE(backend_->Gemm(x, w, bias, GemmEpilogue::kNone, GemmOutput::kOverwrite, h).ok());
      Tensor two_op = Alloc(DType::kF32, {s.m, s.n / 2});
      ASSERT_TRUE(backend_->GeluTanhGate(h, two_op).ok());
      EXPECT_EQ(Values(y.out), Values(two_op));
    }
  }
  Tensor x = Random({3, 8});
  ExpectInvalid(backend_->Gemm(x, Random({5, 8}), Tensor(), GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite,
                               Alloc(DType::kF32, {3, 2})),
                {"Gemm", "w", "[2·F, K]"});
  ExpectInvalid(backend_->Gemm(x, Random({6, 8}), Tensor(), GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite,
                               Alloc(DType::kF32, {3, 6})),
                {"Gemm", "y", "[M=3, F=N/2=3]", "[3, 6]"});
  ExpectInvalid(backend_->Gemm(x, Random({6, 8}), Tensor(), GemmEpilogue::kGeluTanhGate, GemmOutput::kAccumulate,
                               Alloc(DType::kF32, {3, 3})),
                {"Gemm", "kAccumulate"});
  ExpectInvalid(backend_->Activation(x, GemmEpilogue::kGeluTanhGate, Alloc(DType::kF32, {3, 8})),
                {"Activation", "non-elementwise"});
}

TEST_F(CpuBackendTest, RmsNormGemmIsRmsNormThenGemm) {
  const GemmShape shapes[] = {{1, 4, 8}, {51, 64, 72}, {67, 130, 17}};
  for (const GemmShape& s : shapes) {
    for (GemmEpilogue epilogue : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanh, GemmEpilogue::kGeluTanhGate}) {
      SCOPED_TRACE(absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " epilogue=", static_cast<int>(epilogue)));
      Tensor x = Random({s.m, s.k}, 2.0f);
      Tensor norm_w = Random({s.k}, 0.1f);
      Tensor w = Random({s.n, s.k}, 0.3f);
      Tensor bias = Random({s.n});
      const int64_t out_n = epilogue == GemmEpilogue::kGeluTanhGate ? s.n / 2 : s.n;
      Guarded y = Output({s.m, out_n});
      ASSERT_TRUE(backend_->RmsNormGemm(x, norm_w, 1e-6f, w, bias, epilogue, y.out).ok());
      ExpectGuardsIntact(y);
      Tensor h = Alloc(DType::kF32, {s.m, s.k});
      ASSERT_TRUE(backend_->RmsNorm(x, norm_w, 1e-6f, h).ok());
      Tensor two_op = Alloc(DType::kF32, {s.m, out_n});
      ASSERT_TRUE(backend_->Gemm(h, w, bias, epilogue, GemmOutput::kOverwrite, two_op).ok());
      EXPECT_EQ(Values(y.out), Values(two_op));
    }
  }
  Tensor x = Random({3, 8});
  Tensor w = Random({4, 8});
  Tensor y = Alloc(DType::kF32, {3, 4});
  ExpectInvalid(backend_->RmsNormGemm(x, Random({7}), 1e-6f, w, Tensor(), GemmEpilogue::kNone, y),
                {"RmsNormGemm", "norm_w", "[K=8]", "[7]"});
  ExpectInvalid(backend_->RmsNormGemm(x, Random({8}), -1.0f, w, Tensor(), GemmEpilogue::kNone, y),
                {"RmsNormGemm", "eps"});
  ExpectInvalid(backend_->RmsNormGemm(x, Random({8}), 1e-6f, Random({4, 7}), Tensor(), GemmEpilogue::kNone, y),
                {"RmsNormGemm", "w must be [N, K=8]"});
  ExpectInvalid(
      backend_->RmsNormGemm(x, Random({8}), 1e-6f, w, Tensor(), GemmEpilogue::kNone, Alloc(DType::kF32, {3, 5})),
      {"RmsNormGemm", "y"});
}

TEST_F(CpuBackendTest, RmsNormQkvRopeIsNormGemmThenSplit) {
  const int64_t t = 5, k = 24;
  const int nh = 2, nkv = 1, hd = 8;
  const int64_t width = (nh + 2 * nkv) * hd;
  Tensor x = Random({t, k}, 2.0f);
  Tensor norm_w = Random({k}, 0.1f);
  Tensor w = Random({width, k}, 0.3f);
  Tensor pos = Tensor::Host(DType::kI32, {t}).value();
  for (int64_t i = 0; i < t; ++i) pos.data<int32_t>()[i] = static_cast<int32_t>(3 * i + 1);
  Tensor q = Alloc(DType::kF32, {t, nh * hd}), kk = Alloc(DType::kF32, {t, nkv * hd}),
         v = Alloc(DType::kF32, {t, nkv * hd});
  ASSERT_TRUE(backend_->RmsNormQkvRope(x, norm_w, 1e-6f, w, pos, nh, nkv, hd, 10000.0f, q, kk, v).ok());
  Tensor qkv = Alloc(DType::kF32, {t, width});
  ASSERT_TRUE(backend_->RmsNormGemm(x, norm_w, 1e-6f, w, Tensor(), GemmEpilogue::kNone, qkv).ok());
  Tensor q2 = Alloc(DType::kF32, {t, nh * hd}), k2 = Alloc(DType::kF32, {t, nkv * hd}),
         v2 = Alloc(DType::kF32, {t, nkv * hd});
  ASSERT_TRUE(backend_->SplitQkvRope(qkv, pos, nh, nkv, hd, 10000.0f, q2, k2, v2).ok());
  EXPECT_EQ(Values(q), Values(q2));
  EXPECT_EQ(Values(kk), Values(k2));
  EXPECT_EQ(Values(v), Values(v2));
  ExpectInvalid(backend_->RmsNormQkvRope(x, norm_w, 1e-6f, w, Tensor(), nh, nkv, hd, 10000.0f, q, kk, v),
                {"RmsNormQkvRope", "positions"});
  ExpectInvalid(backend_->RmsNormQkvRope(x, Random({k + 1}), 1e-6f, w, pos, nh, nkv, hd, 10000.0f, q, kk, v),
                {"norm_w"});
}

// Backend::DecoderLayer's default is exactly its five ops in order (bitwise), with the K/V of the
// rows written into the cache rows [cache_row0, +T) and the attention over rows [0, key_rows).
TEST_F(CpuBackendTest, DecoderLayerIsItsCompositionOfOps) {
  const int64_t t = 5, w = 16, f = 12, prefix = 7, tk = prefix + t;
  const int nh = 2, hd = 8;
  const int64_t qw = nh * hd;
  DecoderLayerOp op;
  op.attn_norm = Random({w}, 0.1f);
  op.ffw_norm = Random({w}, 0.1f);
  op.qkv_w = Random({qw + 2 * hd, w}, 0.3f);
  op.o_w = Random({w, qw}, 0.3f);
  op.gate_up_w = Random({2 * f, w}, 0.3f);
  op.down_w = Random({w, f}, 0.3f);
  op.num_heads = nh;
  op.num_kv_heads = 1;
  op.head_dim = hd;
  op.scale = 0.35f;
  op.x = Random({t, w});
  op.positions = Tensor::Host(DType::kI32, {t}).value();
  for (int64_t i = 0; i < t; ++i) op.positions.data<int32_t>()[i] = static_cast<int32_t>(prefix + i);
  op.k_cache = Random({tk + 2, hd});
  op.v_cache = Random({tk + 2, hd});
  op.cache_row0 = prefix;
  op.key_rows = tk;
  op.mask.kv_len = Tensor::Host(DType::kI32, {t}).value();
  for (int64_t i = 0; i < t; ++i) op.mask.kv_len.data<int32_t>()[i] = static_cast<int32_t>(i == 0 ? prefix + 1 : tk);
  op.q = Alloc(DType::kF32, {t, qw});
  op.attn = Alloc(DType::kF32, {t, qw});
  op.act = Alloc(DType::kF32, {t, f});
  // The same ops by hand on copies.
  Tensor x2 = Alloc(DType::kF32, {t, w}), kc = Alloc(DType::kF32, {tk + 2, hd}), vc = Alloc(DType::kF32, {tk + 2, hd});
  ASSERT_TRUE(backend_->Copy(op.x, x2).ok());
  ASSERT_TRUE(backend_->Copy(op.k_cache, kc).ok());
  ASSERT_TRUE(backend_->Copy(op.v_cache, vc).ok());
  Tensor q2 = Alloc(DType::kF32, {t, qw}), attn2 = Alloc(DType::kF32, {t, qw}), act2 = Alloc(DType::kF32, {t, f});
  ASSERT_TRUE(backend_->RmsNormQkvRope(x2, op.attn_norm, op.eps, op.qkv_w, op.positions, nh, 1, hd, 10000.0f, q2,
                                       kc.Slice(prefix, tk), vc.Slice(prefix, tk))
                  .ok());
  ASSERT_TRUE(backend_->Attention(q2, kc.Slice(0, tk), vc.Slice(0, tk), op.mask, nh, 1, hd, op.scale,
                                  AttentionImpl::kFused, attn2)
                  .ok());
  ASSERT_TRUE(backend_->Gemm(attn2, op.o_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, x2).ok());
  ASSERT_TRUE(
      backend_->RmsNormGemm(x2, op.ffw_norm, op.eps, op.gate_up_w, Tensor(), GemmEpilogue::kGeluTanhGate, act2).ok());
  ASSERT_TRUE(backend_->Gemm(act2, op.down_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, x2).ok());

  ASSERT_TRUE(backend_->DecoderLayer(op).ok());
  EXPECT_EQ(Values(op.x), Values(x2));
  EXPECT_EQ(Values(op.k_cache), Values(kc));
  EXPECT_EQ(Values(op.v_cache), Values(vc));

  // With next_attn_norm the layer also leaves RmsNorm(x after it) in h; h_ready changes nothing
  // here (the default composition normalizes x itself).
  Tensor x3 = Alloc(DType::kF32, {t, w}), want_h = Alloc(DType::kF32, {t, w});
  ASSERT_TRUE(backend_->Copy(op.x, x3).ok());
  const Tensor next_norm = Random({w}, 0.1f);
  ASSERT_TRUE(backend_->Copy(x3, x2).ok());
  DecoderLayerOp carried = op;
  carried.x = x3;
  carried.h = Alloc(DType::kF32, {t, w});
  carried.next_attn_norm = next_norm;
  carried.h_ready = true;
  ASSERT_TRUE(backend_->DecoderLayer(carried).ok());
  DecoderLayerOp plain = op;
  plain.x = x2;
  ASSERT_TRUE(backend_->DecoderLayer(plain).ok());
  EXPECT_EQ(Values(x3), Values(x2));
  ASSERT_TRUE(backend_->RmsNorm(x2, next_norm, op.eps, want_h).ok());
  EXPECT_EQ(Values(carried.h), Values(want_h));

  DecoderLayerOp bad = op;
  bad.cache_row0 = tk - 2;  // the rows would run past the keys
  ExpectInvalid(backend_->DecoderLayer(bad), {"DecoderLayer", "cache rows"});
  bad = op;
  bad.k_cache = Tensor();
  ExpectInvalid(backend_->DecoderLayer(bad), {"DecoderLayer", "k_cache"});
  bad = op;
  bad.next_attn_norm = next_norm;  // h undefined
  ExpectInvalid(backend_->DecoderLayer(bad), {"DecoderLayer", "h (h_ready or next_attn_norm)"});
  bad.h = Alloc(DType::kF32, {t, w});
  bad.next_attn_norm = Random({w + 1}, 0.1f);
  ExpectInvalid(backend_->DecoderLayer(bad), {"DecoderLayer", "next_attn_norm"});
}

// GemmResidualNorm's default is Gemm (accumulating into x) then RmsNorm or LayerNorm, bitwise, and
// every argument is checked before x changes.
TEST_F(CpuBackendTest, GemmResidualNormIsGemmThenNorm) {
  const int64_t m = 5, n = 16, k = 12;
  const Tensor in = Random({m, k}), w = Random({n, k}, 0.3f), bias = Random({n}), nw = Random({n}, 0.1f);
  const Tensor nb = Random({n}, 0.1f);
  for (int norm = 0; norm < 3; ++norm) {
    for (bool with_bias : {false, true}) {
      SCOPED_TRACE(absl::StrCat("norm ", norm, " bias ", with_bias));
      const Tensor b = with_bias ? bias : Tensor();
      const Tensor gain = norm > 0 ? nw : Tensor(), shift = norm == 2 ? nb : Tensor();
      Tensor x = Random({m, n}), x2 = Alloc(DType::kF32, {m, n});
      ASSERT_TRUE(backend_->Copy(x, x2).ok());
      Tensor out = Alloc(DType::kF32, {m, n}), out2 = Alloc(DType::kF32, {m, n});
      ASSERT_TRUE(backend_->GemmResidualNorm(in, w, b, x, gain, shift, 1e-6f, out).ok());
      ASSERT_TRUE(backend_->Gemm(in, w, b, GemmEpilogue::kNone, GemmOutput::kAccumulate, x2).ok());
      if (norm == 1) {
        ASSERT_TRUE(backend_->RmsNorm(x2, nw, 1e-6f, out2).ok());
      } else if (norm == 2) {
        ASSERT_TRUE(backend_->LayerNorm(x2, nw, nb, 1e-6f, out2).ok());
      }
      EXPECT_EQ(Values(x), Values(x2));
      EXPECT_EQ(Values(out), Values(out2));
    }
  }
  Tensor x = Random({m, n});
  const std::vector<double> x0 = Values(x);
  Tensor out = Alloc(DType::kF32, {m, n});
  ExpectInvalid(backend_->GemmResidualNorm(in, w, Tensor(), x, Tensor(), nb, 1e-6f, out),
                {"GemmResidualNorm", "norm_b"});
  ExpectInvalid(backend_->GemmResidualNorm(in, w, Tensor(), x, nw, Tensor(), 1e-6f, x), {"GemmResidualNorm", "alias"});
  ExpectInvalid(backend_->GemmResidualNorm(in, w, Tensor(), x, nw, Tensor(), 1e-6f, Tensor()),
                {"GemmResidualNorm", "out"});
  ExpectInvalid(backend_->GemmResidualNorm(in, w, Tensor(), x, Random({n + 1}), Tensor(), 1e-6f, out), {"RmsNorm"});
  ExpectInvalid(backend_->GemmResidualNorm(x, w, Tensor(), x, nw, Tensor(), 1e-6f, out), {"GemmResidualNorm"});
  EXPECT_EQ(Values(x), x0);  // no failed call changed x
}

TEST_F(CpuBackendTest, GemmAccumulateAddsToOutput) {
  const GemmShape shapes[] = {{1, 5, 17}, {51, 33, 72}, {67, 128, 17}};
  for (const GemmShape& s : shapes) {
    for (bool with_bias : {false, true}) {
      SCOPED_TRACE(absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " bias=", with_bias));
      Tensor x = Random({s.m, s.k});
      Tensor w = Random({s.n, s.k}, 0.2f);
      Tensor bias = with_bias ? Random({s.n}) : Tensor();
      Guarded y = RandomOutput({s.m, s.n});
      const std::vector<double> y0 = Values(y.out);
      ASSERT_TRUE(backend_->Gemm(x, w, bias, GemmEpilogue::kNone, GemmOutput::kAccumulate, y.out).ok());
      ExpectClose(y.out, RefGemm(x, w, bias, GemmEpilogue::kNone, &y0));
      ExpectGuardsIntact(y);
    }
  }
  Tensor x = Random({3, 8});
  Tensor w = Random({4, 8});
  Guarded y = RandomOutput({3, 4});
  ExpectInvalid(backend_->Gemm(x, w, Tensor(), GemmEpilogue::kGeluTanh, GemmOutput::kAccumulate, y.out),
                {"Gemm", "kAccumulate"});
}

TEST_F(CpuBackendTest, GemmWithNoRows) {
  Tensor x = Random({0, 16});
  Tensor w = Random({8, 16});
  Guarded y = Output({0, 8});
  EXPECT_TRUE(backend_->Gemm(x, w, Random({8}), GemmEpilogue::kGeluTanh, GemmOutput::kOverwrite, y.out).ok());
  EXPECT_TRUE(backend_->Gemm(x, w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, y.out).ok());
  ExpectGuardsIntact(y);
}

TEST_F(CpuBackendTest, GemmRejectsBadArguments) {
  Tensor x = Random({3, 1024});
  Tensor y = Alloc(DType::kF32, {3, 2048});
  const absl::Status bad_w =
      backend_->Gemm(x, Random({2048, 2048}), Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y);
  ExpectInvalid(bad_w, {"Gemm: w must be [N, K=1024], got [2048, 2048]"});
  Tensor w = Random({2048, 1024});
  ExpectInvalid(backend_->Gemm(x, w, Random({2047}), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
                {"Gemm", "bias", "[2047]"});
  ExpectInvalid(
      backend_->Gemm(x, w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, Alloc(DType::kF32, {3, 2047})),
      {"Gemm", "y", "[3, 2047]"});
  ExpectInvalid(backend_->Gemm(Random({3, 4, 1024}), w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
                {"Gemm", "x"});
  ExpectInvalid(
      backend_->Gemm(Alloc(DType::kBF16, {3, 1024}), w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
      {"Gemm", "x", "bf16"});
  ExpectInvalid(
      backend_->Gemm(x, Alloc(DType::kF16, {2048, 1024}), Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
      {"Gemm", "w", "f16"});
  ExpectInvalid(backend_->Gemm(x, Tensor(), Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
                {"Gemm", "w", "undefined"});
  ExpectInvalid(backend_->Gemm(x, w, Tensor(), static_cast<GemmEpilogue>(9), GemmOutput::kOverwrite, y),
                {"Gemm", "epilogue"});
}

// ---- norms, add, activations -----------------------------------------------------------------

TEST_F(CpuBackendTest, RmsNormUsesOnePlusWeight) {
  const int64_t rows[] = {1, 3, 51, 300};
  const int64_t widths[] = {17, 72, 1024};
  for (int64_t m : rows) {
    for (int64_t c : widths) {
      for (float eps : {1e-6f, 0.5f}) {
        SCOPED_TRACE(absl::StrCat("M=", m, " C=", c, " eps=", eps));
        Tensor x = Random({m, c}, 0.3f);
        Tensor w = Random({c}, 0.5f);
        Guarded out = Output({m, c});
        ASSERT_TRUE(backend_->RmsNorm(x, w, eps, out.out).ok());
        std::vector<double> ref(static_cast<size_t>(m * c));
        for (int64_t i = 0; i < m; ++i) {
          double ss = 0;
          for (int64_t j = 0; j < c; ++j)
            ss += static_cast<double>(x.data<float>()[i * c + j]) * x.data<float>()[i * c + j];
          const double inv = 1.0 / std::sqrt(ss / c + eps);
          for (int64_t j = 0; j < c; ++j)
            ref[i * c + j] = x.data<float>()[i * c + j] * inv * (1.0 + w.data<float>()[j]);
        }
        ExpectClose(out.out, ref);
        ExpectGuardsIntact(out);
      }
    }
  }
  // In place.
  Tensor x = Random({5, 40});
  Tensor w = Random({40});
  Tensor expected = Alloc(DType::kF32, {5, 40});
  ASSERT_TRUE(backend_->RmsNorm(x, w, 1e-6f, expected).ok());
  ASSERT_TRUE(backend_->RmsNorm(x, w, 1e-6f, x).ok());
  EXPECT_EQ(std::memcmp(x.raw(), expected.raw(), x.nbytes()), 0);
  ExpectInvalid(backend_->RmsNorm(x, Random({41}), 1e-6f, x), {"RmsNorm", "w", "[41]"});
  ExpectInvalid(backend_->RmsNorm(x, w, 1e-6f, Alloc(DType::kF32, {6, 40})), {"RmsNorm", "out"});
  ExpectInvalid(backend_->RmsNorm(Alloc(DType::kBF16, {5, 40}), w, 1e-6f, x), {"RmsNorm", "x", "bf16"});
  ExpectInvalid(backend_->RmsNorm(x, w, -1.0f, x), {"RmsNorm", "eps"});
}

TEST_F(CpuBackendTest, LayerNormMatchesReference) {
  const int64_t rows[] = {1, 3, 67};
  const int64_t widths[] = {17, 72, 1152};
  for (int64_t m : rows) {
    for (int64_t c : widths) {
      for (float eps : {1e-6f, 0.25f}) {
        SCOPED_TRACE(absl::StrCat("M=", m, " C=", c, " eps=", eps));
        Tensor x = Random({m, c}, 0.5f, 3.0f);  // a large mean, which the norm must remove
        Tensor w = Random({c});
        Tensor b = Random({c});
        Guarded out = Output({m, c});
        ASSERT_TRUE(backend_->LayerNorm(x, w, b, eps, out.out).ok());
        std::vector<double> ref(static_cast<size_t>(m * c));
        for (int64_t i = 0; i < m; ++i) {
          const float* xi = x.data<float>() + i * c;
          double mean = 0, var = 0;
          for (int64_t j = 0; j < c; ++j) mean += xi[j];
          mean /= c;
          for (int64_t j = 0; j < c; ++j) var += (xi[j] - mean) * (xi[j] - mean);
          var /= c;
          for (int64_t j = 0; j < c; ++j) {
            ref[i * c + j] = (xi[j] - mean) / std::sqrt(var + eps) * w.data<float>()[j] + b.data<float>()[j];
          }
        }
        ExpectClose(out.out, ref);
        ExpectGuardsIntact(out);
      }
    }
  }
  Tensor x = Random({3, 8});
  ExpectInvalid(backend_->LayerNorm(x, Random({8}), Tensor(), 1e-6f, x), {"LayerNorm", "b", "undefined"});
  ExpectInvalid(backend_->LayerNorm(x, Random({8}), Random({9}), 1e-6f, x), {"LayerNorm", "b", "[9]"});
}

TEST_F(CpuBackendTest, AddSameShapeAndBroadcast) {
  for (const Shape& shape : {Shape{1, 17}, Shape{51, 72}, Shape{3, 4, 5}}) {
    Tensor a = Random(shape);
    Tensor b = Random(shape);
    Guarded out = Output(shape);
    ASSERT_TRUE(backend_->Add(a, b, out.out).ok());
    std::vector<double> ref(static_cast<size_t>(a.numel()));
    for (size_t i = 0; i < ref.size(); ++i) ref[i] = static_cast<double>(a.data<float>()[i]) + b.data<float>()[i];
    ExpectClose(out.out, ref);
    ExpectGuardsIntact(out);
  }
  for (int64_t m : {1, 3, 67}) {
    Tensor a = Random({m, 17});
    Tensor b = Random({17});
    Guarded out = Output({m, 17});
    ASSERT_TRUE(backend_->Add(a, b, out.out).ok());
    std::vector<double> ref(static_cast<size_t>(m * 17));
    for (int64_t i = 0; i < m; ++i) {
      for (int64_t j = 0; j < 17; ++j)
        ref[i * 17 + j] = static_cast<double>(a.data<float>()[i * 17 + j]) + b.data<float>()[j];
    }
    ExpectClose(out.out, ref);
    ExpectGuardsIntact(out);
  }
  // In place into a.
  Tensor a = Random({4, 9});
  Tensor b = Random({9});
  const std::vector<double> a0 = Values(a);
  ASSERT_TRUE(backend_->Add(a, b, a).ok());
  for (int i = 0; i < 36; ++i) EXPECT_EQ(a.data<float>()[i], static_cast<float>(a0[i]) + b.data<float>()[i % 9]);
  ExpectInvalid(backend_->Add(a, Random({8}), a), {"Add", "b", "[8]"});
  ExpectInvalid(backend_->Add(a, Random({9, 4}), a), {"Add", "b"});
  ExpectInvalid(backend_->Add(a, b, Alloc(DType::kF32, {4, 8})), {"Add", "out"});
}

TEST_F(CpuBackendTest, GeluTanhGateMatchesReference) {
  for (int64_t m : {1, 3, 67}) {
    for (int64_t f : {17, 72, 2048}) {
      SCOPED_TRACE(absl::StrCat("M=", m, " F=", f));
      Tensor gate_up = Random({m, 2 * f}, 2.0f);
      Guarded out = Output({m, f});
      ASSERT_TRUE(backend_->GeluTanhGate(gate_up, out.out).ok());
      std::vector<double> ref(static_cast<size_t>(m * f));
      for (int64_t i = 0; i < m; ++i) {
        for (int64_t j = 0; j < f; ++j) {
          ref[i * f + j] = RefGelu(gate_up.data<float>()[i * 2 * f + j]) * gate_up.data<float>()[i * 2 * f + f + j];
        }
      }
      ExpectClose(out.out, ref);
      ExpectGuardsIntact(out);
    }
  }
  ExpectInvalid(backend_->GeluTanhGate(Random({3, 9}), Alloc(DType::kF32, {3, 4})), {"GeluTanhGate", "gate_up"});
  ExpectInvalid(backend_->GeluTanhGate(Random({3, 8}), Alloc(DType::kF32, {3, 8})), {"GeluTanhGate", "out"});
}

TEST_F(CpuBackendTest, ActivationMatchesReference) {
  for (GemmEpilogue act : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanh, GemmEpilogue::kSilu}) {
    SCOPED_TRACE(static_cast<int>(act));
    Tensor x = Random({51, 72}, 3.0f);
    Guarded out = Output({51, 72});
    ASSERT_TRUE(backend_->Activation(x, act, out.out).ok());
    std::vector<double> ref = Values(x);
    for (double& v : ref) v = act == GemmEpilogue::kGeluTanh ? RefGelu(v) : act == GemmEpilogue::kSilu ? RefSilu(v) : v;
    ExpectClose(out.out, ref);
    ExpectGuardsIntact(out);
    // In place gives the same bits.
    ASSERT_TRUE(backend_->Activation(x, act, x).ok());
    EXPECT_EQ(std::memcmp(x.raw(), out.out.raw(), x.nbytes()), 0);
  }
  ExpectInvalid(backend_->Activation(Random({3, 4}), GemmEpilogue::kSilu, Alloc(DType::kF32, {4, 3})),
                {"Activation", "out"});
}

TEST_F(CpuBackendTest, SoftmaxMatchesReference) {
  for (int64_t r : {1, 3, 51}) {
    for (int64_t n : {1, 17, 72}) {
      SCOPED_TRACE(absl::StrCat("R=", r, " N=", n));
      Tensor x = Random({r, n}, 30.0f);  // e^(30·3) overflows float unless the max is subtracted
      Guarded out = Output({r, n});
      ASSERT_TRUE(backend_->Softmax(x, out.out).ok());
      std::vector<double> ref(static_cast<size_t>(r * n));
      for (int64_t i = 0; i < r; ++i) {
        const float* xi = x.data<float>() + i * n;
        const double max = *std::max_element(xi, xi + n);
        double sum = 0;
        for (int64_t j = 0; j < n; ++j) sum += std::exp(xi[j] - max);
        for (int64_t j = 0; j < n; ++j) ref[i * n + j] = std::exp(xi[j] - max) / sum;
      }
      ExpectClose(out.out, ref);
      ExpectGuardsIntact(out);
    }
  }
  // A row of −inf (every logit masked) is all zeros, never NaN.
  Tensor x = Alloc(DType::kF32, {1, 4});
  std::fill(x.data<float>(), x.data<float>() + 4, -std::numeric_limits<float>::infinity());
  Tensor out = Alloc(DType::kF32, {1, 4});
  ASSERT_TRUE(backend_->Softmax(x, out).ok());
  for (int j = 0; j < 4; ++j) EXPECT_EQ(out.data<float>()[j], 0.0f);
  ExpectInvalid(backend_->Softmax(Random({3, 4}), Alloc(DType::kF32, {3, 5})), {"Softmax", "out"});
}

// ---- SplitQkvRope --------------------------------------------------------------------------------

struct HeadShape {
  int nh, nkv, hd;
};

TEST_F(CpuBackendTest, SplitQkvRopeMatchesReference) {
  const HeadShape heads[] = {{8, 1, 256}, {4, 2, 16}, {2, 2, 72}, {0, 1, 16}};
  for (const HeadShape& hs : heads) {
    for (int64_t t : {1, 3, 51}) {
      for (bool rope : {true, false}) {
        SCOPED_TRACE(absl::StrCat("NH=", hs.nh, " NKV=", hs.nkv, " HD=", hs.hd, " T=", t, " rope=", rope));
        const int64_t qw = int64_t{hs.nh} * hs.hd, kvw = int64_t{hs.nkv} * hs.hd;
        Tensor qkv = Random({t, qw + 2 * kvw});
        std::vector<int32_t> pos(static_cast<size_t>(t));
        for (auto& p : pos) p = static_cast<int32_t>(rng_.NextU64() % 1000);
        Tensor positions = rope ? I32(pos) : Tensor();
        constexpr float kMaxWavelength = 10000.0f;
        Guarded q = Output({t, qw});
        Guarded k = Output({t, kvw});  // k and v as row views of bigger "caches"
        Guarded v = Output({t, kvw});
        ASSERT_TRUE(
            backend_->SplitQkvRope(qkv, positions, hs.nh, hs.nkv, hs.hd, kMaxWavelength, q.out, k.out, v.out).ok());
        std::vector<double> q_ref(static_cast<size_t>(t * qw)), k_ref(static_cast<size_t>(t * kvw)),
            v_ref(static_cast<size_t>(t * kvw));
        const int64_t half = hs.hd / 2;
        for (int64_t r = 0; r < t; ++r) {
          const float* src = qkv.data<float>() + r * (qw + 2 * kvw);
          const auto head = [&](const float* in, double* out) {
            for (int64_t i = 0; i < hs.hd; ++i) out[i] = in[i];
            if (!rope) return;
            for (int64_t i = 0; i < half; ++i) {
              const double angle = pos[r] / std::pow(static_cast<double>(kMaxWavelength), 2.0 * i / hs.hd);
              out[i] = in[i] * std::cos(angle) - in[i + half] * std::sin(angle);
              out[i + half] = in[i + half] * std::cos(angle) + in[i] * std::sin(angle);
            }
          };
          for (int h = 0; h < hs.nh; ++h) head(src + h * hs.hd, q_ref.data() + r * qw + h * hs.hd);
          for (int h = 0; h < hs.nkv; ++h) head(src + qw + h * hs.hd, k_ref.data() + r * kvw + h * hs.hd);
          for (int64_t i = 0; i < kvw; ++i) v_ref[r * kvw + i] = src[qw + kvw + i];
        }
        ExpectClose(q.out, q_ref);
        ExpectClose(k.out, k_ref);
        ExpectClose(v.out, v_ref);
        ExpectGuardsIntact(q);
        ExpectGuardsIntact(k);
        ExpectGuardsIntact(v);
        if (!rope) {  // a plain split is an exact copy
          for (int64_t r = 0; r < t; ++r) {
            const float* src = qkv.data<float>() + r * (qw + 2 * kvw);
            EXPECT_EQ(std::memcmp(q.out.data<float>() + r * qw, src, qw * sizeof(float)), 0);
            EXPECT_EQ(std::memcmp(k.out.data<float>() + r * kvw, src + qw, kvw * sizeof(float)), 0);
          }
        }
        if (rope) {  // rotation keeps each head's norm
          for (int64_t r = 0; r < t; ++r) {
            const float* src = qkv.data<float>() + r * (qw + 2 * kvw);
            for (int h = 0; h < hs.nh; ++h) {
              double n_in = 0, n_out = 0;
              for (int i = 0; i < hs.hd; ++i) {
                n_in += static_cast<double>(src[h * hs.hd + i]) * src[h * hs.hd + i];
                const double o = q.out.data<float>()[r * qw + h * hs.hd + i];
                n_out += o * o;
              }
              ASSERT_NEAR(std::sqrt(n_out), std::sqrt(n_in), 1e-6 * std::sqrt(n_in));
            }
          }
        }
      }
    }
  }
}

std::vector<uint8_t> TensorBytes(const Tensor& t) {
  const uint8_t* p = static_cast<const uint8_t*>(t.raw());
  return std::vector<uint8_t>(p, p + t.nbytes());
}

// SplitQkvRopeScatter equals SplitQkvRope with each row's K/V moved to its mapped cache row; a map
// with a repeated or out-of-range row is refused before anything is written.
TEST_F(CpuBackendTest, SplitQkvRopeScatterMovesEachRowsKvToItsCacheRow) {
  const int64_t t = 6, nh = 2, nkv = 1, hd = 8, qw = nh * hd, kvw = nkv * hd, cap = 10;
  Tensor qkv = Random({t, qw + 2 * kvw});
  Tensor positions = I32({0, 1, 2, 7, 8, 9});
  Tensor q1 = Alloc(DType::kF32, {t, qw}), k1 = Alloc(DType::kF32, {t, kvw}), v1 = Alloc(DType::kF32, {t, kvw});
  ASSERT_TRUE(backend_->SplitQkvRope(qkv, positions, nh, nkv, hd, 10000.0f, q1, k1, v1).ok());
  const std::vector<int32_t> map = {9, 0, 4, 5, 1, 7};
  Tensor q2 = Alloc(DType::kF32, {t, qw}), kc = Alloc(DType::kF32, {cap, kvw}), vc = Alloc(DType::kF32, {cap, kvw});
  for (Tensor* c : {&kc, &vc}) std::fill_n(c->data<float>(), c->numel(), -7.0f);
  ASSERT_TRUE(backend_->SplitQkvRopeScatter(qkv, positions, nh, nkv, hd, 10000.0f, q2, kc, vc, I32(map)).ok());
  EXPECT_EQ(TensorBytes(q1), TensorBytes(q2));
  for (int64_t r = 0; r < t; ++r) {
    for (int64_t d = 0; d < kvw; ++d) {
      EXPECT_EQ(kc.data<float>()[map[r] * kvw + d], k1.data<float>()[r * kvw + d]) << r;
      EXPECT_EQ(vc.data<float>()[map[r] * kvw + d], v1.data<float>()[r * kvw + d]) << r;
    }
  }
  for (int64_t row : {2, 3, 6, 8}) EXPECT_EQ(kc.data<float>()[row * kvw], -7.0f) << "row " << row << " is unmapped";
  const absl::Status repeated = backend_->SplitQkvRopeScatter(qkv, positions, nh, nkv, hd, 10000.0f, q2, kc, vc,
                                                              I32({9, 0, 4, 5, 0, 7}));
  EXPECT_EQ(repeated.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(repeated.message().find("kv_rows[4] = 0 is repeated"), std::string::npos) << repeated;
  const absl::Status outside = backend_->SplitQkvRopeScatter(qkv, positions, nh, nkv, hd, 10000.0f, q2, kc, vc,
                                                             I32({9, 0, 4, 5, 10, 7}));
  EXPECT_EQ(outside.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(backend_->SplitQkvRopeScatter(qkv, positions, nh, nkv, hd, 10000.0f, q2, kc.Slice(0, 5), vc.Slice(0, 5),
                                          I32(map))
                .code(),
            absl::StatusCode::kInvalidArgument)
      << "a cache shorter than the rows";
}

// A RopeTable in place of the positions gives bit-identical results, in both ops that rotate.
TEST_F(CpuBackendTest, RopeTableInPlaceOfPositionsIsBitIdentical) {
  const HeadShape heads[] = {{8, 1, 256}, {2, 2, 72}, {0, 1, 16}};
  for (const HeadShape& hs : heads) {
    SCOPED_TRACE(absl::StrCat("NH=", hs.nh, " NKV=", hs.nkv, " HD=", hs.hd));
    const int64_t t = 51, qw = int64_t{hs.nh} * hs.hd, kvw = int64_t{hs.nkv} * hs.hd;
    std::vector<int32_t> pos(static_cast<size_t>(t));
    for (auto& p : pos) p = static_cast<int32_t>(rng_.NextU64() % 900);
    Tensor positions = I32(pos);
    Tensor table = Alloc(DType::kU8, {t, Backend::RopeTableBytes(hs.hd)});
    ASSERT_TRUE(backend_->RopeTable(positions, hs.hd, 10000.0f, table).ok());
    const double* cs = static_cast<const double*>(table.raw());
    EXPECT_EQ(cs[0], std::cos(pos[0] / 1.0));  // pair 0: timescale 1
    Tensor qkv = Random({t, qw + 2 * kvw});
    Tensor q1 = Alloc(DType::kF32, {t, qw}), k1 = Alloc(DType::kF32, {t, kvw}), v1 = Alloc(DType::kF32, {t, kvw});
    Tensor q2 = Alloc(DType::kF32, {t, qw}), k2 = Alloc(DType::kF32, {t, kvw}), v2 = Alloc(DType::kF32, {t, kvw});
    ASSERT_TRUE(backend_->SplitQkvRope(qkv, positions, hs.nh, hs.nkv, hs.hd, 10000.0f, q1, k1, v1).ok());
    ASSERT_TRUE(backend_->SplitQkvRope(qkv, table, hs.nh, hs.nkv, hs.hd, 10000.0f, q2, k2, v2).ok());
    EXPECT_EQ(TensorBytes(q1), TensorBytes(q2));
    EXPECT_EQ(TensorBytes(k1), TensorBytes(k2));
    EXPECT_EQ(TensorBytes(v1), TensorBytes(v2));
    if (hs.nh == 0) continue;
    const int64_t kdim = 24;
    Tensor x = Random({t, kdim}, 2.0f), norm_w = Random({kdim}, 0.1f), w = Random({qw + 2 * kvw, kdim}, 0.3f);
    ASSERT_TRUE(backend_->RmsNormQkvRope(x, norm_w, 1e-6f, w, positions, hs.nh, hs.nkv, hs.hd, 10000.0f, q1, k1, v1).ok());
    ASSERT_TRUE(backend_->RmsNormQkvRope(x, norm_w, 1e-6f, w, table, hs.nh, hs.nkv, hs.hd, 10000.0f, q2, k2, v2).ok());
    EXPECT_EQ(TensorBytes(q1), TensorBytes(q2));
    EXPECT_EQ(TensorBytes(k1), TensorBytes(k2));
  }
  // A table of the wrong shape, dtype or head dim is refused with what to fix.
  Tensor positions = I32({1, 2, 3});
  ExpectInvalid(backend_->RopeTable(positions, 16, 10000.0f, Alloc(DType::kU8, {3, 100})), {"RopeTable", "[T=3, HD/2"});
  ExpectInvalid(backend_->RopeTable(positions, 15, 10000.0f, Alloc(DType::kU8, {3, 112})), {"RopeTable", "even"});
  ExpectInvalid(backend_->RopeTable(positions, 16, 0.0f, Alloc(DType::kU8, {3, 128})), {"RopeTable", "max_wavelength"});
  ExpectInvalid(backend_->RopeTable(positions, 16, 10000.0f, Alloc(DType::kF32, {3, 32})), {"RopeTable", "u8"});
  ExpectInvalid(backend_->RopeTable(Alloc(DType::kF32, {3}), 16, 10000.0f, Alloc(DType::kU8, {3, 128})),
                {"RopeTable", "positions"});
  Tensor table = Alloc(DType::kU8, {3, 128});
  ASSERT_TRUE(backend_->RopeTable(positions, 16, 10000.0f, table).ok());
  Tensor qkv = Random({3, 48}), q = Alloc(DType::kF32, {3, 16}), k = Alloc(DType::kF32, {3, 16}),
         v = Alloc(DType::kF32, {3, 16});
  EXPECT_TRUE(backend_->SplitQkvRope(qkv, table, 1, 1, 16, 10000.0f, q, k, v).ok());
  ExpectInvalid(backend_->SplitQkvRope(Random({3, 24}), table, 1, 1, 8, 10000.0f, Alloc(DType::kF32, {3, 8}),
                                       Alloc(DType::kF32, {3, 8}), Alloc(DType::kF32, {3, 8})),
                {"SplitQkvRope", "RopeTable", "[T=3, HD/2·16=64]"});
}

TEST_F(CpuBackendTest, RopeHandComputedAndPositionZero) {
  // HD = 4, pos = 1, base 10000: angles 1 and 0.01. q = [1, 2, 3, 4], k = [5, 6, 7, 8], v = [9..12].
  Tensor qkv = Alloc(DType::kF32, {2, 12});
  for (int r = 0; r < 2; ++r) {
    for (int i = 0; i < 12; ++i) qkv.data<float>()[r * 12 + i] = static_cast<float>(i + 1);
  }
  Tensor positions = I32({1, 0});
  Guarded q = Output({2, 4}), k = Output({2, 4}), v = Output({2, 4});
  ASSERT_TRUE(backend_->SplitQkvRope(qkv, positions, 1, 1, 4, 10000.0f, q.out, k.out, v.out).ok());
  const double q_expected[] = {-1.9841106485555495, 1.959900667496664, 2.4623779024123156, 4.019799668334994};
  const double k_expected[] = {-3.1887853643145765, 5.919701335826659, 7.9894710651164615, 8.059599003338322};
  for (int i = 0; i < 4; ++i) {
    EXPECT_NEAR(q.out.data<float>()[i], q_expected[i], 1e-6) << i;
    EXPECT_NEAR(k.out.data<float>()[i], k_expected[i], 1e-6) << i;
    EXPECT_EQ(v.out.data<float>()[i], 9.0f + i);
  }
  // Position 0 is the identity, exactly.
  for (int i = 0; i < 4; ++i) {
    EXPECT_EQ(q.out.data<float>()[4 + i], 1.0f + i);
    EXPECT_EQ(k.out.data<float>()[4 + i], 5.0f + i);
  }
  ExpectGuardsIntact(q);
  ExpectGuardsIntact(k);
  ExpectGuardsIntact(v);
}

TEST_F(CpuBackendTest, SplitQkvRopeRejectsBadArguments) {
  Tensor qkv = Random({3, 10 * 16});
  Tensor q = Alloc(DType::kF32, {3, 128}), k = Alloc(DType::kF32, {3, 16}), v = Alloc(DType::kF32, {3, 16});
  Tensor pos = I32({0, 1, 2});
  EXPECT_TRUE(backend_->SplitQkvRope(qkv, pos, 8, 1, 16, 10000.0f, q, k, v).ok());
  ExpectInvalid(backend_->SplitQkvRope(Random({3, 9 * 16}), pos, 8, 1, 16, 10000.0f, q, k, v), {"SplitQkvRope", "qkv"});
  ExpectInvalid(backend_->SplitQkvRope(qkv, pos, 8, 1, 16, 10000.0f, q, Alloc(DType::kF32, {2, 16}), v),
                {"SplitQkvRope", "k", "[2, 16]"});
  ExpectInvalid(backend_->SplitQkvRope(qkv, I32({0, 1}), 8, 1, 16, 10000.0f, q, k, v), {"SplitQkvRope", "positions"});
  ExpectInvalid(backend_->SplitQkvRope(Random({3, 5 * 15}), pos, 3, 1, 15, 10000.0f, Alloc(DType::kF32, {3, 45}),
                                       Alloc(DType::kF32, {3, 15}), Alloc(DType::kF32, {3, 15})),
                {"SplitQkvRope", "even"});
  ExpectInvalid(backend_->SplitQkvRope(qkv, pos, 8, 0, 16, 10000.0f, q, k, v), {"SplitQkvRope"});
  ExpectInvalid(backend_->SplitQkvRope(qkv, pos, 8, 1, 16, 0.0f, q, k, v), {"SplitQkvRope", "max_wavelength"});
  // Without positions max_wavelength is unused (the vision tower passes 0).
  EXPECT_TRUE(backend_->SplitQkvRope(qkv, Tensor(), 8, 1, 16, 0.0f, q, k, v).ok());
}

// ---- attention -------------------------------------------------------------------------------

std::vector<double> RefAttention(const Tensor& q, const Tensor& k, const Tensor& v, const std::vector<int32_t>& kv_len,
                                 const std::vector<uint8_t>* key_valid, int nh, int nkv, int hd, double scale) {
  const int64_t tq = q.dim(0), tk = k.dim(0);
  const int64_t qs = int64_t{nh} * hd, kvs = int64_t{nkv} * hd;
  std::vector<double> out(static_cast<size_t>(tq * qs), 0.0);
  std::vector<double> p(static_cast<size_t>(tk));
  for (int h = 0; h < nh; ++h) {
    const int g = h / (nh / nkv);
    for (int64_t i = 0; i < tq; ++i) {
      double max = -std::numeric_limits<double>::infinity();
      bool any = false;
      for (int64_t j = 0; j < tk; ++j) {
        p[j] = std::numeric_limits<double>::quiet_NaN();
        if (j >= kv_len[i] || (key_valid != nullptr && (*key_valid)[j] == 0)) continue;
        double s = 0;
        for (int d = 0; d < hd; ++d) {
          s += static_cast<double>(q.data<float>()[i * qs + h * hd + d]) * k.data<float>()[j * kvs + g * hd + d];
        }
        p[j] = s * scale;
        max = std::max(max, p[j]);
        any = true;
      }
      if (!any) continue;
      double sum = 0;
      for (int64_t j = 0; j < tk; ++j) {
        if (!std::isnan(p[j])) sum += std::exp(p[j] - max);
      }
      for (int64_t j = 0; j < tk; ++j) {
        if (std::isnan(p[j])) continue;
        const double weight = std::exp(p[j] - max) / sum;
        for (int d = 0; d < hd; ++d) out[i * qs + h * hd + d] += weight * v.data<float>()[j * kvs + g * hd + d];
      }
    }
  }
  return out;
}

struct AttentionCase {
  HeadShape heads;
  int64_t tq;
  int64_t tk;
  std::vector<int32_t> kv_len;
  std::vector<uint8_t> key_valid;  // empty: undefined
  float sharpness = 1.0f;          // scale = sharpness / √HD
};

enum class Pi0Queries {
  kJoint,       // prefix and suffix queries (one joint pass)
  kSuffixOnly,  // suffix queries against [prefix cache | suffix] (a denoising step)
};

// The pi0 block mask (spec 2.3) with the suffix after the prefix: prefix rows see the prefix, the
// state row sees the prefix + itself, action rows see everything.
AttentionCase Pi0Case(HeadShape heads, int64_t prefix, int64_t horizon, Pi0Queries queries) {
  const bool joint = queries == Pi0Queries::kJoint;
  const int64_t s = 1 + horizon;
  AttentionCase c{heads, joint ? prefix + s : s, prefix + s, {}, {}, 1.0f};
  if (joint) c.kv_len.assign(static_cast<size_t>(prefix), static_cast<int32_t>(prefix));
  c.kv_len.push_back(static_cast<int32_t>(prefix + 1));
  for (int64_t i = 0; i < horizon; ++i) c.kv_len.push_back(static_cast<int32_t>(prefix + s));
  c.key_valid.assign(static_cast<size_t>(prefix + s), 1);
  c.key_valid[static_cast<size_t>(prefix - 1)] = 0;  // padding (masked text / camera) in the prefix
  c.key_valid[static_cast<size_t>(prefix - 2)] = 0;
  return c;
}

TEST_F(CpuBackendTest, AttentionMatchesReference) {
  std::vector<AttentionCase> cases;
  for (HeadShape hs : {HeadShape{8, 1, 256}, HeadShape{4, 2, 16}, HeadShape{2, 2, 72}, HeadShape{6, 3, 20}}) {
    cases.push_back(Pi0Case(hs, 7, 4, Pi0Queries::kJoint));
    cases.push_back(Pi0Case(hs, 20, 50, Pi0Queries::kSuffixOnly));
    // key_valid padding with every query seeing every key up to Tk.
    AttentionCase padded{hs, 3, 51, std::vector<int32_t>(3, 51), std::vector<uint8_t>(51), 1.0f};
    for (auto& kv : padded.key_valid) kv = static_cast<uint8_t>(rng_.NextU64() % 3 != 0);
    padded.key_valid[0] = 1;
    cases.push_back(padded);
    // No key_valid, ragged kv_len.
    AttentionCase ragged{hs, 67, 67, std::vector<int32_t>(67), {}, 1.0f};
    for (int64_t i = 0; i < 67; ++i) ragged.kv_len[i] = static_cast<int32_t>(1 + rng_.NextU64() % 67);
    cases.push_back(ragged);
  }
  // Large enough that the softmax rows run on several threads.
  cases.push_back(AttentionCase{{8, 1, 64}, 256, 300, std::vector<int32_t>(256, 300), {}, 1.0f});
  // Sharp scores (scale 40/√HD): exp overflows float unless the row maximum is subtracted.
  cases.push_back(Pi0Case(HeadShape{4, 2, 16}, 9, 3, Pi0Queries::kJoint));
  cases.back().sharpness = 40.0f;
  for (const AttentionCase& c : cases) {
    const HeadShape& hs = c.heads;
    SCOPED_TRACE(absl::StrCat("NH=", hs.nh, " NKV=", hs.nkv, " HD=", hs.hd, " Tq=", c.tq, " Tk=", c.tk,
                              " key_valid=", !c.key_valid.empty(), " sharpness=", c.sharpness));
    const int64_t qw = int64_t{hs.nh} * hs.hd, kvw = int64_t{hs.nkv} * hs.hd;
    Tensor q = Random({c.tq, qw});
    // K and V as the leading rows of bigger caches, as the model passes them.
    Tensor k_cache = Random({c.tk + 5, kvw});
    Tensor v_cache = Random({c.tk + 5, kvw});
    Tensor k = k_cache.Slice(0, c.tk), v = v_cache.Slice(0, c.tk);
    AttentionMask mask{I32(c.kv_len), c.key_valid.empty() ? Tensor() : U8(c.key_valid)};
    const float scale = c.sharpness / std::sqrt(static_cast<float>(hs.hd));
    const std::vector<double> ref =
        RefAttention(q, k, v, c.kv_len, c.key_valid.empty() ? nullptr : &c.key_valid, hs.nh, hs.nkv, hs.hd, scale);
    Guarded naive = Output({c.tq, qw});
    Guarded fused = Output({c.tq, qw});
    ASSERT_TRUE(backend_->Attention(q, k, v, mask, hs.nh, hs.nkv, hs.hd, scale, AttentionImpl::kNaive, naive.out).ok());
    ASSERT_TRUE(backend_->Attention(q, k, v, mask, hs.nh, hs.nkv, hs.hd, scale, AttentionImpl::kFused, fused.out).ok());
    ExpectClose(naive.out, ref);
    ExpectGuardsIntact(naive);
    ExpectGuardsIntact(fused);
    // Both implementations give the same bits.
    EXPECT_EQ(std::memcmp(naive.out.raw(), fused.out.raw(), naive.out.nbytes()), 0);
  }
}

TEST_F(CpuBackendTest, AttentionQueryWithNoVisibleKeyIsZero) {
  const int64_t tq = 4, tk = 6;
  Tensor q = Random({tq, 64}), k = Random({tk, 32}), v = Random({tk, 32});
  // Row 0: kv_len 0. Row 1: sees keys 0..1, both invalid. Rows 2, 3: see valid keys.
  const std::vector<int32_t> kv_len = {0, 2, 6, 4};
  const std::vector<uint8_t> key_valid = {0, 0, 1, 1, 0, 1};
  Guarded out = Output({tq, 64});
  ASSERT_TRUE(backend_
                  ->Attention(q, k, v, AttentionMask{I32(kv_len), U8(key_valid)}, 4, 2, 16, 0.25f,
                              AttentionImpl::kNaive, out.out)
                  .ok());
  for (int64_t i = 0; i < 2 * 64; ++i) ASSERT_EQ(out.out.data<float>()[i], 0.0f) << i;
  ExpectClose(out.out, RefAttention(q, k, v, kv_len, &key_valid, 4, 2, 16, 0.25));
  ExpectGuardsIntact(out);
  // No keys at all.
  Guarded empty = Output({2, 64});
  ASSERT_TRUE(backend_
                  ->Attention(Random({2, 64}), Random({0, 32}), Random({0, 32}), AttentionMask{I32({0, 0}), {}}, 4, 2,
                              16, 0.25f, AttentionImpl::kFused, empty.out)
                  .ok());
  for (int64_t i = 0; i < 2 * 64; ++i) ASSERT_EQ(empty.out.data<float>()[i], 0.0f) << i;
  ExpectGuardsIntact(empty);
}

// A query row's output depends only on its query and the keys it sees: a prefix attended alone
// equals the same rows of a joint prefix + suffix pass bit for bit, one row alone equals that row
// in a batch, and masked keys may hold anything (even NaN) without affecting the result.
TEST_F(CpuBackendTest, AttentionRowsDependOnlyOnTheirVisibleKeys) {
  for (HeadShape hs : {HeadShape{8, 1, 256}, HeadShape{4, 2, 16}, HeadShape{2, 2, 72}}) {
    SCOPED_TRACE(absl::StrCat("NH=", hs.nh, " NKV=", hs.nkv, " HD=", hs.hd));
    const int64_t prefix = 20, horizon = 10;
    const AttentionCase c = Pi0Case(hs, prefix, horizon, Pi0Queries::kJoint);
    const int64_t qw = int64_t{hs.nh} * hs.hd, kvw = int64_t{hs.nkv} * hs.hd;
    const float scale = 1.0f / std::sqrt(static_cast<float>(hs.hd));
    Tensor q = Random({c.tq, qw}), k = Random({c.tk, kvw}), v = Random({c.tk, kvw});
    const Tensor key_valid = U8(c.key_valid);
    Tensor joint = Alloc(DType::kF32, {c.tq, qw});
    ASSERT_TRUE(backend_
                    ->Attention(q, k, v, AttentionMask{I32(c.kv_len), key_valid}, hs.nh, hs.nkv, hs.hd, scale,
                                AttentionImpl::kNaive, joint)
                    .ok());
    // The prefix alone.
    Tensor alone = Alloc(DType::kF32, {prefix, qw});
    ASSERT_TRUE(backend_
                    ->Attention(q.Slice(0, prefix), k.Slice(0, prefix), v.Slice(0, prefix),
                                AttentionMask{I32(std::vector<int32_t>(prefix, prefix)), key_valid.Slice(0, prefix)},
                                hs.nh, hs.nkv, hs.hd, scale, AttentionImpl::kFused, alone)
                    .ok());
    EXPECT_EQ(std::memcmp(alone.raw(), joint.raw(), alone.nbytes()), 0);
    // One action row alone.
    const int64_t row = prefix + 3;
    Tensor one = Alloc(DType::kF32, {1, qw});
    ASSERT_TRUE(backend_
                    ->Attention(q.Slice(row, row + 1), k, v, AttentionMask{I32({c.kv_len[row]}), key_valid}, hs.nh,
                                hs.nkv, hs.hd, scale, AttentionImpl::kNaive, one)
                    .ok());
    EXPECT_EQ(std::memcmp(one.raw(), joint.Row(row).raw(), one.nbytes()), 0);
    // NaN in every masked key and value row changes nothing.
    for (int64_t j = 0; j < c.tk; ++j) {
      if (c.key_valid[j] != 0) continue;
      for (int64_t d = 0; d < kvw; ++d) {
        k.data<float>()[j * kvw + d] = std::numeric_limits<float>::quiet_NaN();
        v.data<float>()[j * kvw + d] = std::numeric_limits<float>::quiet_NaN();
      }
    }
    Tensor poisoned = Alloc(DType::kF32, {c.tq, qw});
    ASSERT_TRUE(backend_
                    ->Attention(q, k, v, AttentionMask{I32(c.kv_len), key_valid}, hs.nh, hs.nkv, hs.hd, scale,
                                AttentionImpl::kNaive, poisoned)
                    .ok());
    EXPECT_EQ(std::memcmp(poisoned.raw(), joint.raw(), joint.nbytes()), 0);
  }
}

TEST_F(CpuBackendTest, AttentionRejectsBadArguments) {
  Tensor q = Random({3, 64}), k = Random({5, 16}), v = Random({5, 16});
  Tensor out = Alloc(DType::kF32, {3, 64});
  const AttentionMask mask{I32({5, 5, 5}), {}};
  EXPECT_TRUE(backend_->Attention(q, k, v, mask, 4, 1, 16, 0.25f, AttentionImpl::kNaive, out).ok());
  ExpectInvalid(
      backend_->Attention(q, Random({5, 48}), Random({5, 48}), mask, 4, 3, 16, 0.25f, AttentionImpl::kNaive, out),
      {"Attention", "multiple"});
  ExpectInvalid(backend_->Attention(q, k, Random({4, 16}), mask, 4, 1, 16, 0.25f, AttentionImpl::kNaive, out),
                {"Attention", "v", "[4, 16]"});
  ExpectInvalid(
      backend_->Attention(q, k, v, AttentionMask{I32({5, 6, 5}), {}}, 4, 1, 16, 0.25f, AttentionImpl::kNaive, out),
      {"Attention", "kv_len[1]"});
  ExpectInvalid(
      backend_->Attention(q, k, v, AttentionMask{I32({5, 5}), {}}, 4, 1, 16, 0.25f, AttentionImpl::kNaive, out),
      {"Attention", "kv_len"});
  ExpectInvalid(backend_->Attention(q, k, v, AttentionMask{}, 4, 1, 16, 0.25f, AttentionImpl::kNaive, out),
                {"Attention", "kv_len", "undefined"});
  ExpectInvalid(backend_->Attention(q, k, v, AttentionMask{mask.kv_len, I32({1, 1, 1, 1, 1})}, 4, 1, 16, 0.25f,
                                    AttentionImpl::kNaive, out),
                {"Attention", "key_valid", "u8"});
  ExpectInvalid(backend_->Attention(q, k, v, mask, 4, 1, 16, 0.25f, AttentionImpl::kNaive, Alloc(DType::kF32, {3, 63})),
                {"Attention", "out"});
  ExpectInvalid(
      backend_->Attention(Alloc(DType::kBF16, {3, 64}), k, v, mask, 4, 1, 16, 0.25f, AttentionImpl::kNaive, out),
      {"Attention", "q", "bf16"});
}

// AttentionOfQkv is SplitQkvRope without positions, then each problem's Attention over its own rows
// (SigLIP's images of one layer): the same bits, and each problem sees only its own keys.
TEST_F(CpuBackendTest, AttentionOfQkvIsTheSplitThenEachProblemsAttention) {
  for (HeadShape hs : {HeadShape{2, 2, 72}, HeadShape{4, 2, 16}, HeadShape{3, 1, 20}}) {
    for (int64_t problems : {1, 3}) {
      SCOPED_TRACE(absl::StrCat("NH=", hs.nh, " NKV=", hs.nkv, " HD=", hs.hd, " problems=", problems));
      const int64_t t = 13, rows = problems * t;
      const int64_t qw = int64_t{hs.nh} * hs.hd, kvw = int64_t{hs.nkv} * hs.hd;
      const Tensor qkv = Random({rows, qw + 2 * kvw});
      std::vector<int32_t> kv_len(static_cast<size_t>(t));
      for (int32_t& l : kv_len) l = static_cast<int32_t>(rng_.NextU64() % (t + 1));
      std::vector<uint8_t> key_valid(static_cast<size_t>(t));
      for (uint8_t& v : key_valid) v = static_cast<uint8_t>(rng_.NextU64() % 4 != 0);
      const AttentionMask mask{I32(kv_len), U8(key_valid)};
      const float scale = 1.0f / std::sqrt(static_cast<float>(hs.hd));
      Guarded out = Output({rows, qw});
      const Tensor q = Alloc(DType::kF32, {rows, qw}), k = Alloc(DType::kF32, {rows, kvw}),
                   v = Alloc(DType::kF32, {rows, kvw});
      ASSERT_TRUE(backend_->AttentionOfQkv(qkv, problems, mask, hs.nh, hs.nkv, hs.hd, scale, AttentionImpl::kFused, q,
                                           k, v, out.out)
                      .ok());
      ExpectGuardsIntact(out);
      const Tensor q2 = Alloc(DType::kF32, {rows, qw}), k2 = Alloc(DType::kF32, {rows, kvw}),
                   v2 = Alloc(DType::kF32, {rows, kvw});
      ASSERT_TRUE(backend_->SplitQkvRope(qkv, Tensor(), hs.nh, hs.nkv, hs.hd, 0.0f, q2, k2, v2).ok());
      for (int64_t i = 0; i < problems; ++i) {
        const Tensor qi = q2.Slice(i * t, (i + 1) * t), ki = k2.Slice(i * t, (i + 1) * t),
                     vi = v2.Slice(i * t, (i + 1) * t);
        const Tensor alone = Alloc(DType::kF32, {t, qw});
        ASSERT_TRUE(
            backend_->Attention(qi, ki, vi, mask, hs.nh, hs.nkv, hs.hd, scale, AttentionImpl::kFused, alone).ok());
        EXPECT_EQ(std::memcmp(alone.raw(), out.out.Slice(i * t, (i + 1) * t).raw(), alone.nbytes()), 0)
            << "problem " << i;
        ExpectClose(alone, RefAttention(qi, ki, vi, kv_len, &key_valid, hs.nh, hs.nkv, hs.hd, scale));
      }
    }
  }
}

TEST_F(CpuBackendTest, AttentionOfQkvRejectsBadArguments) {
  const int64_t t = 5, qw = 32, kvw = 16;  // NH 2, NKV 1, HD 16
  const Tensor qkv = Random({2 * t, qw + 2 * kvw});
  const Tensor q = Alloc(DType::kF32, {2 * t, qw}), k = Alloc(DType::kF32, {2 * t, kvw}),
               v = Alloc(DType::kF32, {2 * t, kvw});
  Tensor out = Alloc(DType::kF32, {2 * t, qw});
  const AttentionMask mask{I32(std::vector<int32_t>(t, t)), {}};
  const auto run = [&](const Tensor& x, int64_t problems, const AttentionMask& m, int nkv, const Tensor& o) {
    return backend_->AttentionOfQkv(x, problems, m, 2, nkv, 16, 0.25f, AttentionImpl::kNaive, q, k, v, o);
  };
  EXPECT_TRUE(run(qkv, 2, mask, 1, out).ok());
  ExpectInvalid(run(qkv, 0, mask, 1, out), {"AttentionOfQkv", "problems"});
  ExpectInvalid(run(qkv, 3, mask, 1, out), {"AttentionOfQkv", "10 rows", "problems"});
  // No rows: at most one problem (a count that large would only size empty work).
  const Tensor none = Alloc(DType::kF32, {0, qw + 2 * kvw});
  const AttentionMask empty{Alloc(DType::kI32, {0}), {}};
  EXPECT_TRUE(backend_->AttentionOfQkv(none, 1, empty, 2, 1, 16, 0.25f, AttentionImpl::kNaive, q.Slice(0, 0),
                                       k.Slice(0, 0), v.Slice(0, 0), out.Slice(0, 0))
                  .ok());
  ExpectInvalid(backend_->AttentionOfQkv(none, int64_t{1} << 40, empty, 2, 1, 16, 0.25f, AttentionImpl::kNaive,
                                         q.Slice(0, 0), k.Slice(0, 0), v.Slice(0, 0), out.Slice(0, 0)),
                {"AttentionOfQkv", "0 rows", "problems"});
  ExpectInvalid(run(Random({2 * t, qw + kvw}), 2, mask, 1, out), {"AttentionOfQkv", "qkv"});
  ExpectInvalid(run(qkv, 2, mask, 1, Alloc(DType::kF32, {2 * t, qw + 1})), {"AttentionOfQkv", "out"});
  ExpectInvalid(run(qkv, 2, AttentionMask{I32(std::vector<int32_t>(2 * t, t)), {}}, 1, out),
                {"AttentionOfQkv", "each problem of 5 rows", "kv_len"});
  ExpectInvalid(run(qkv, 1, mask, 1, out), {"AttentionOfQkv", "each problem of 10 rows", "kv_len"});
  ExpectInvalid(backend_->AttentionOfQkv(qkv, 2, mask, 2, 1, 16, 0.25f, AttentionImpl::kNaive,
                                         Alloc(DType::kF32, {t, qw}), k, v, out),
                {"AttentionOfQkv", "q"});
}

// ---- vision: patch embedding and image preprocessing -------------------------------------------

TEST_F(CpuBackendTest, PatchEmbedMatchesDirectConvolution) {
  struct Case {
    int64_t n, s, p, d;
  };
  for (const Case& c : {Case{2, 28, 14, 17}, Case{1, 12, 4, 8}, Case{3, 6, 1, 5}, Case{1, 42, 14, 72}}) {
    SCOPED_TRACE(absl::StrCat("N=", c.n, " S=", c.s, " p=", c.p, " D=", c.d));
    const int64_t grid = c.s / c.p, tokens = grid * grid;
    Tensor images = Random({c.n, 3, c.s, c.s}, 0.5f);
    Tensor w = Random({c.d, 3, c.p, c.p}, 0.2f);
    Tensor b = Random({c.d});
    Tensor pos = Random({tokens, c.d});
    Guarded out = Output({c.n * tokens, c.d});
    ASSERT_TRUE(backend_->PatchEmbed(images, w, b, pos, out.out).ok());
    std::vector<double> ref(static_cast<size_t>(c.n * tokens * c.d));
    const float* img = images.data<float>();
    const float* wp = w.data<float>();
    for (int64_t n = 0; n < c.n; ++n) {
      for (int64_t gy = 0; gy < grid; ++gy) {
        for (int64_t gx = 0; gx < grid; ++gx) {
          const int64_t token = gy * grid + gx;
          for (int64_t d = 0; d < c.d; ++d) {
            double acc = static_cast<double>(b.data<float>()[d]) + pos.data<float>()[token * c.d + d];
            for (int64_t ch = 0; ch < 3; ++ch) {
              for (int64_t ky = 0; ky < c.p; ++ky) {
                for (int64_t kx = 0; kx < c.p; ++kx) {
                  acc += static_cast<double>(wp[((d * 3 + ch) * c.p + ky) * c.p + kx]) *
                         img[((n * 3 + ch) * c.s + gy * c.p + ky) * c.s + gx * c.p + kx];
                }
              }
            }
            ref[(n * tokens + token) * c.d + d] = acc;
          }
        }
      }
    }
    ExpectClose(out.out, ref);
    ExpectGuardsIntact(out);
  }
  Tensor images = Random({1, 3, 28, 28});
  ExpectInvalid(
      backend_->PatchEmbed(images, Random({8, 3, 5, 5}), Random({8}), Random({25, 8}), Alloc(DType::kF32, {25, 8})),
      {"PatchEmbed", "multiple"});
  ExpectInvalid(
      backend_->PatchEmbed(images, Random({8, 3, 14, 14}), Random({8}), Random({5, 8}), Alloc(DType::kF32, {4, 8})),
      {"PatchEmbed", "pos", "T=4"});
  ExpectInvalid(backend_->PatchEmbed(Random({1, 4, 28, 28}), Random({8, 3, 14, 14}), Random({8}), Random({4, 8}),
                                     Alloc(DType::kF32, {4, 8})),
                {"PatchEmbed", "images"});
}

// The documented algorithm (spec 5.2), in double, written independently of the kernel.
std::vector<double> RefResizeWithPad(const Tensor& rgb, int64_t size) {
  const int64_t h = rgb.dim(0), w = rgb.dim(1);
  const double ratio = std::max(static_cast<double>(w) / size, static_cast<double>(h) / size);
  const int64_t nh = std::max<int64_t>(1, static_cast<int64_t>(h / ratio));
  const int64_t nw = std::max<int64_t>(1, static_cast<int64_t>(w / ratio));
  const int64_t top = (size - nh) / 2, left = (size - nw) / 2;
  std::vector<double> out(static_cast<size_t>(3 * size * size), -1.0);
  const uint8_t* px = rgb.data<uint8_t>();
  const auto source = [](int64_t dst, int64_t in, int64_t out_len, int64_t* i0, int64_t* i1, double* frac) {
    double s = (dst + 0.5) * static_cast<double>(in) / static_cast<double>(out_len) - 0.5;
    s = std::min(std::max(s, 0.0), static_cast<double>(in - 1));
    *i0 = static_cast<int64_t>(std::floor(s));
    *i1 = std::min(*i0 + 1, in - 1);
    *frac = s - static_cast<double>(*i0);
  };
  for (int64_t y = 0; y < nh; ++y) {
    int64_t y0, y1;
    double fy;
    source(y, h, nh, &y0, &y1, &fy);
    for (int64_t x = 0; x < nw; ++x) {
      int64_t x0, x1;
      double fx;
      source(x, w, nw, &x0, &x1, &fx);
      for (int64_t c = 0; c < 3; ++c) {
        const auto at = [&](int64_t yy, int64_t xx) { return static_cast<double>(px[(yy * w + xx) * 3 + c]); };
        const double value =
            (1 - fy) * ((1 - fx) * at(y0, x0) + fx * at(y0, x1)) + fy * ((1 - fx) * at(y1, x0) + fx * at(y1, x1));
        out[(c * size + top + y) * size + left + x] = value / 255.0 * 2.0 - 1.0;
      }
    }
  }
  return out;
}

TEST_F(CpuBackendTest, ResizeWithPadIdentityIsExact) {
  for (int64_t s : {1, 8, 224}) {
    Tensor rgb = RandomU8({s, s, 3});
    Guarded out = Output({3, s, s});
    ASSERT_TRUE(backend_->ResizeWithPad(rgb, out.out).ok());
    for (int64_t c = 0; c < 3; ++c) {
      for (int64_t i = 0; i < s * s; ++i) {
        const float expected = static_cast<float>(rgb.data<uint8_t>()[i * 3 + c]) / 255.0f * 2.0f - 1.0f;
        ASSERT_EQ(out.out.data<float>()[c * s * s + i], expected) << "S=" << s << " c=" << c << " i=" << i;
      }
    }
    ExpectGuardsIntact(out);
  }
  // Only padding, no resampling (w == S, h < S): the copied rows are exact too.
  Tensor rgb = RandomU8({10, 16, 3});
  Tensor out = Alloc(DType::kF32, {3, 16, 16});
  ASSERT_TRUE(backend_->ResizeWithPad(rgb, out).ok());
  for (int64_t c = 0; c < 3; ++c) {
    for (int64_t y = 0; y < 10; ++y) {
      for (int64_t x = 0; x < 16; ++x) {
        const float expected = static_cast<float>(rgb.data<uint8_t>()[(y * 16 + x) * 3 + c]) / 255.0f * 2.0f - 1.0f;
        ASSERT_EQ(out.data<float>()[(c * 16 + 3 + y) * 16 + x], expected);
      }
    }
  }
}

TEST_F(CpuBackendTest, ResizeWithPadGeometry) {
  struct Case {
    int64_t h, w, s, new_h, new_w, top, left;
  };
  // Expected values from Python's ratio = max(w/S, h/S); int(dim/ratio); (S - new) // 2.
  for (const Case& c : {Case{30, 50, 16, 9, 16, 3, 0}, Case{50, 20, 16, 16, 6, 0, 5}, Case{5, 3, 16, 16, 9, 0, 3},
                        Case{480, 640, 224, 168, 224, 28, 0}, Case{7, 7, 3, 3, 3, 0, 0}}) {
    SCOPED_TRACE(absl::StrCat(c.h, "x", c.w, " -> ", c.s));
    const cpu::ResizePadGeometry g = cpu::ComputeResizePadGeometry(c.h, c.w, c.s);
    EXPECT_EQ(g.resized_h, c.new_h);
    EXPECT_EQ(g.resized_w, c.new_w);
    EXPECT_EQ(g.pad_top, c.top);
    EXPECT_EQ(g.pad_left, c.left);

    // Pixels in [1, 255] never map to −1, so exactly the padding is −1.
    Tensor rgb = RandomU8({c.h, c.w, 3}, 1, 255);
    Guarded out = Output({3, c.s, c.s});
    ASSERT_TRUE(backend_->ResizeWithPad(rgb, out.out).ok());
    for (int64_t ch = 0; ch < 3; ++ch) {
      for (int64_t y = 0; y < c.s; ++y) {
        for (int64_t x = 0; x < c.s; ++x) {
          const bool inside = y >= c.top && y < c.top + c.new_h && x >= c.left && x < c.left + c.new_w;
          const float v = out.out.data<float>()[(ch * c.s + y) * c.s + x];
          if (inside) {
            ASSERT_GT(v, -1.0f) << "c=" << ch << " y=" << y << " x=" << x;
          } else {
            ASSERT_EQ(v, -1.0f) << "c=" << ch << " y=" << y << " x=" << x;
          }
        }
      }
    }
    ExpectClose(out.out, RefResizeWithPad(rgb, c.s));
    ExpectGuardsIntact(out);
  }
}

TEST_F(CpuBackendTest, ResizeWithPadMatchesReference) {
  struct Case {
    int64_t h, w, s;
  };
  // Downscales, upscales (ratio < 1), mixed aspect ratios, and an elongated image whose short side
  // would round to 0 (kept at one row).
  for (const Case& c : {Case{30, 50, 16}, Case{50, 20, 16}, Case{5, 3, 16}, Case{3, 2, 224}, Case{97, 61, 32},
                        Case{480, 640, 224}, Case{1, 1000, 224}, Case{2, 2, 7}}) {
    SCOPED_TRACE(absl::StrCat(c.h, "x", c.w, " -> ", c.s));
    Tensor rgb = RandomU8({c.h, c.w, 3});
    Guarded out = Output({3, c.s, c.s});
    ASSERT_TRUE(backend_->ResizeWithPad(rgb, out.out).ok());
    ExpectClose(out.out, RefResizeWithPad(rgb, c.s));
    ExpectGuardsIntact(out);
  }
}

TEST_F(CpuBackendTest, ResizeWithPadRejectsBadArguments) {
  Tensor out = Alloc(DType::kF32, {3, 16, 16});
  ExpectInvalid(backend_->ResizeWithPad(Alloc(DType::kU8, {0, 5, 3}), out), {"ResizeWithPad", "rgb"});
  ExpectInvalid(backend_->ResizeWithPad(Alloc(DType::kU8, {5, 0, 3}), out), {"ResizeWithPad", "rgb"});
  ExpectInvalid(backend_->ResizeWithPad(Alloc(DType::kU8, {5, 5, 4}), out), {"ResizeWithPad", "rgb", "[5, 5, 4]"});
  ExpectInvalid(backend_->ResizeWithPad(Alloc(DType::kU8, {5, 15}), out), {"ResizeWithPad", "rgb"});
  ExpectInvalid(backend_->ResizeWithPad(Alloc(DType::kF32, {5, 5, 3}), out), {"ResizeWithPad", "rgb", "u8"});
  ExpectInvalid(backend_->ResizeWithPad(RandomU8({5, 5, 3}), Alloc(DType::kF32, {3, 16, 15})),
                {"ResizeWithPad", "out"});
  ExpectInvalid(backend_->ResizeWithPad(RandomU8({5, 5, 3}), Alloc(DType::kBF16, {3, 16, 16})),
                {"ResizeWithPad", "out", "bf16"});
}

// ---- flow matching -----------------------------------------------------------------------------

TEST_F(CpuBackendTest, TimeEmbeddingMatchesSpec) {
  constexpr float kMin = 4e-3f, kMax = 4.0f;
  for (int64_t dim : {2, 16, 1024}) {
    SCOPED_TRACE(absl::StrCat("dim=", dim));
    std::vector<float> t = {1.0f, 0.899999976f, 0.35f, 0.099999927f, rng_.Uniform()};
    Tensor times = Alloc(DType::kF32, {static_cast<int64_t>(t.size())});
    std::memcpy(times.raw(), t.data(), t.size() * sizeof(float));
    Guarded out = Output({static_cast<int64_t>(t.size()), dim});
    ASSERT_TRUE(backend_->TimeEmbedding(times, kMin, kMax, out.out).ok());
    const int64_t half = dim / 2;
    std::vector<double> ref(static_cast<size_t>(t.size() * dim));
    for (size_t r = 0; r < t.size(); ++r) {
      for (int64_t i = 0; i < half; ++i) {
        const double fraction = half == 1 ? 0.0 : static_cast<double>(i) / (half - 1);  // linspace(0, 1, half)
        const double period = static_cast<double>(kMin) * std::pow(static_cast<double>(kMax) / kMin, fraction);
        const double theta = 2.0 * std::numbers::pi * t[r] / period;
        ref[r * dim + i] = std::sin(theta);
        ref[r * dim + half + i] = std::cos(theta);
      }
    }
    ExpectClose(out.out, ref);
    ExpectGuardsIntact(out);
  }
  // t = 0: the sin half is 0, the cos half 1, exactly.
  Tensor zero = Alloc(DType::kF32, {1});
  Tensor out = Alloc(DType::kF32, {1, 64});
  ASSERT_TRUE(backend_->TimeEmbedding(zero, kMin, kMax, out).ok());
  for (int i = 0; i < 32; ++i) {
    EXPECT_EQ(out.data<float>()[i], 0.0f);
    EXPECT_EQ(out.data<float>()[32 + i], 1.0f);
  }
  ExpectInvalid(backend_->TimeEmbedding(zero, kMin, kMax, Alloc(DType::kF32, {1, 63})), {"TimeEmbedding", "out"});
  ExpectInvalid(backend_->TimeEmbedding(zero, kMin, kMax, Alloc(DType::kF32, {2, 64})), {"TimeEmbedding", "out"});
  ExpectInvalid(backend_->TimeEmbedding(zero, 0.0f, kMax, out), {"TimeEmbedding", "period"});
}

TEST_F(CpuBackendTest, EulerUpdateMatchesReference) {
  for (const Shape& shape : {Shape{50, 32}, Shape{1, 7}, Shape{10, 32}}) {
    Guarded x = RandomOutput(shape);
    Tensor v = Random(shape);
    const std::vector<double> x0 = Values(x.out);
    constexpr float kDt = -0.1f;
    ASSERT_TRUE(backend_->EulerUpdate(x.out, v, kDt).ok());
    std::vector<double> ref(x0.size());
    for (size_t i = 0; i < ref.size(); ++i) ref[i] = x0[i] + static_cast<double>(kDt) * v.data<float>()[i];
    ExpectClose(x.out, ref, 1e-6);
    ExpectGuardsIntact(x);
  }
  ExpectInvalid(backend_->EulerUpdate(Random({50, 32}), Random({50, 31}), -0.1f), {"EulerUpdate", "v"});
  ExpectInvalid(backend_->EulerUpdate(Random({50, 32}), Alloc(DType::kBF16, {50, 32}), -0.1f),
                {"EulerUpdate", "v", "bf16"});
}

// Every float op names itself and the offending argument when handed a non-F32 activation.
TEST_F(CpuBackendTest, FloatOpsRejectOtherDtypes) {
  Tensor bf = Alloc(DType::kBF16, {4, 8});
  Tensor f = Random({4, 8});
  Tensor w = Random({8});
  ExpectInvalid(backend_->LayerNorm(bf, w, w, 1e-6f, f), {"LayerNorm", "x", "bf16"});
  ExpectInvalid(backend_->Add(f, bf, f), {"Add", "b", "bf16"});
  ExpectInvalid(backend_->GeluTanhGate(bf, Random({4, 4})), {"GeluTanhGate", "gate_up", "bf16"});
  ExpectInvalid(backend_->Activation(f, GemmEpilogue::kSilu, bf), {"Activation", "out", "bf16"});
  ExpectInvalid(backend_->Softmax(bf, f), {"Softmax", "x", "bf16"});
  ExpectInvalid(backend_->SplitQkvRope(Alloc(DType::kF16, {4, 48}), Tensor(), 1, 1, 16, 1e4f, Random({4, 16}),
                                       Random({4, 16}), Random({4, 16})),
                {"SplitQkvRope", "qkv", "f16"});
  ExpectInvalid(backend_->TimeEmbedding(Alloc(DType::kBF16, {2}), 4e-3f, 4.0f, Random({2, 8})),
                {"TimeEmbedding", "times", "bf16"});
  ExpectInvalid(backend_->PatchEmbed(Alloc(DType::kBF16, {1, 3, 4, 4}), Random({2, 3, 2, 2}), Random({2}),
                                     Random({4, 2}), Random({4, 2})),
                {"PatchEmbed", "images", "bf16"});
  ExpectInvalid(backend_->EulerUpdate(Alloc(DType::kF16, {4, 8}), f, 0.1f), {"EulerUpdate", "x", "f16"});
}

}  // namespace
}  // namespace blurr
