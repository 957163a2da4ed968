// Tests of the CUDA backend's ops against the CPU reference backend, in F32 (relative L2 <= 1e-5)
// and BF16 (<= 1e-2 against the CPU run on the bf16-rounded inputs), on fresh random inputs at
// awkward sizes. Outputs are poisoned (NaN bytes) and guarded on both sides (gpu_test_util.h), so
// an element left unwritten or a byte written outside an output fails. Also: copies and dtype
// conversion, memory accounting, graph capture and replay, the capture restrictions, argument
// errors, and sticky CUDA errors. Attention has its own file (cuda_attention_test.cc).
//
// Every test skips when no CUDA device is present.
#include "engine/backend/cuda/cuda_backend.h"
#include "engine/backend/cuda/lt_gemm.h"
#include "engine/backend/cuda/kernels/kernels.h"

#include <cuda_runtime.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <tuple>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/backend/cpu/cpu_backend.h"
#include "engine/core/dtype.h"
#include "engine/core/random.h"
#include "engine/core/status.h"
#include "engine/core/tensor.h"
#include "gpu_test_util.h"

namespace blurr {
namespace {

using ::testing::HasSubstr;
using cuda_internal::LtGemm;
using gpu_test::AsStored;
using gpu_test::Download;
using gpu_test::Guarded;
using gpu_test::HostF32;
using gpu_test::HostValues;
using gpu_test::MakeGuarded;
using gpu_test::MakeGuardedWith;
using gpu_test::RandomValues;
using gpu_test::ReadChecked;
using gpu_test::ScopedEnv;
using gpu_test::RelL2;
using gpu_test::RelL2Scaled;
using gpu_test::Upload;
using gpu_test::UploadRaw;

uint64_t TestSeed() {
  const ::testing::UnitTest* unit = ::testing::UnitTest::GetInstance();
  const std::string name = absl::StrCat(unit->current_test_info()->test_suite_name(), ".",
                                        unit->current_test_info()->name());
  return DeriveSeed(static_cast<uint64_t>(unit->random_seed()) + 17, name.data(), name.size());
}

class CudaOpTest : public ::testing::TestWithParam<DType> {
 protected:
  void SetUp() override {
    BLURR_SKIP_WITHOUT_CUDA();
    auto cuda = CreateCudaBackend(0, GetParam());
    ASSERT_TRUE(cuda.ok()) << cuda.status();
    cuda_ = *std::move(cuda);
    cpu_ = CreateCpuBackend().value();
    rng_ = std::make_unique<Rng>(TestSeed());
  }

  DType dt() const { return GetParam(); }
  double Tol() const { return dt() == DType::kF32 ? 1e-5 : 1e-2; }

  // Random values exactly representable in the activation dtype.
  std::vector<float> Rand(size_t n, float stddev = 1.0f, float mean = 0.0f) {
    return AsStored(RandomValues(*rng_, n, stddev, mean), dt());
  }
  // Random f32 values (inputs that stay f32 whatever the activation dtype).
  std::vector<float> RandF32(size_t n, float stddev = 1.0f, float mean = 0.0f) {
    return RandomValues(*rng_, n, stddev, mean);
  }
  Tensor Dev(const Shape& shape, const std::vector<float>& values) { return Upload(*cuda_, dt(), shape, values); }
  Tensor DevF32(const Shape& shape, const std::vector<float>& values) {
    return Upload(*cuda_, DType::kF32, shape, values);
  }
  Guarded Out(const Shape& shape) { return MakeGuarded(*cuda_, dt(), shape); }

  // A K/V cache of t + 3 rows of `width` written at rows [2, 2 + t): those rows match `ref`, the
  // rows around them are still the poison, the guards intact.
  void ExpectCacheRows(const Guarded& cache, const Tensor& ref, int64_t t, int64_t width, const std::string& what) {
    const std::vector<float> all = Download(*cuda_, cache.view);
    for (int64_t i = 0; i < width * 2; ++i) ASSERT_TRUE(std::isnan(all[i])) << what << ": row before written";
    for (int64_t i = (t + 2) * width; i < (t + 3) * width; ++i) {
      ASSERT_TRUE(std::isnan(all[i])) << what << ": row after written";
    }
    const std::vector<float> rows(all.begin() + 2 * width, all.begin() + (t + 2) * width);
    EXPECT_LE(RelL2(rows, HostValues(ref)), Tol()) << what;
    EXPECT_EQ(gpu_test::DamagedGuardBytes(*cuda_, cache), 0u) << what;
  }

  std::unique_ptr<Backend> cuda_;
  std::unique_ptr<Backend> cpu_;
  std::unique_ptr<Rng> rng_;
};

std::string ParamName(const ::testing::TestParamInfo<DType>& info) { return std::string(DTypeName(info.param)); }

INSTANTIATE_TEST_SUITE_P(Dtypes, CudaOpTest, ::testing::Values(DType::kF32, DType::kBF16), ParamName);

const char* EpilogueName(GemmEpilogue e) {
  switch (e) {
    case GemmEpilogue::kNone: return "none";
    case GemmEpilogue::kGeluTanh: return "gelu";
    case GemmEpilogue::kSilu: return "silu";
    case GemmEpilogue::kGeluTanhGate: return "gelu-gate";
  }
  return "?";
}

// ---- backend basics ----------------------------------------------------------------------------

TEST_P(CudaOpTest, NameDeviceAndDtype) {
  EXPECT_THAT(cuda_->Name(), ::testing::StartsWith("cuda:0 ("));
  EXPECT_THAT(cuda_->Name(), ::testing::EndsWith(")"));
  EXPECT_EQ(cuda_->device(), Device::Cuda(0));
  EXPECT_EQ(cuda_->activation_dtype(), dt());
  EXPECT_TRUE(cuda_->SupportsGraphs());
  const auto info = GetCudaBackendInfo(*cuda_);
  ASSERT_TRUE(info.ok()) << info.status();
  EXPECT_GT(info->multiprocessors, 0);
  EXPECT_GE(info->workspace_bytes, size_t{32} << 20);
  EXPECT_FALSE(GetCudaBackendInfo(*cpu_).ok());
}

TEST(CudaBackendCreateTest, RejectsBadDtypesAndIndices) {
  BLURR_SKIP_WITHOUT_CUDA();
  for (DType bad : {DType::kF16, DType::kI32, DType::kU8}) {
    auto b = CreateCudaBackend(0, bad);
    ASSERT_FALSE(b.ok());
    EXPECT_EQ(b.status().code(), absl::StatusCode::kInvalidArgument) << b.status();
  }
  for (int bad : {-1, 4096}) {
    auto b = CreateCudaBackend(bad, DType::kF32);
    ASSERT_FALSE(b.ok());
    EXPECT_EQ(b.status().code(), absl::StatusCode::kInvalidArgument) << b.status();
  }
  // The factory's call stays valid (bf16 by default).
  auto b = CreateCudaBackend(0);
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_EQ((*b)->activation_dtype(), DType::kBF16);
}

TEST_P(CudaOpTest, MemoryStatsCountExactBytesAndAllocationsAreZeroed) {
  const BackendMemoryStats before = cuda_->MemoryStats();
  Tensor a = cuda_->Allocate(DType::kF32, {1000}).value();
  Tensor b = cuda_->Allocate(DType::kBF16, {3, 5}).value();
  BackendMemoryStats now = cuda_->MemoryStats();
  EXPECT_EQ(now.current_bytes, before.current_bytes + 4000 + 30);
  EXPECT_GE(now.peak_bytes, now.current_bytes);
  const size_t peak = now.peak_bytes;
  for (float v : Download(*cuda_, a)) ASSERT_EQ(v, 0.0f);
  for (float v : Download(*cuda_, b)) ASSERT_EQ(v, 0.0f);
  a = Tensor();
  now = cuda_->MemoryStats();
  EXPECT_EQ(now.current_bytes, before.current_bytes + 30);
  EXPECT_EQ(now.peak_bytes, peak);
  Tensor empty = cuda_->Allocate(DType::kF32, {0, 7}).value();
  EXPECT_EQ(cuda_->MemoryStats().current_bytes, before.current_bytes + 30);
  b = Tensor();
  EXPECT_EQ(cuda_->MemoryStats().current_bytes, before.current_bytes);
  // Many small allocations in a row (the pool keeps freed blocks).
  for (int i = 0; i < 1000; ++i) {
    auto t = cuda_->Allocate(DType::kU8, {224, 224, 3});
    ASSERT_TRUE(t.ok()) << t.status();
  }
  EXPECT_EQ(cuda_->MemoryStats().current_bytes, before.current_bytes);
  ASSERT_TRUE(cuda_->Synchronize().ok());
}

TEST_P(CudaOpTest, StorageMayOutliveTheBackend) {
  {
    const Tensor t = Dev({4, 4}, Rand(16));
    ASSERT_TRUE(cuda_->Synchronize().ok());
    cuda_.reset();
  }  // t frees its block through the device context its storage keeps alive
  SUCCEED();
}

TEST_P(CudaOpTest, CopiesConvertBetweenDtypes) {
  const std::vector<float> values = RandF32(37 * 3, 3.0f);
  for (DType host_dtype : {DType::kF32, DType::kBF16, DType::kF16}) {
    Tensor host = Tensor::Host(host_dtype, {37, 3}).value();
    ConvertFromFloat(values.data(), host_dtype, host.raw(), values.size());
    std::vector<float> host_as_f32(values.size());
    ConvertToFloat(host_dtype, host.raw(), host_as_f32.data(), values.size());
    for (DType dev_dtype : {DType::kF32, DType::kBF16}) {
      SCOPED_TRACE(absl::StrCat(DTypeName(host_dtype), " -> ", DTypeName(dev_dtype)));
      Tensor dev = cuda_->Allocate(dev_dtype, {37, 3}).value();
      ASSERT_TRUE(cuda_->CopyFromHost(host, dev).ok());
      // What the device should hold: the host values rounded once to the device dtype.
      const std::vector<float> expected = dev_dtype == DType::kBF16 ? gpu_test::RoundBf16(host_as_f32) : host_as_f32;
      EXPECT_EQ(Download(*cuda_, dev), expected);
      // Back into a host tensor of another dtype.
      Tensor back = Tensor::Host(DType::kBF16, {37, 3}).value();
      ASSERT_TRUE(cuda_->CopyToHost(dev, back).ok());
      std::vector<float> back_f32(values.size());
      ConvertToFloat(DType::kBF16, back.raw(), back_f32.data(), values.size());
      EXPECT_EQ(back_f32, gpu_test::RoundBf16(expected));
      // Device to device.
      Tensor copy = cuda_->Allocate(dev_dtype, {37, 3}).value();
      ASSERT_TRUE(cuda_->Copy(dev, copy).ok());
      EXPECT_EQ(Download(*cuda_, copy), expected);
    }
  }
}

TEST_P(CudaOpTest, IntegerCopiesAndRawBytes) {
  std::vector<int32_t> ids(101);
  for (size_t i = 0; i < ids.size(); ++i) ids[i] = static_cast<int32_t>(rng_->NextU64() % 100000) - 50000;
  Tensor host = Tensor::Host(DType::kI32, {101}).value();
  std::memcpy(host.raw(), ids.data(), ids.size() * 4);
  Tensor dev = cuda_->Allocate(DType::kI32, {101}).value();
  ASSERT_TRUE(cuda_->CopyFromHost(host, dev).ok());
  Tensor back = Tensor::Host(DType::kI32, {101}).value();
  ASSERT_TRUE(cuda_->CopyToHost(dev, back).ok());
  EXPECT_EQ(std::memcmp(back.raw(), ids.data(), ids.size() * 4), 0);
  Tensor raw = UploadRaw(*cuda_, DType::kI32, {101}, ids);
  Tensor back2 = Tensor::Host(DType::kI32, {101}).value();
  ASSERT_TRUE(cuda_->CopyToHost(raw, back2).ok());
  EXPECT_EQ(std::memcmp(back2.raw(), ids.data(), ids.size() * 4), 0);
  // Integers do not convert.
  Tensor f = cuda_->Allocate(DType::kF32, {101}).value();
  EXPECT_EQ(cuda_->CopyFromHost(host, f).code(), absl::StatusCode::kInvalidArgument);
}

TEST_P(CudaOpTest, PinnedHostSourcesAreConsumedBeforeReturn) {
  constexpr size_t kN = 1 << 20;
  float* pinned = nullptr;
  ASSERT_EQ(cudaMallocHost(&pinned, kN * sizeof(float)), cudaSuccess);
  const std::vector<float> values = RandF32(kN);
  std::memcpy(pinned, values.data(), kN * sizeof(float));
  Tensor dev = cuda_->Allocate(DType::kF32, {static_cast<int64_t>(kN)}).value();
  ASSERT_TRUE(cuda_->CopyBytesFromHost(pinned, dev).ok());
  std::fill(pinned, pinned + kN, -7.0f);  // the caller may reuse its buffer on return
  EXPECT_EQ(Download(*cuda_, dev), values);
  ASSERT_EQ(cudaFreeHost(pinned), cudaSuccess);
}

// Pageable sources go through the backend's pinned staging ring asynchronously: the caller may
// overwrite its buffer on return, and many copies of mixed sizes (wrapping the 8 MiB ring several
// times, more copies than the ring has events) all land intact.
TEST_P(CudaOpTest, StagedCopiesSurviveReuseOfTheSourceAndRingWraps) {
  const size_t sizes[] = {4, 1000, 150528, 3 << 20, 77, 1 << 20, 4 << 20, 12345};
  std::vector<Tensor> dsts;
  std::vector<std::vector<uint8_t>> expected;
  std::vector<uint8_t> src;
  for (int round = 0; round < 30; ++round) {
    for (size_t n : sizes) {
      src.resize(n);
      for (size_t i = 0; i < n; ++i) src[i] = static_cast<uint8_t>(rng_->NextU64());
      Tensor dst = cuda_->Allocate(DType::kU8, {static_cast<int64_t>(n)}).value();
      ASSERT_TRUE(cuda_->CopyBytesFromHost(src.data(), dst).ok());
      expected.push_back(src);
      std::fill(src.begin(), src.end(), uint8_t{0xA5});  // the source is free on return
      if (round % 10 == 0 || n < 100000) {
        dsts.push_back(dst);
      } else {
        dsts.push_back(Tensor());
        expected.back().clear();
      }
    }
  }
  for (size_t i = 0; i < dsts.size(); ++i) {
    if (!dsts[i].defined()) continue;
    Tensor back = Tensor::Host(DType::kU8, dsts[i].shape()).value();
    ASSERT_TRUE(cuda_->CopyToHost(dsts[i], back).ok());
    ASSERT_EQ(std::memcmp(back.raw(), expected[i].data(), expected[i].size()), 0) << "copy " << i;
  }
}

TEST_P(CudaOpTest, CopyErrors) {
  Tensor dev = Dev({4, 3}, Rand(12));
  Tensor host = HostF32({4, 3}, RandF32(12));
  EXPECT_EQ(cuda_->CopyFromHost(host, cuda_->Allocate(dt(), {3, 4}).value()).code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(cuda_->CopyFromHost(dev, dev).code(), absl::StatusCode::kInvalidArgument);  // not a host tensor
  EXPECT_EQ(cuda_->CopyToHost(host, host).code(), absl::StatusCode::kInvalidArgument);  // not a device tensor
  EXPECT_EQ(cuda_->CopyBytesFromHost(nullptr, dev).code(), absl::StatusCode::kInvalidArgument);
  const DType other = dt() == DType::kF32 ? DType::kBF16 : DType::kF32;
  EXPECT_EQ(cuda_->Copy(dev, cuda_->Allocate(other, {4, 3}).value()).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(cuda_->Copy(dev, cuda_->Allocate(dt(), {12}).value()).code(), absl::StatusCode::kInvalidArgument);
}

// CopyMany runs its copies as one kernel per 64: 150 regions of every alignment (odd sizes and
// offsets take the byte path, multiples of 16 the word path) land exactly, the bytes between them
// are untouched, and a captured batch replays with the sources' new contents.
TEST_P(CudaOpTest, CopyManyEqualsOneCopyEachAndReplays) {
  constexpr int64_t kBlock = 1 << 20;
  std::vector<uint8_t> src_bytes(kBlock), dst_bytes(kBlock, 0xA5);
  for (uint8_t& b : src_bytes) b = static_cast<uint8_t>(rng_->NextU64());
  Tensor src = UploadRaw(*cuda_, DType::kU8, {kBlock}, src_bytes);
  Tensor dst = UploadRaw(*cuda_, DType::kU8, {kBlock}, dst_bytes);
  std::vector<Backend::CopyPair> copies;
  std::vector<uint8_t> expected = dst_bytes;
  int64_t at = 0;
  for (int i = 0; i < 150; ++i) {
    const bool aligned = i % 3 != 0;
    const int64_t bytes = i == 7 ? 0 : aligned ? 16 * static_cast<int64_t>(1 + rng_->NextU64() % 300)
                                               : static_cast<int64_t>(1 + rng_->NextU64() % 3000);
    const int64_t from = aligned ? 16 * static_cast<int64_t>(rng_->NextU64() % ((kBlock - bytes) / 16))
                                 : static_cast<int64_t>(rng_->NextU64() % (kBlock - bytes));
    at = aligned ? (at + 15) / 16 * 16 : at + 1;  // the unaligned ones start off a 16-byte boundary
    ASSERT_LE(at + bytes, kBlock);
    copies.push_back({src.Slice(from, from + bytes), dst.Slice(at, at + bytes)});
    std::copy_n(src_bytes.begin() + from, bytes, expected.begin() + at);
    at += bytes + 5;
  }
  ASSERT_TRUE(cuda_->CopyMany(copies).ok());
  Tensor back = Tensor::Host(DType::kU8, {kBlock}).value();
  ASSERT_TRUE(cuda_->CopyToHost(dst, back).ok());
  EXPECT_EQ(std::memcmp(back.raw(), expected.data(), kBlock), 0);

  // Typed rows (the instruction K/V's layout): a captured batch reads the sources at replay.
  Tensor k = Dev({6, 64}, Rand(6 * 64));
  Tensor v = Dev({6, 64}, Rand(6 * 64));
  Tensor cache = cuda_->Allocate(dt(), {20, 64}).value();
  ASSERT_TRUE(cuda_->BeginCapture().ok());
  const absl::Status captured = cuda_->CopyMany({{k, cache.Slice(1, 7)}, {v, cache.Slice(9, 15)}});
  auto graph = cuda_->EndCapture();
  ASSERT_TRUE(captured.ok()) << captured;
  ASSERT_TRUE(graph.ok()) << graph.status();
  const std::vector<float> k2 = Rand(6 * 64), v2 = Rand(6 * 64);
  ASSERT_TRUE(cuda_->CopyFromHost(HostF32({6, 64}, k2), k).ok());
  ASSERT_TRUE(cuda_->CopyFromHost(HostF32({6, 64}, v2), v).ok());
  ASSERT_TRUE(cuda_->Replay(**graph).ok());
  EXPECT_EQ(Download(*cuda_, cache.Slice(1, 7)), k2);
  EXPECT_EQ(Download(*cuda_, cache.Slice(9, 15)), v2);
  EXPECT_EQ(Download(*cuda_, cache.Slice(7, 9)), std::vector<float>(2 * 64, 0.0f));

  const DType other = dt() == DType::kF32 ? DType::kBF16 : DType::kF32;
  EXPECT_EQ(cuda_->CopyMany({{k, cuda_->Allocate(other, {6, 64}).value()}}).code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(cuda_->CopyMany({{k, cache.Slice(0, 6)}, {v, cache.Slice(5, 11)}}).code(),
            absl::StatusCode::kInvalidArgument);
}

// ---- GEMM ------------------------------------------------------------------------------------

struct GemmShape {
  int64_t m, n, k;
};

TEST_P(CudaOpTest, GemmMatchesTheReferenceForEveryEpilogueAndOutputMode) {
  const GemmShape shapes[] = {{1, 1, 1},      {3, 5, 7},       {17, 33, 65},   {50, 32, 1024},
                              {64, 96, 48},   {129, 257, 100}, {51, 1024, 2048}, {257, 1152, 1152}};
  for (const GemmShape& s : shapes) {
    const std::vector<float> x = Rand(s.m * s.k);
    const std::vector<float> w = Rand(s.n * s.k, 1.0f / std::sqrt(static_cast<float>(s.k)));
    const std::vector<float> b = Rand(s.n, 0.5f);
    const std::vector<float> y0 = Rand(s.m * s.n);
    const Tensor dx = Dev({s.m, s.k}, x), dw = Dev({s.n, s.k}, w), db = Dev({s.n}, b);
    for (GemmOutput output : {GemmOutput::kOverwrite, GemmOutput::kAccumulate}) {
      for (GemmEpilogue epilogue : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanh, GemmEpilogue::kSilu}) {
        if (output == GemmOutput::kAccumulate && epilogue != GemmEpilogue::kNone) continue;
        for (bool with_bias : {false, true}) {
          const std::string what = absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " ", EpilogueName(epilogue),
                                                with_bias ? " +bias" : "",
                                                output == GemmOutput::kAccumulate ? " accumulate" : "");
          const bool acc = output == GemmOutput::kAccumulate;
          Tensor ref = HostF32({s.m, s.n}, acc ? y0 : std::vector<float>(s.m * s.n, 0.0f));
          ASSERT_TRUE(cpu_->Gemm(HostF32({s.m, s.k}, x), HostF32({s.n, s.k}, w),
                                 with_bias ? HostF32({s.n}, b) : Tensor(), epilogue, output, ref)
                          .ok());
          // The pre-activation, the scale of an activation's error (RelL2Scaled).
          Tensor pre = HostF32({s.m, s.n}, acc ? y0 : std::vector<float>(s.m * s.n, 0.0f));
          ASSERT_TRUE(cpu_->Gemm(HostF32({s.m, s.k}, x), HostF32({s.n, s.k}, w),
                                 with_bias ? HostF32({s.n}, b) : Tensor(), GemmEpilogue::kNone, output, pre)
                          .ok());
          Guarded y = acc ? MakeGuardedWith(*cuda_, dt(), {s.m, s.n}, y0) : Out({s.m, s.n});
          const absl::Status st = cuda_->Gemm(dx, dw, with_bias ? db : Tensor(), epilogue, output, y.view);
          ASSERT_TRUE(st.ok()) << what << ": " << st;
          EXPECT_LE(RelL2Scaled(ReadChecked(*cuda_, y, what), HostValues(ref), HostValues(pre)), Tol()) << what;
        }
      }
    }
  }
}

TEST_P(CudaOpTest, GemmWithEmptyInnerDimension) {
  const std::vector<float> b = Rand(5);
  for (GemmEpilogue epilogue : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanh}) {
    Tensor ref = HostF32({4, 5}, std::vector<float>(20, 0.0f));
    ASSERT_TRUE(cpu_->Gemm(HostF32({4, 0}, {}), HostF32({5, 0}, {}), HostF32({5}, b), epilogue,
                           GemmOutput::kOverwrite, ref)
                    .ok());
    Guarded y = Out({4, 5});
    ASSERT_TRUE(cuda_->Gemm(cuda_->Allocate(dt(), {4, 0}).value(), cuda_->Allocate(dt(), {5, 0}).value(),
                            Dev({5}, b), epilogue, GemmOutput::kOverwrite, y.view)
                    .ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, y, "K=0"), HostValues(ref)), Tol());
  }
}

// x and y of a GEMM may be f32 whatever the activation dtype (state / x_t in, v_t out), and so may
// a bias; the result must match the reference either way.
TEST_P(CudaOpTest, GemmMixedDtypes) {
  const int64_t m = 50, n = 64;
  for (int64_t k : {32, 128}) {
    for (bool x_f32 : {false, true}) {
      for (bool y_f32 : {false, true}) {
        for (bool bias_f32 : {false, true}) {
          const std::string what = absl::StrCat("K=", k, " x ", x_f32 ? "f32" : "act", ", y ", y_f32 ? "f32" : "act",
                                                ", bias ", bias_f32 ? "f32" : "act");
          const std::vector<float> x = x_f32 ? RandF32(m * k) : Rand(m * k);
          const std::vector<float> w = Rand(n * k, 0.2f);
          const std::vector<float> b = bias_f32 ? RandF32(n) : Rand(n);
          Tensor ref = HostF32({m, n}, std::vector<float>(m * n, 0.0f));
          ASSERT_TRUE(cpu_->Gemm(HostF32({m, k}, x), HostF32({n, k}, w), HostF32({n}, b), GemmEpilogue::kSilu,
                                 GemmOutput::kOverwrite, ref)
                          .ok());
          Guarded y = MakeGuarded(*cuda_, y_f32 ? DType::kF32 : dt(), {m, n});
          const absl::Status st =
              cuda_->Gemm(x_f32 ? DevF32({m, k}, x) : Dev({m, k}, x), Dev({n, k}, w),
                          bias_f32 ? DevF32({n}, b) : Dev({n}, b), GemmEpilogue::kSilu, GemmOutput::kOverwrite, y.view);
          ASSERT_TRUE(st.ok()) << what << ": " << st;
          EXPECT_LE(RelL2(ReadChecked(*cuda_, y, what), HostValues(ref)), Tol()) << what;
        }
      }
    }
  }
}

// Row views of bigger tensors are less aligned than fresh allocations (cuBLASLt assumes 256-byte
// pointers unless told): a GEMM on them must still be right, and must leave the rows around alone.
TEST_P(CudaOpTest, GemmOnUnalignedRowViews) {
  const int64_t m = 9, n = 7, k = 5;
  const std::vector<float> x_all = Rand((m + 1) * k);
  const std::vector<float> w = Rand(n * k);
  const std::vector<float> b = Rand(n);
  const Tensor x = Dev({m + 1, k}, x_all).Slice(1, m + 1);
  Guarded y = Out({m + 1, n});
  const Tensor y_rows = y.view.Slice(1, m + 1);
  ASSERT_TRUE(cuda_->Gemm(x, Dev({n, k}, w), Dev({n}, b), GemmEpilogue::kGeluTanh, GemmOutput::kOverwrite, y_rows).ok());
  const std::vector<float> x_rows(x_all.begin() + k, x_all.end());
  Tensor ref = HostF32({m, n}, std::vector<float>(m * n, 0.0f));
  ASSERT_TRUE(cpu_->Gemm(HostF32({m, k}, x_rows), HostF32({n, k}, w), HostF32({n}, b), GemmEpilogue::kGeluTanh,
                         GemmOutput::kOverwrite, ref)
                  .ok());
  const std::vector<float> all = Download(*cuda_, y.view);
  for (int64_t j = 0; j < n; ++j) EXPECT_TRUE(std::isnan(all[j])) << "row 0 (outside the view) was written";
  const std::vector<float> got(all.begin() + n, all.end());
  EXPECT_LE(RelL2(got, HostValues(ref)), Tol());
  EXPECT_EQ(gpu_test::DamagedGuardBytes(*cuda_, y), 0u);
}

// GEMMs of at most 64 rows (the action expert's M = 51 and the time MLP's) at awkward tilings, for
// each epilogue and output mode.
TEST_P(CudaOpTest, GemmOfAtMost64RowsAtAwkwardTilings) {
  const GemmShape shapes[] = {{1, 32, 32},      {7, 96, 64},      {8, 160, 1024},  {9, 2560, 1024},
                              {51, 1024, 4096}, {51, 8192, 1024}, {64, 224, 2048}, {33, 32, 4096},
                              {51, 48, 8192},   {3, 16, 96}};
  for (const GemmShape& s : shapes) {
    const std::vector<float> x = Rand(s.m * s.k);
    const std::vector<float> w = Rand(s.n * s.k, 1.0f / std::sqrt(static_cast<float>(s.k)));
    const std::vector<float> b = Rand(s.n, 0.5f);
    const std::vector<float> y0 = Rand(s.m * s.n);
    const Tensor dx = Dev({s.m, s.k}, x), dw = Dev({s.n, s.k}, w), db = Dev({s.n}, b);
    const Tensor hx = HostF32({s.m, s.k}, x), hw = HostF32({s.n, s.k}, w), hb = HostF32({s.n}, b);
    struct Case {
      GemmEpilogue epilogue;
      GemmOutput output;
      bool bias;
    };
    const Case cases[] = {{GemmEpilogue::kNone, GemmOutput::kOverwrite, false},
                          {GemmEpilogue::kNone, GemmOutput::kAccumulate, true},
                          {GemmEpilogue::kGeluTanh, GemmOutput::kOverwrite, true},
                          {GemmEpilogue::kSilu, GemmOutput::kOverwrite, false}};
    for (const Case& c : cases) {
      const bool acc = c.output == GemmOutput::kAccumulate;
      const std::string what = absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " ", EpilogueName(c.epilogue),
                                            c.bias ? " +bias" : "", acc ? " accumulate" : "");
      Tensor ref = HostF32({s.m, s.n}, acc ? y0 : std::vector<float>(s.m * s.n, 0.0f));
      ASSERT_TRUE(cpu_->Gemm(hx, hw, c.bias ? hb : Tensor(), c.epilogue, c.output, ref).ok());
      Tensor pre = HostF32({s.m, s.n}, acc ? y0 : std::vector<float>(s.m * s.n, 0.0f));  // RelL2Scaled's scale
      ASSERT_TRUE(cpu_->Gemm(hx, hw, c.bias ? hb : Tensor(), GemmEpilogue::kNone, c.output, pre).ok());
      Guarded y = acc ? MakeGuardedWith(*cuda_, dt(), {s.m, s.n}, y0) : Out({s.m, s.n});
      const absl::Status st = cuda_->Gemm(dx, dw, c.bias ? db : Tensor(), c.epilogue, c.output, y.view);
      ASSERT_TRUE(st.ok()) << what << ": " << st;
      EXPECT_LE(RelL2Scaled(ReadChecked(*cuda_, y, what), HostValues(ref), HostValues(pre)), Tol()) << what;
    }
  }
}

// The gated epilogue (cuBLASLt, then the gate kernel) at small and larger M, with and without bias.
TEST_P(CudaOpTest, GemmGatedEpilogue) {
  const GemmShape shapes[] = {{1, 64, 32},   {51, 8192, 1024}, {64, 192, 96},  {65, 256, 64},
                              {200, 512, 128}, {5, 96, 40},     {5, 96, 128},   {64, 512, 256},
                              {33, 64, 64}};
  for (const GemmShape& s : shapes) {
    for (bool with_bias : {false, true}) {
      const std::string what = absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, with_bias ? " +bias" : "");
      const std::vector<float> x = Rand(s.m * s.k);
      const std::vector<float> w = Rand(s.n * s.k, 1.0f / std::sqrt(static_cast<float>(s.k)));
      const std::vector<float> b = Rand(s.n, 0.5f);
      Tensor ref = HostF32({s.m, s.n / 2}, std::vector<float>(s.m * s.n / 2, 0.0f));
      ASSERT_TRUE(cpu_->Gemm(HostF32({s.m, s.k}, x), HostF32({s.n, s.k}, w), with_bias ? HostF32({s.n}, b) : Tensor(),
                             GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite, ref)
                      .ok());
      Guarded y = Out({s.m, s.n / 2});
      const absl::Status st = cuda_->Gemm(Dev({s.m, s.k}, x), Dev({s.n, s.k}, w), with_bias ? Dev({s.n}, b) : Tensor(),
                                          GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite, y.view);
      ASSERT_TRUE(st.ok()) << what << ": " << st;
      EXPECT_LE(RelL2(ReadChecked(*cuda_, y, what), HostValues(ref)), Tol()) << what;
    }
  }
  const Tensor x = Dev({3, 32}, Rand(3 * 32));
  EXPECT_EQ(cuda_->Gemm(x, Dev({5, 32}, Rand(5 * 32)), Tensor(), GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite,
                        cuda_->Allocate(dt(), {3, 2}).value())
                .code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(cuda_->Gemm(x, Dev({64, 32}, Rand(64 * 32)), Tensor(), GemmEpilogue::kGeluTanhGate,
                        GemmOutput::kOverwrite, cuda_->Allocate(dt(), {3, 64}).value())
                .code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(cuda_->Activation(x, GemmEpilogue::kGeluTanhGate, cuda_->Allocate(dt(), {3, 32}).value()).code(),
            absl::StatusCode::kInvalidArgument);
}

// RmsNormGemm against the reference RmsNorm then Gemm (the normalized x through scratch), at small
// and larger M, for each epilogue the model uses.
TEST_P(CudaOpTest, RmsNormGemmMatchesNormThenGemm) {
  const GemmShape shapes[] = {{1, 64, 32},     {51, 2560, 1024}, {51, 8192, 1024}, {64, 128, 4096},
                              {65, 256, 96},   {7, 48, 40}};
  for (const GemmShape& s : shapes) {
    for (GemmEpilogue epilogue : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanhGate}) {
      const std::string what = absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " ", EpilogueName(epilogue));
      const std::vector<float> x = Rand(s.m * s.k, 2.0f, 0.1f);
      const std::vector<float> nw = Rand(s.k, 0.2f);
      const std::vector<float> w = Rand(s.n * s.k, 1.0f / std::sqrt(static_cast<float>(s.k)));
      const int64_t out_n = epilogue == GemmEpilogue::kGeluTanhGate ? s.n / 2 : s.n;
      Tensor ref = HostF32({s.m, out_n}, std::vector<float>(s.m * out_n, 0.0f));
      ASSERT_TRUE(cpu_->RmsNormGemm(HostF32({s.m, s.k}, x), HostF32({s.k}, nw), 1e-6f, HostF32({s.n, s.k}, w),
                                    Tensor(), epilogue, ref)
                      .ok());
      Guarded y = Out({s.m, out_n});
      const absl::Status st =
          cuda_->RmsNormGemm(Dev({s.m, s.k}, x), Dev({s.k}, nw), 1e-6f, Dev({s.n, s.k}, w), Tensor(), epilogue, y.view);
      ASSERT_TRUE(st.ok()) << what << ": " << st;
      EXPECT_LE(RelL2(ReadChecked(*cuda_, y, what), HostValues(ref)), Tol()) << what;
    }
  }
  const Tensor x = Dev({3, 32}, Rand(3 * 32));
  EXPECT_EQ(cuda_->RmsNormGemm(x, Dev({31}, Rand(31)), 1e-6f, Dev({64, 32}, Rand(64 * 32)), Tensor(),
                               GemmEpilogue::kNone, cuda_->Allocate(dt(), {3, 64}).value())
                .code(),
            absl::StatusCode::kInvalidArgument);
}

// GemmResidualNorm against the reference (Gemm accumulating into x, then RmsNorm or LayerNorm) at
// the shapes the Act gives it: SigLIP's o and fc2 with bias and LayerNorm (256 rows a camera), the
// prefix's o and down at 304 rows, a 16-robot batch's expert o and down at 816 rows, and odd ones
// (no norm, 7 and 65 rows). The CUDA backend runs the base composition (its K-split form,
// BLURR_CUDA_SPLIT_RESIDUAL_NORM, was removed in session 20: it did not pay). A graph replay equals
// the eager run bitwise; a bad argument is INVALID_ARGUMENT.
TEST_P(CudaOpTest, GemmResidualNormMatchesGemmThenNorm) {
  struct Case {
    int64_t m, n, k;
    bool bias;
    int norm;  // 0 none, 1 RMSNorm, 2 LayerNorm
  };
  const Case cases[] = {{256, 1152, 1152, true, 2}, {512, 1152, 4304, true, 2}, {304, 2048, 2048, false, 1},
                        {304, 2048, 16384, false, 1}, {816, 1024, 2048, false, 1}, {816, 1024, 4096, false, 1},
                        {65, 256, 384, true, 0},     {7, 64, 96, false, 1}};
  Backend& b = *cuda_;
  for (const Case& c : cases) {
    const std::string what = absl::StrCat("M=", c.m, " N=", c.n, " K=", c.k, c.bias ? " bias" : "",
                                          c.norm == 0 ? " no norm" : c.norm == 1 ? " rms" : " layer");
    const std::vector<float> in = Rand(c.m * c.k), x0 = Rand(c.m * c.n, 1.0f, 0.05f);
    const std::vector<float> w = Rand(c.n * c.k, 1.0f / std::sqrt(static_cast<float>(c.k)));
    const std::vector<float> bias = Rand(c.n, 0.1f), nw = Rand(c.n, 0.2f, c.norm == 2 ? 1.0f : 0.0f);
    const std::vector<float> nb = Rand(c.n, 0.1f);
    auto norm_of = [&](Backend& on, DType t) {
      return std::pair{c.norm > 0 ? Upload(on, t, {c.n}, nw) : Tensor(),
                       c.norm == 2 ? Upload(on, t, {c.n}, nb) : Tensor()};
    };
    // The reference, f32 on the CPU.
    Tensor x_ref = HostF32({c.m, c.n}, x0), out_ref = HostF32({c.m, c.n}, std::vector<float>(c.m * c.n, 0.0f));
    const auto [cw, cb] = norm_of(*cpu_, DType::kF32);
    ASSERT_TRUE(cpu_->GemmResidualNorm(HostF32({c.m, c.k}, in), HostF32({c.n, c.k}, w),
                                       c.bias ? HostF32({c.n}, bias) : Tensor(), x_ref, cw, cb, 1e-6f, out_ref)
                    .ok())
        << what;
    const Tensor din = Upload(b, dt(), {c.m, c.k}, in), dw = Upload(b, dt(), {c.n, c.k}, w);
    const Tensor dbias = c.bias ? Upload(b, dt(), {c.n}, bias) : Tensor();
    const auto [gw, gb] = norm_of(b, dt());
    Tensor x = Upload(b, dt(), {c.m, c.n}, x0);
    Tensor out = b.Allocate(dt(), {c.m, c.n}).value();
    const absl::Status st = b.GemmResidualNorm(din, dw, dbias, x, gw, gb, 1e-6f, c.norm > 0 ? out : Tensor());
    ASSERT_TRUE(st.ok()) << what << ": " << st;
    const std::vector<float> got_x = Download(b, x);
    EXPECT_EQ(gpu_test::CountNonFinite(got_x), 0u) << what;
    EXPECT_LE(RelL2(got_x, HostValues(x_ref)), Tol()) << what << " x";
    const std::vector<float> got_out = c.norm > 0 ? Download(b, out) : std::vector<float>();
    if (c.norm > 0) {
      EXPECT_LE(RelL2(got_out, HostValues(out_ref)), Tol()) << what << " out";
    }
    // The same op recorded and replayed from the same x gives the same bits.
    Tensor x2 = Upload(b, dt(), {c.m, c.n}, x0);
    Tensor out2 = b.Allocate(dt(), {c.m, c.n}).value();
    ASSERT_TRUE(b.BeginCapture().ok());
    ASSERT_TRUE(b.GemmResidualNorm(din, dw, dbias, x2, gw, gb, 1e-6f, c.norm > 0 ? out2 : Tensor()).ok()) << what;
    auto graph = b.EndCapture();
    ASSERT_TRUE(graph.ok()) << what << ": " << graph.status();
    ASSERT_TRUE(b.Replay(**graph).ok()) << what;
    EXPECT_EQ(Download(b, x2), got_x) << what << " (graph)";
    if (c.norm > 0) {
      EXPECT_EQ(Download(b, out2), got_out) << what << " (graph)";
    }
  }
  const Tensor x = Upload(b, dt(), {3, 64}, Rand(3 * 64));
  const Tensor in = Upload(b, dt(), {3, 32}, Rand(3 * 32)), w = Upload(b, dt(), {64, 32}, Rand(64 * 32));
  const Tensor nw = Upload(b, dt(), {64}, Rand(64)), out = b.Allocate(dt(), {3, 64}).value();
  EXPECT_EQ(b.GemmResidualNorm(in, w, Tensor(), x, Tensor(), nw, 1e-6f, out).code(),
            absl::StatusCode::kInvalidArgument)
      << "norm_b without norm_w";
  EXPECT_EQ(b.GemmResidualNorm(in, w, Tensor(), x, nw, Tensor(), 1e-6f, x).code(),
            absl::StatusCode::kInvalidArgument)
      << "out aliasing x";
  EXPECT_EQ(b.GemmResidualNorm(in, w, Tensor(), x, Upload(b, dt(), {63}, Rand(63)), Tensor(), 1e-6f, out).code(),
            absl::StatusCode::kInvalidArgument)
      << "a norm of the wrong width";
  EXPECT_EQ(b.GemmResidualNorm(x, w, Tensor(), x, nw, Tensor(), 1e-6f, out).code(),
            absl::StatusCode::kInvalidArgument)
      << "in of the wrong width";
}

// RmsNormQkvRope against the reference RmsNorm → Gemm → SplitQkvRope (with and without query heads),
// q and KV-cache rows written; rows around the cache view stay untouched.
TEST_P(CudaOpTest, RmsNormQkvRopeMatchesTheThreeOps) {
  struct Case {
    int64_t t, k;
    int nh, nkv, hd;
  };
  const Case cases[] = {{51, 1024, 8, 1, 256}, {1, 1024, 8, 1, 256}, {64, 2048, 8, 1, 256}, {51, 1024, 0, 1, 256},
                        {9, 256, 2, 2, 128},   {7, 64, 4, 1, 16},    {70, 96, 2, 1, 128},  {5, 128, 2, 1, 64}};
  for (const Case& c : cases) {
    const std::string what = absl::StrCat("T=", c.t, " K=", c.k, " NH=", c.nh, " NKV=", c.nkv, " HD=", c.hd);
    const int64_t qw = int64_t{c.nh} * c.hd, kvw = int64_t{c.nkv} * c.hd, width = qw + 2 * kvw;
    const std::vector<float> x = Rand(c.t * c.k, 1.5f, 0.1f);
    const std::vector<float> nw = Rand(c.k, 0.2f);
    const std::vector<float> w = Rand(width * c.k, 1.0f / std::sqrt(static_cast<float>(c.k)));
    std::vector<int32_t> pos(c.t);
    for (int32_t& p : pos) p = static_cast<int32_t>(rng_->NextU64() % 1000);
    Tensor host_pos = Tensor::Host(DType::kI32, {c.t}).value();
    std::memcpy(host_pos.raw(), pos.data(), pos.size() * 4);
    Tensor rq = HostF32({c.t, qw}, std::vector<float>(c.t * qw)), rk = HostF32({c.t, kvw}, std::vector<float>(c.t * kvw)),
           rv = HostF32({c.t, kvw}, std::vector<float>(c.t * kvw));
    ASSERT_TRUE(cpu_->RmsNormQkvRope(HostF32({c.t, c.k}, x), HostF32({c.k}, nw), 1e-6f, HostF32({width, c.k}, w),
                                     host_pos, c.nh, c.nkv, c.hd, 10000.0f, rq, rk, rv)
                    .ok())
        << what;
    Guarded q = Out({c.t, qw});
    Guarded k_cache = Out({c.t + 3, kvw});
    Guarded v_cache = Out({c.t + 3, kvw});
    const absl::Status st = cuda_->RmsNormQkvRope(
        Dev({c.t, c.k}, x), Dev({c.k}, nw), 1e-6f, Dev({width, c.k}, w), UploadRaw(*cuda_, DType::kI32, {c.t}, pos),
        c.nh, c.nkv, c.hd, 10000.0f, q.view, k_cache.view.Slice(2, 2 + c.t), v_cache.view.Slice(2, 2 + c.t));
    ASSERT_TRUE(st.ok()) << what << ": " << st;
    if (qw > 0) {
      EXPECT_LE(RelL2(ReadChecked(*cuda_, q, what + " q"), HostValues(rq)), Tol()) << what;
    }
    ExpectCacheRows(k_cache, rk, c.t, kvw, what + " k");
    ExpectCacheRows(v_cache, rv, c.t, kvw, what + " v");
  }
  // Errors name the argument.
  const Tensor x = Dev({3, 64}, Rand(3 * 64));
  const Tensor pos = UploadRaw(*cuda_, DType::kI32, {3}, std::vector<int32_t>{0, 1, 2});
  const absl::Status bad_w = cuda_->RmsNormQkvRope(
      x, Dev({64}, Rand(64)), 1e-6f, Dev({40, 64}, Rand(40 * 64)), pos, 1, 1, 16, 10000.0f, Out({3, 16}).view,
      Out({3, 16}).view, Out({3, 16}).view);
  EXPECT_EQ(bad_w.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(std::string(bad_w.message()), HasSubstr("w"));
  EXPECT_EQ(cuda_->RmsNormQkvRope(x, Dev({64}, Rand(64)), 1e-6f, Dev({48, 64}, Rand(48 * 64)), Tensor(), 1, 1, 16,
                                  10000.0f, Out({3, 16}).view, Out({3, 16}).view, Out({3, 16}).view)
                .code(),
            absl::StatusCode::kInvalidArgument);
}

// GEMMs of the expert's down projection (M = 51, K = 4096: a split-K candidate) and of its
// gated MLP are bitwise repeatable, eagerly and in graph replays (every reduction is in a fixed
// order).
TEST_P(CudaOpTest, GemmIsBitwiseRepeatableAndReplays) {
  struct Case {
    GemmShape shape;
    GemmEpilogue epilogue;
  };
  Backend* cuda = cuda_.get();
  for (const Case& c :
       {Case{{51, 1024, 4096}, GemmEpilogue::kNone}, Case{{51, 8192, 1024}, GemmEpilogue::kGeluTanhGate}}) {
    const int64_t m = c.shape.m, n = c.shape.n, k = c.shape.k;
    const int64_t out_n = c.epilogue == GemmEpilogue::kGeluTanhGate ? n / 2 : n;
    const std::string what = absl::StrCat("M=", m, " N=", n, " K=", k, " ", EpilogueName(c.epilogue));
    const Tensor x = Upload(*cuda, dt(), {m, k}, Rand(m * k));
    const Tensor w = Upload(*cuda, dt(), {n, k}, Rand(n * k, 1.0f / 64.0f));
    Tensor y1 = cuda->Allocate(dt(), {m, out_n}).value();
    Tensor y2 = cuda->Allocate(dt(), {m, out_n}).value();
    ASSERT_TRUE(cuda->Gemm(x, w, Tensor(), c.epilogue, GemmOutput::kOverwrite, y1).ok()) << what;
    const std::vector<float> first = Download(*cuda, y1);
    for (int i = 0; i < 5; ++i) {
      ASSERT_TRUE(cuda->Gemm(x, w, Tensor(), c.epilogue, GemmOutput::kOverwrite, y1).ok());
      ASSERT_EQ(Download(*cuda, y1), first) << what << ": eager run " << i;
    }
    ASSERT_TRUE(cuda->BeginCapture().ok());
    ASSERT_TRUE(cuda->Gemm(x, w, Tensor(), c.epilogue, GemmOutput::kOverwrite, y2).ok());
    auto graph = cuda->EndCapture();
    ASSERT_TRUE(graph.ok()) << graph.status();
    for (int i = 0; i < 5; ++i) {
      ASSERT_TRUE(cuda->Replay(**graph).ok());
      ASSERT_EQ(Download(*cuda, y2), first) << what << ": replay " << i;
    }
  }
}

// The action expert's projections and the time MLP's GEMMs, in every mode they use, match the
// reference.
TEST_P(CudaOpTest, GemmRunsTheExpertProjections) {
  struct Case {
    GemmShape shape;
    GemmEpilogue epilogue;
    GemmOutput output;
    bool bias;
    bool y_f32;
  };
  const Case cases[] = {
      {{51, 2560, 1024}, GemmEpilogue::kNone, GemmOutput::kOverwrite, false, false},     // q|k|v
      {{51, 1024, 2048}, GemmEpilogue::kNone, GemmOutput::kAccumulate, false, false},    // o, + residual
      {{51, 8192, 1024}, GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite, false, false},  // gate|up
      {{51, 1024, 4096}, GemmEpilogue::kNone, GemmOutput::kAccumulate, false, false},    // down, + residual
      {{50, 1024, 2048}, GemmEpilogue::kSilu, GemmOutput::kOverwrite, true, false},      // the time MLP
      {{50, 32, 1024}, GemmEpilogue::kNone, GemmOutput::kOverwrite, true, true},         // action out, f32
      {{51, 1024, 1024}, GemmEpilogue::kGeluTanh, GemmOutput::kOverwrite, true, false},
      {{64, 128, 256}, GemmEpilogue::kGeluTanhGate, GemmOutput::kOverwrite, true, true},
  };
  Backend& cuda = *cuda_;
  for (const Case& c : cases) {
    const GemmShape& s = c.shape;
    const bool acc = c.output == GemmOutput::kAccumulate;
    const bool gated = c.epilogue == GemmEpilogue::kGeluTanhGate;
    const int64_t out_n = gated ? s.n / 2 : s.n;
    const std::string what = absl::StrCat("M=", s.m, " N=", s.n, " K=", s.k, " ",
                                          EpilogueName(c.epilogue), c.bias ? " +bias" : "", acc ? " accumulate" : "",
                                          c.y_f32 ? " y f32" : "");
    const DType ydt = c.y_f32 ? DType::kF32 : dt();
    const std::vector<float> x = Rand(s.m * s.k);
    const std::vector<float> w = Rand(s.n * s.k, 1.0f / std::sqrt(static_cast<float>(s.k)));
    const std::vector<float> b = AsStored(RandomValues(*rng_, s.n, 0.5f, 0.0f), ydt);
    const std::vector<float> y0 = AsStored(RandomValues(*rng_, s.m * out_n, 1.0f, 0.0f), ydt);
    Tensor ref = HostF32({s.m, out_n}, acc ? y0 : std::vector<float>(s.m * out_n, 0.0f));
    ASSERT_TRUE(cpu_->Gemm(HostF32({s.m, s.k}, x), HostF32({s.n, s.k}, w), c.bias ? HostF32({s.n}, b) : Tensor(),
                           c.epilogue, c.output, ref)
                    .ok());
    Tensor pre = HostF32({s.m, s.n}, acc ? y0 : std::vector<float>(s.m * s.n, 0.0f));
    ASSERT_TRUE(cpu_->Gemm(HostF32({s.m, s.k}, x), HostF32({s.n, s.k}, w), c.bias ? HostF32({s.n}, b) : Tensor(),
                           GemmEpilogue::kNone, c.output, pre)
                    .ok());
    Guarded y = acc ? MakeGuardedWith(cuda, ydt, {s.m, out_n}, y0) : MakeGuarded(cuda, ydt, {s.m, out_n});
    const absl::Status st = cuda.Gemm(Upload(cuda, dt(), {s.m, s.k}, x), Upload(cuda, dt(), {s.n, s.k}, w),
                                      c.bias ? Upload(cuda, ydt, {s.n}, b) : Tensor(), c.epilogue, c.output, y.view);
    ASSERT_TRUE(st.ok()) << what << ": " << st;
    const std::vector<float> got = ReadChecked(cuda, y, what);
    if (gated) {
      EXPECT_LE(RelL2(got, HostValues(ref)), Tol()) << what;
    } else {
      EXPECT_LE(RelL2Scaled(got, HostValues(ref), HostValues(pre)), Tol()) << what;
    }
  }
}

// PlanFusedAttention's options: a minimum split depth and the cluster combine (from a number of
// row blocks).
gpu::FusedAttentionPlanOptions PlanOptions(int min_tiles, bool cluster = false,
                                           int cluster_min_blocks = gpu::kClusterCombineMinBlocks) {
  gpu::FusedAttentionPlanOptions o;
  o.min_tiles_per_split = min_tiles;
  o.cluster_combine = cluster;
  o.cluster_min_blocks = cluster_min_blocks;
  return o;
}

TEST(CudaPlannerTest, FusedAttentionSplitsRespectTheMinimumDepth) {
  // The pi0 suffix: 51 queries x 8 heads over 355 keys (12 tiles), tensor-core kernel: 7 blocks.
  const size_t scratch = size_t{64} << 20;
  const gpu::FusedAttentionPlan wide = gpu::PlanFusedAttention(51, 355, 8, 1, 256, true, 132, scratch);
  EXPECT_EQ(wide.num_splits, 12);
  EXPECT_EQ(wide.tiles_per_split, 1);
  const gpu::FusedAttentionPlan deep = gpu::PlanFusedAttention(51, 355, 8, 1, 256, true, 132, scratch, PlanOptions(4));
  EXPECT_EQ(deep.num_splits, 3);
  EXPECT_EQ(deep.tiles_per_split, 4);
  EXPECT_LT(deep.scratch_bytes, wide.scratch_bytes);
  // Deeper than the keys: one split, no scratch.
  const gpu::FusedAttentionPlan one = gpu::PlanFusedAttention(51, 355, 8, 1, 256, true, 132, scratch, PlanOptions(64));
  EXPECT_EQ(one.num_splits, 1);
  EXPECT_EQ(one.scratch_bytes, 0u);
  EXPECT_FALSE(wide.cluster_combine);
}

// A batch of robots' attention (AttentionFusedBatch): the row blocks of all problems fill the GPU
// together, so the splits are fewer than one robot's alone, and a large batch takes none.
TEST(CudaPlannerTest, AttentionBatchSplitsForTheWholeBatch) {
  auto problems = [](int n, int64_t tq, int64_t tk) {
    std::vector<gpu::AttentionBatchProblem> v(static_cast<size_t>(n));
    for (auto& p : v) {
      p.tq = tq;
      p.tk = tk;
    }
    return v;
  };
  // 16 robots' 51 suffix queries over 355 keys: 112 blocks, 2 splits of 6 tiles (224 blocks: one
  // wave of the 264 resident; 3 splits would be 336, a second wave).
  const auto suffix = problems(16, 51, 355);
  const gpu::AttentionBatchPlan s = gpu::PlanAttentionBatch(
      suffix.data(), 16, 8, 1, 256, 132, 2, /*cluster_combine=*/true);
  EXPECT_EQ(s.num_splits, 2);
  EXPECT_EQ(s.tiles_per_split, 6);
  // 8 robots: 56 blocks, 4 splits of 3 tiles (224 blocks; 5 would be 280).
  const auto eight = problems(8, 51, 355);
  const gpu::AttentionBatchPlan e = gpu::PlanAttentionBatch(
      eight.data(), 8, 8, 1, 256, 132, 2, /*cluster_combine=*/true);
  EXPECT_EQ(e.num_splits, 4);
  EXPECT_EQ(e.tiles_per_split, 3);
  // A split depth floor deeper than the keys: one split over all of them.
  const gpu::AttentionBatchPlan deep = gpu::PlanAttentionBatch(
      suffix.data(), 16, 8, 1, 256, 132, 64, /*cluster_combine=*/true);
  EXPECT_EQ(deep.num_splits, 1);
  EXPECT_EQ(deep.tiles_per_split, 12);
  // Without the cluster combine the splits could not merge: one split over every key.
  const gpu::AttentionBatchPlan flat = gpu::PlanAttentionBatch(
      suffix.data(), 16, 8, 1, 256, 132, 2, /*cluster_combine=*/false);
  EXPECT_EQ(flat.num_splits, 1);
  EXPECT_EQ(flat.tiles_per_split, 12);
  // The longest problem sets the tiles: a 1-query state problem beside 50-query ones over 867 keys.
  auto mixed = problems(4, 50, 355);
  mixed[2].tq = 1;
  mixed[3].tk = 867;
  const gpu::AttentionBatchPlan m = gpu::PlanAttentionBatch(
      mixed.data(), 4, 8, 1, 256, 132, 2, /*cluster_combine=*/true);
  EXPECT_GT(m.num_splits, 1);
  EXPECT_LE(m.num_splits, gpu::kMaxClusterSplits);
  EXPECT_GE(int64_t{m.num_splits} * m.tiles_per_split * gpu::kFusedKeyTile, 867);
  // 16 prefixes of 304 rows: 608 blocks fill the GPU without splitting.
  const auto prefix = problems(16, 304, 304);
  const gpu::AttentionBatchPlan p = gpu::PlanAttentionBatch(
      prefix.data(), 16, 8, 1, 256, 132, 2, /*cluster_combine=*/true);
  EXPECT_EQ(p.num_splits, 1);
  EXPECT_EQ(p.tiles_per_split, 10);
  // Support: tensor-core head layouts, 1..32 problems, aligned operands.
  std::vector<gpu::AttentionBatchProblem> aligned = problems(2, 51, 355);
  EXPECT_TRUE(gpu::AttentionBatchSupported(aligned.data(), 2, 8, 1, 256));
  EXPECT_FALSE(gpu::AttentionBatchSupported(aligned.data(), 2, 8, 1, 16)) << "head dim 16 has no tensor-core kernel";
  EXPECT_FALSE(gpu::AttentionBatchSupported(aligned.data(), 0, 8, 1, 256));
  const auto too_many = problems(gpu::kMaxAttentionBatch + 1, 51, 355);
  EXPECT_FALSE(gpu::AttentionBatchSupported(too_many.data(), gpu::kMaxAttentionBatch + 1, 8, 1, 256));
  aligned[1].k = reinterpret_cast<const gpu::bf16*>(uintptr_t{8});
  EXPECT_FALSE(gpu::AttentionBatchSupported(aligned.data(), 2, 8, 1, 256)) << "k not 16-byte aligned";
  aligned[1].k = nullptr;
  aligned[1].tq = 0;
  EXPECT_FALSE(gpu::AttentionBatchSupported(aligned.data(), 2, 8, 1, 256)) << "a problem without queries";
}

TEST(CudaPlannerTest, ClusterCombineSplitsAtMostEightWaysWithoutScratch) {
  const size_t scratch = size_t{64} << 20;
  auto cluster = [&](int64_t tq, int64_t tk, int nh, int nkv, int hd, int min_tiles = 1) {
    return gpu::PlanFusedAttention(tq, tk, nh, nkv, hd, true, 132, scratch, PlanOptions(min_tiles, /*cluster=*/true));
  };
  struct Expected {
    int64_t tq, tk;
    int nh, nkv, hd, splits, tiles;
  };
  // The prefix of 1 and 2 cameras (38 and 70 blocks), SigLIP (64).
  for (const Expected& e : {Expected{304, 304, 8, 1, 256, 5, 2}, Expected{560, 560, 8, 1, 256, 4, 5},
                            Expected{256, 256, 16, 16, 72, 8, 1}}) {
    const gpu::FusedAttentionPlan plan = cluster(e.tq, e.tk, e.nh, e.nkv, e.hd);
    EXPECT_TRUE(plan.cluster_combine) << e.tq << "x" << e.tk;
    EXPECT_EQ(plan.num_splits, e.splits) << e.tq << "x" << e.tk;
    EXPECT_EQ(plan.tiles_per_split, e.tiles) << e.tq << "x" << e.tk;
    EXPECT_LE(plan.num_splits, gpu::kMaxClusterSplits);
    EXPECT_EQ(plan.scratch_bytes, 0u) << e.tq << "x" << e.tk;
  }
  // The expert's suffix over 1-3 cameras' prefix: 7 blocks, fewer than kClusterCombineMinBlocks,
  // keep the combine kernel.
  for (int64_t tk : {355, 611, 867}) {
    const gpu::FusedAttentionPlan plan = cluster(51, tk, 8, 1, 256, 2);
    EXPECT_FALSE(plan.cluster_combine) << tk;
    EXPECT_GT(plan.num_splits, 1) << tk;
    EXPECT_GT(plan.scratch_bytes, 0u) << tk;
    // ... unless the threshold is lowered (the attention tests run every split case that way).
    const gpu::FusedAttentionPlan forced =
        gpu::PlanFusedAttention(51, tk, 8, 1, 256, true, 132, scratch, PlanOptions(2, /*cluster=*/true, 1));
    EXPECT_TRUE(forced.cluster_combine) << tk;
    EXPECT_EQ(forced.scratch_bytes, 0u) << tk;
  }
  // Nothing to merge: one split, no cluster.
  const gpu::FusedAttentionPlan one = cluster(51, 355, 8, 1, 256, 64);
  EXPECT_EQ(one.num_splits, 1);
  EXPECT_FALSE(one.cluster_combine);
  // The SIMT kernel (not bf16, or a head dim without the tensor-core kernel) keeps global partials.
  const gpu::FusedAttentionPlan simt =
      gpu::PlanFusedAttention(51, 355, 8, 1, 256, false, 132, scratch, PlanOptions(1, /*cluster=*/true));
  EXPECT_FALSE(simt.cluster_combine);
  EXPECT_GT(simt.num_splits, 1);
  EXPECT_GT(simt.scratch_bytes, 0u);
  EXPECT_FALSE(cluster(51, 355, 8, 1, 96).cluster_combine);
  EXPECT_FALSE(gpu::PlanFusedAttention(51, 355, 8, 1, 256, true, 132, scratch).cluster_combine);  // not asked for
}

// Two bf16 backends: one created with the switch `name`=0, one with the default environment.
struct SwitchPair {
  absl::StatusOr<std::unique_ptr<Backend>> off;
  absl::StatusOr<std::unique_ptr<Backend>> on;
};
SwitchPair OffAndDefault(const char* name) {
  SwitchPair pair;
  {
    const ScopedEnv zero(name, "0");
    pair.off = CreateCudaBackend(0, DType::kBF16);
  }
  pair.on = CreateCudaBackend(0, DType::kBF16);
  return pair;
}

// cuBLASLt autotuning (on unless BLURR_CUDA_LT_AUTOTUNE=0): a plan made during a capture takes the
// heuristic's first algorithm and is timed at its first use outside one; tuned or not, every result
// matches the reference, and the graph recorded before the timing still replays.
TEST(CudaLtAutotuneTest, PlansAreTimedOutsideCapturesAndResultsMatch) {
  BLURR_SKIP_WITHOUT_CUDA();
  SwitchPair backends = OffAndDefault("BLURR_CUDA_LT_AUTOTUNE");
  ASSERT_TRUE(backends.off.ok()) << backends.off.status();
  ASSERT_TRUE(backends.on.ok()) << backends.on.status();
  auto& off = backends.off;
  auto& on = backends.on;
  EXPECT_FALSE(GetCudaBackendInfo(**off)->gemm_autotune);
  EXPECT_TRUE(GetCudaBackendInfo(**on)->gemm_autotune);
  Rng rng(11);
  const int64_t m = 77, n = 320, k = 576;
  const std::vector<float> x = AsStored(RandomValues(rng, m * k), DType::kBF16);
  const std::vector<float> w = AsStored(RandomValues(rng, n * k, 1.0f / 24.0f), DType::kBF16);
  const std::vector<float> bias = AsStored(RandomValues(rng, n), DType::kBF16);
  auto cpu = CreateCpuBackend().value();
  Tensor ref = HostF32({m, n}, std::vector<float>(static_cast<size_t>(m * n), 0.0f));
  ASSERT_TRUE(cpu->Gemm(HostF32({m, k}, x), HostF32({n, k}, w), HostF32({n}, bias), GemmEpilogue::kNone,
                        GemmOutput::kOverwrite, ref)
                  .ok());
  for (Backend* b : {off->get(), on->get()}) {
    SCOPED_TRACE(!GetCudaBackendInfo(*b)->gemm_autotune ? "autotune off" : "autotune on");
    Tensor xd = Upload(*b, DType::kBF16, {m, k}, x);
    Tensor wd = Upload(*b, DType::kBF16, {n, k}, w);
    Tensor bd = Upload(*b, DType::kBF16, {n}, bias);
    Tensor y_graph = b->Allocate(DType::kBF16, {m, n}).value();
    Tensor y_eager = b->Allocate(DType::kBF16, {m, n}).value();
    ASSERT_TRUE(b->BeginCapture().ok());
    ASSERT_TRUE(b->Gemm(xd, wd, bd, GemmEpilogue::kNone, GemmOutput::kOverwrite, y_graph).ok());
    auto graph = b->EndCapture();
    ASSERT_TRUE(graph.ok()) << graph.status();
    EXPECT_EQ(GetCudaBackendInfo(*b)->gemm_tuned_plans, 0u) << "nothing is timed during a capture";
    ASSERT_TRUE(b->Gemm(xd, wd, bd, GemmEpilogue::kNone, GemmOutput::kOverwrite, y_eager).ok());
    ASSERT_TRUE(b->Replay(**graph).ok());
    const CudaBackendInfo info = *GetCudaBackendInfo(*b);
    EXPECT_EQ(info.gemm_plans, 1u);
    EXPECT_LE(info.gemm_tuned_plans, 1u);
    EXPECT_LE(info.gemm_retuned_plans, info.gemm_tuned_plans);
    if (!info.gemm_autotune) {
      EXPECT_EQ(info.gemm_tuned_plans, 0u);
    }
    EXPECT_LE(RelL2(Download(*b, y_eager), HostValues(ref)), 1e-2);
    EXPECT_LE(RelL2(Download(*b, y_graph), HostValues(ref)), 1e-2);
  }
}

// The M buckets of the timing (LtGemm::TuneBucket): a prefix of a new instruction length (M 300
// after 304, both in the bucket of 320) and a batch of a new mix of robots take the algorithm timed
// for the bucket, untimed, also when their plan is made during a capture; a new bucket (M 400) is
// timed; every result matches the reference.
TEST(CudaLtAutotuneTest, EachMBucketIsTimedOnceAndItsChoiceServesItsOtherMs) {
  BLURR_SKIP_WITHOUT_CUDA();
  EXPECT_EQ(LtGemm::TuneBucket(1), 1);
  EXPECT_EQ(LtGemm::TuneBucket(8), 8);
  EXPECT_EQ(LtGemm::TuneBucket(9), 16);
  EXPECT_EQ(LtGemm::TuneBucket(51), 56);
  EXPECT_EQ(LtGemm::TuneBucket(256), 256);
  EXPECT_EQ(LtGemm::TuneBucket(300), 320);
  EXPECT_EQ(LtGemm::TuneBucket(304), 320);
  EXPECT_EQ(LtGemm::TuneBucket(321), 352);
  EXPECT_EQ(LtGemm::TuneBucket(816), 832);
  EXPECT_EQ(LtGemm::TuneBucket(4864), 5120);
  auto backend = CreateCudaBackend(0, DType::kBF16);
  ASSERT_TRUE(backend.ok()) << backend.status();
  Backend& b = **backend;
  auto cpu = CreateCpuBackend().value();
  Rng rng(31);
  const int64_t n = 2048, k = 2048;
  const std::vector<float> w = AsStored(RandomValues(rng, n * k, 1.0f / 45.0f), DType::kBF16);
  const Tensor wd = Upload(b, DType::kBF16, {n, k}, w);
  struct Step {
    int64_t m;
    bool capture;        // the plan is made during a capture (then replayed)
    size_t tuned_after;  // gemm_tuned_plans after the step
    size_t bucket_after;  // gemm_bucket_plans after the step
  };
  const Step steps[] = {{304, false, 1, 0}, {300, false, 1, 1}, {290, true, 1, 2}, {400, false, 2, 2}};
  for (const Step& st : steps) {
    SCOPED_TRACE(absl::StrCat("M=", st.m, st.capture ? " (captured)" : ""));
    const std::vector<float> x = AsStored(RandomValues(rng, st.m * k), DType::kBF16);
    const std::vector<float> y0 = AsStored(RandomValues(rng, st.m * n), DType::kBF16);
    Tensor ref = HostF32({st.m, n}, y0);
    ASSERT_TRUE(cpu->Gemm(HostF32({st.m, k}, x), HostF32({n, k}, w), Tensor(), GemmEpilogue::kNone,
                          GemmOutput::kAccumulate, ref)
                    .ok());
    const Tensor xd = Upload(b, DType::kBF16, {st.m, k}, x);
    Tensor y = Upload(b, DType::kBF16, {st.m, n}, y0);
    if (st.capture) {
      ASSERT_TRUE(b.BeginCapture().ok());
      ASSERT_TRUE(b.Gemm(xd, wd, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, y).ok());
      auto graph = b.EndCapture();
      ASSERT_TRUE(graph.ok()) << graph.status();
      ASSERT_TRUE(b.Replay(**graph).ok());
    } else {
      ASSERT_TRUE(b.Gemm(xd, wd, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, y).ok());
    }
    EXPECT_LE(RelL2(Download(b, y), HostValues(ref)), 1e-2);
    const CudaBackendInfo info = *GetCudaBackendInfo(b);
    EXPECT_EQ(info.gemm_tuned_plans, st.tuned_after);
    EXPECT_EQ(info.gemm_bucket_plans, st.bucket_after);
  }
  EXPECT_EQ(GetCudaBackendInfo(b)->gemm_plans, 4u);
}

// Split-K candidates (on unless BLURR_CUDA_LT_SPLIT_K=0): at the action expert's shapes (M = 51)
// cuBLASLt accepts split-K variants of its heuristic's picks, the timing may choose one, and every
// result matches the reference: the o and down projections accumulating into the residual, the
// gate/up projection with a bias.
TEST(CudaLtSplitKTest, ExpertShapePlansTimeSplitKVariantsAndResultsMatch) {
  BLURR_SKIP_WITHOUT_CUDA();
  SwitchPair backends = OffAndDefault("BLURR_CUDA_LT_SPLIT_K");
  ASSERT_TRUE(backends.off.ok()) << backends.off.status();
  ASSERT_TRUE(backends.on.ok()) << backends.on.status();
  struct Shape {
    int64_t n, k;
    bool bias;
    GemmOutput output;
  };
  const Shape shapes[] = {{1024, 2048, false, GemmOutput::kAccumulate},
                          {1024, 4096, false, GemmOutput::kAccumulate},
                          {2048, 1024, true, GemmOutput::kOverwrite}};
  const int64_t m = 51;
  auto cpu = CreateCpuBackend().value();
  for (Backend* b : {backends.off->get(), backends.on->get()}) {
    const bool split_k = GetCudaBackendInfo(*b)->gemm_split_k;
    SCOPED_TRACE(split_k ? "split-K on" : "split-K off");
    Rng rng(23);
    for (const Shape& sh : shapes) {
      SCOPED_TRACE(absl::StrCat("N=", sh.n, " K=", sh.k));
      const std::vector<float> x = AsStored(RandomValues(rng, m * sh.k), DType::kBF16);
      const std::vector<float> w = AsStored(RandomValues(rng, sh.n * sh.k, 1.0f / 32.0f), DType::kBF16);
      const std::vector<float> bias = AsStored(RandomValues(rng, sh.n), DType::kBF16);
      const std::vector<float> y0 = AsStored(RandomValues(rng, m * sh.n), DType::kBF16);
      Tensor ref = HostF32({m, sh.n}, y0);
      ASSERT_TRUE(cpu->Gemm(HostF32({m, sh.k}, x), HostF32({sh.n, sh.k}, w),
                            sh.bias ? HostF32({sh.n}, bias) : Tensor(), GemmEpilogue::kNone, sh.output, ref)
                      .ok());
      Tensor xd = Upload(*b, DType::kBF16, {m, sh.k}, x);
      Tensor wd = Upload(*b, DType::kBF16, {sh.n, sh.k}, w);
      Tensor bd = sh.bias ? Upload(*b, DType::kBF16, {sh.n}, bias) : Tensor();
      // Twice: the first run times the candidates, the second runs the chosen one.
      for (int run = 0; run < 2; ++run) {
        Tensor y = Upload(*b, DType::kBF16, {m, sh.n}, y0);
        ASSERT_TRUE(b->Gemm(xd, wd, bd, GemmEpilogue::kNone, sh.output, y).ok());
        EXPECT_LE(RelL2(Download(*b, y), HostValues(ref)), 1e-2) << "run " << run;
      }
    }
    const CudaBackendInfo info = *GetCudaBackendInfo(*b);
    EXPECT_EQ(info.gemm_plans, 3u);
    EXPECT_LE(info.gemm_split_k_plans, info.gemm_tuned_plans);
    if (split_k) {
      EXPECT_GT(info.gemm_split_k_candidates, 0u) << "cuBLASLt accepted no split-K variant at M = 51";
    } else {
      EXPECT_EQ(info.gemm_split_k_candidates, 0u);
      EXPECT_EQ(info.gemm_split_k_plans, 0u);
    }
    std::fprintf(stderr, "%s: %zu plans, %zu tuned, %zu split-K candidates, %zu plans on split-K\n",
                 split_k ? "split-K on" : "split-K off", info.gemm_plans, info.gemm_tuned_plans,
                 info.gemm_split_k_candidates, info.gemm_split_k_plans);
  }
}

// BLURR_CUDA_TC_ATTENTION=0 keeps the fused attention on the SIMT kernel; both kernels match the
// reference at the pi0 suffix shape (51 queries, 8 heads over one KV head, head dim 256).
TEST(CudaTcAttentionSwitchTest, EnvironmentSelectsTheKernelAndBothMatch) {
  BLURR_SKIP_WITHOUT_CUDA();
  SwitchPair backends = OffAndDefault("BLURR_CUDA_TC_ATTENTION");
  ASSERT_TRUE(backends.off.ok()) << backends.off.status();
  ASSERT_TRUE(backends.on.ok()) << backends.on.status();
  auto& off = backends.off;
  auto& on = backends.on;
  EXPECT_FALSE(GetCudaBackendInfo(**off)->tc_attention);
  EXPECT_TRUE(GetCudaBackendInfo(**on)->tc_attention);
  const int64_t tq = 51, tk = 355;
  const int nh = 8, hd = 256;
  Rng rng(11);
  const std::vector<float> q = AsStored(RandomValues(rng, tq * nh * hd), DType::kBF16);
  const std::vector<float> k = AsStored(RandomValues(rng, tk * hd), DType::kBF16);
  const std::vector<float> v = AsStored(RandomValues(rng, tk * hd), DType::kBF16);
  std::vector<int32_t> kv_len(tq, static_cast<int32_t>(tk));
  kv_len[0] = 305;  // the state token sees the prefix and itself
  auto cpu = CreateCpuBackend().value();
  Tensor host_len = Tensor::Host(DType::kI32, {tq}).value();
  std::memcpy(host_len.raw(), kv_len.data(), kv_len.size() * 4);
  Tensor ref = HostF32({tq, nh * hd}, std::vector<float>(tq * nh * hd, 0.0f));
  ASSERT_TRUE(cpu->Attention(HostF32({tq, nh * hd}, q), HostF32({tk, hd}, k), HostF32({tk, hd}, v),
                             AttentionMask{host_len, Tensor()}, nh, 1, hd, 1.0f / 16.0f, AttentionImpl::kFused, ref)
                  .ok());
  for (Backend* b : {off->get(), on->get()}) {
    Tensor out = b->Allocate(DType::kBF16, {tq, nh * hd}).value();
    const AttentionMask mask{UploadRaw(*b, DType::kI32, {tq}, kv_len), Tensor()};
    ASSERT_TRUE(b->Attention(Upload(*b, DType::kBF16, {tq, nh * hd}, q), Upload(*b, DType::kBF16, {tk, hd}, k),
                             Upload(*b, DType::kBF16, {tk, hd}, v), mask, nh, 1, hd, 1.0f / 16.0f,
                             AttentionImpl::kFused, out)
                    .ok());
    EXPECT_LE(RelL2(Download(*b, out), HostValues(ref)), 1e-2) << (b == off->get() ? "SIMT" : "tensor cores");
  }
}

// cuBLASLt plans (M = 65) are made once per problem and then reused.
TEST_P(CudaOpTest, GemmPlansAreCachedNotRecreated) {
  const Tensor x = Dev({65, 64}, Rand(65 * 64)), w = Dev({48, 64}, Rand(48 * 64, 0.1f)), b = Dev({48}, Rand(48));
  Tensor y = cuda_->Allocate(dt(), {65, 48}).value();
  ASSERT_TRUE(cuda_->Gemm(x, w, b, GemmEpilogue::kNone, GemmOutput::kOverwrite, y).ok());
  const size_t plans = GetCudaBackendInfo(*cuda_)->gemm_plans;
  EXPECT_GE(plans, 1u);
  for (int i = 0; i < 20; ++i) ASSERT_TRUE(cuda_->Gemm(x, w, b, GemmEpilogue::kNone, GemmOutput::kOverwrite, y).ok());
  EXPECT_EQ(GetCudaBackendInfo(*cuda_)->gemm_plans, plans);
  ASSERT_TRUE(cuda_->Gemm(x, w, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, y).ok());
  EXPECT_EQ(GetCudaBackendInfo(*cuda_)->gemm_plans, plans + 1);
  ASSERT_TRUE(cuda_->Synchronize().ok());
}

// ---- norms, elementwise ------------------------------------------------------------------------

TEST_P(CudaOpTest, RmsNormAndLayerNorm) {
  const GemmShape shapes[] = {{1, 1, 0},     {5, 7, 0},     {77, 1000, 0}, {51, 1024, 0},
                              {13, 2048, 0}, {3, 4304, 0},  {256, 1152, 0}, {2, 8200, 0}};
  for (const GemmShape& s : shapes) {
    const int64_t m = s.m, c = s.n;
    const std::string what = absl::StrCat("[", m, ", ", c, "]");
    const std::vector<float> x = Rand(m * c, 2.0f, 0.3f);
    {
      const std::vector<float> w = Rand(c, 0.1f);
      Tensor ref = HostF32({m, c}, std::vector<float>(m * c));
      ASSERT_TRUE(cpu_->RmsNorm(HostF32({m, c}, x), HostF32({c}, w), 1e-6f, ref).ok());
      Guarded out = Out({m, c});
      ASSERT_TRUE(cuda_->RmsNorm(Dev({m, c}, x), Dev({c}, w), 1e-6f, out.view).ok());
      EXPECT_LE(RelL2(ReadChecked(*cuda_, out, "RmsNorm " + what), HostValues(ref)), Tol()) << "RmsNorm " << what;
    }
    {
      const std::vector<float> w = Rand(c, 0.05f, 1.0f);
      const std::vector<float> b = Rand(c, 0.02f);
      Tensor ref = HostF32({m, c}, std::vector<float>(m * c));
      ASSERT_TRUE(cpu_->LayerNorm(HostF32({m, c}, x), HostF32({c}, w), HostF32({c}, b), 1e-6f, ref).ok());
      Guarded out = Out({m, c});
      ASSERT_TRUE(cuda_->LayerNorm(Dev({m, c}, x), Dev({c}, w), Dev({c}, b), 1e-6f, out.view).ok());
      EXPECT_LE(RelL2(ReadChecked(*cuda_, out, "LayerNorm " + what), HostValues(ref)), Tol()) << "LayerNorm " << what;
    }
  }
  // In place (out aliases x): the scalar kernel (300 columns) and bf16's vector kernel (1152).
  for (const int64_t c : {int64_t{300}, int64_t{1152}}) {
    const std::vector<float> x = Rand(9 * c);
    const std::vector<float> w = Rand(c, 0.1f);
    Tensor ref = HostF32({9, c}, std::vector<float>(9 * c));
    ASSERT_TRUE(cpu_->RmsNorm(HostF32({9, c}, x), HostF32({c}, w), 1e-6f, ref).ok());
    Guarded inout = MakeGuardedWith(*cuda_, dt(), {9, c}, x);
    ASSERT_TRUE(cuda_->RmsNorm(inout.view, Dev({c}, w), 1e-6f, inout.view).ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, inout, "RmsNorm in place"), HostValues(ref)), Tol()) << c;
  }
}

TEST_P(CudaOpTest, AddSameShapeAndRowBroadcast) {
  const std::vector<float> a = Rand(13 * 29), b = Rand(13 * 29), row = Rand(29);
  {
    Tensor ref = HostF32({13, 29}, std::vector<float>(13 * 29));
    ASSERT_TRUE(cpu_->Add(HostF32({13, 29}, a), HostF32({13, 29}, b), ref).ok());
    Guarded out = Out({13, 29});
    ASSERT_TRUE(cuda_->Add(Dev({13, 29}, a), Dev({13, 29}, b), out.view).ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, out, "Add"), HostValues(ref)), Tol());
  }
  {
    Tensor ref = HostF32({13, 29}, std::vector<float>(13 * 29));
    ASSERT_TRUE(cpu_->Add(HostF32({13, 29}, a), HostF32({29}, row), ref).ok());
    Guarded inout = MakeGuardedWith(*cuda_, dt(), {13, 29}, a);  // out aliases a
    ASSERT_TRUE(cuda_->Add(inout.view, Dev({29}, row), inout.view).ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, inout, "Add broadcast"), HostValues(ref)), Tol());
  }
  {
    const std::vector<float> a3 = Rand(2 * 3 * 5), b3 = Rand(2 * 3 * 5);
    Tensor ref = HostF32({2, 3, 5}, std::vector<float>(30));
    ASSERT_TRUE(cpu_->Add(HostF32({2, 3, 5}, a3), HostF32({2, 3, 5}, b3), ref).ok());
    Guarded out = Out({2, 3, 5});
    ASSERT_TRUE(cuda_->Add(Dev({2, 3, 5}, a3), Dev({2, 3, 5}, b3), out.view).ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, out, "Add rank 3"), HostValues(ref)), Tol());
  }
}

TEST_P(CudaOpTest, SplitQkvRopeIntoKvCacheRows) {
  struct Case {
    int64_t t;
    int nh, nkv, hd;
    bool rope;
  };
  // The copy-only splits of whole 16-byte units per head take the grid-stride kernel (HD 72 in both
  // dtypes, HD 12 in f32); the others, and every rotated split, the block per (row, head).
  const Case cases[] = {{7, 4, 1, 16, true},     {51, 8, 1, 256, true}, {5, 0, 1, 256, true},
                        {33, 16, 16, 72, false}, {9, 2, 2, 6, true},    {300, 8, 1, 256, true},
                        {11, 3, 1, 24, true},    {5, 2, 1, 12, false},  {256, 16, 16, 72, false}};
  for (const Case& c : cases) {
    const std::string what = absl::StrCat("T=", c.t, " NH=", c.nh, " NKV=", c.nkv, " HD=", c.hd, c.rope ? " rope" : "");
    const int64_t qw = int64_t{c.nh} * c.hd, kvw = int64_t{c.nkv} * c.hd, width = qw + 2 * kvw;
    const std::vector<float> qkv = Rand(c.t * width);
    std::vector<int32_t> pos(c.t);
    for (int32_t& p : pos) p = static_cast<int32_t>(rng_->NextU64() % 1000);
    Tensor rq = HostF32({c.t, qw}, std::vector<float>(c.t * qw)), rk = HostF32({c.t, kvw}, std::vector<float>(c.t * kvw)),
           rv = HostF32({c.t, kvw}, std::vector<float>(c.t * kvw));
    Tensor host_pos;
    if (c.rope) {
      host_pos = Tensor::Host(DType::kI32, {c.t}).value();
      std::memcpy(host_pos.raw(), pos.data(), pos.size() * 4);
    }
    ASSERT_TRUE(cpu_->SplitQkvRope(HostF32({c.t, width}, qkv), host_pos, c.nh, c.nkv, c.hd, 10000.0f, rq, rk, rv).ok())
        << what;
    // k and v are rows [2, 2 + T) of a cache of T + 3 rows: the other rows must stay untouched.
    Guarded q = Out({c.t, qw});
    Guarded k_cache = Out({c.t + 3, kvw});
    Guarded v_cache = Out({c.t + 3, kvw});
    const Tensor dev_pos = c.rope ? UploadRaw(*cuda_, DType::kI32, {c.t}, pos) : Tensor();
    const absl::Status st = cuda_->SplitQkvRope(Dev({c.t, width}, qkv), dev_pos, c.nh, c.nkv, c.hd, 10000.0f, q.view,
                                                k_cache.view.Slice(2, 2 + c.t), v_cache.view.Slice(2, 2 + c.t));
    ASSERT_TRUE(st.ok()) << what << ": " << st;
    if (qw > 0) {
      EXPECT_LE(RelL2(ReadChecked(*cuda_, q, what + " q"), HostValues(rq)), Tol()) << what;
    }
    ExpectCacheRows(k_cache, rk, c.t, kvw, what + " k");
    ExpectCacheRows(v_cache, rv, c.t, kvw, what + " v");
  }
}

// SplitQkvRopeScatter: the rows of a batch's stacked projection go to their episodes' cache rows
// (a permuted map into a cache twice as tall; the rows no entry names stay untouched), q in order;
// a map entry outside the cache drops that row's K/V.
TEST_P(CudaOpTest, SplitQkvRopeScatterWritesTheMappedCacheRows) {
  for (const auto& [t, nh, nkv, hd] : {std::tuple{51, 8, 1, 256}, std::tuple{37, 4, 2, 64}, std::tuple{9, 0, 1, 16}}) {
    const std::string what = absl::StrCat("T=", t, " NH=", nh, " NKV=", nkv, " HD=", hd);
    const int64_t qw = int64_t{nh} * hd, kvw = int64_t{nkv} * hd, width = qw + 2 * kvw, cap = 2 * t;
    const std::vector<float> qkv = Rand(t * width);
    std::vector<int32_t> pos(t), rows(t);
    for (int32_t& p : pos) p = static_cast<int32_t>(rng_->NextU64() % 1000);
    for (int i = 0; i < t; ++i) rows[i] = static_cast<int32_t>((i * 7 + 3) % cap);  // distinct: 7 is odd, cap even
    Tensor rq = HostF32({t, qw}, std::vector<float>(t * qw)), rk = HostF32({t, kvw}, std::vector<float>(t * kvw)),
           rv = HostF32({t, kvw}, std::vector<float>(t * kvw));
    Tensor host_pos = Tensor::Host(DType::kI32, {t}).value();
    std::memcpy(host_pos.raw(), pos.data(), pos.size() * 4);
    ASSERT_TRUE(cpu_->SplitQkvRope(HostF32({t, width}, qkv), host_pos, nh, nkv, hd, 10000.0f, rq, rk, rv).ok());
    Guarded q = Out({t, qw});
    Guarded k_cache = Out({cap, kvw});
    Guarded v_cache = Out({cap, kvw});
    const absl::Status st = cuda_->SplitQkvRopeScatter(Dev({t, width}, qkv), UploadRaw(*cuda_, DType::kI32, {t}, pos),
                                                       nh, nkv, hd, 10000.0f, q.view, k_cache.view, v_cache.view,
                                                       UploadRaw(*cuda_, DType::kI32, {t}, rows));
    ASSERT_TRUE(st.ok()) << what << ": " << st;
    if (qw > 0) {
      EXPECT_LE(RelL2(ReadChecked(*cuda_, q, what + " q"), HostValues(rq)), Tol()) << what;
    }
    for (const auto& [cache, ref, name] : {std::tuple{&k_cache, &rk, "k"}, std::tuple{&v_cache, &rv, "v"}}) {
      const std::vector<float> all = Download(*cuda_, cache->view);
      const std::vector<float> want = HostValues(*ref);
      std::vector<float> got(want.size());
      std::vector<bool> named(cap, false);
      for (int i = 0; i < t; ++i) {
        named[rows[i]] = true;
        std::copy_n(all.begin() + rows[i] * kvw, kvw, got.begin() + i * kvw);
      }
      EXPECT_LE(RelL2(got, want), Tol()) << what << " " << name;
      for (int64_t r = 0; r < cap; ++r) {
        if (!named[r]) {
          ASSERT_TRUE(std::isnan(all[r * kvw])) << what << " " << name << ": row " << r << " written";
        }
      }
      EXPECT_EQ(gpu_test::DamagedGuardBytes(*cuda_, *cache), 0u) << what;
    }
  }
  // An entry past the cache is dropped, not written out of bounds.
  Guarded k = Out({4, 16}), v = Out({4, 16});
  ASSERT_TRUE(cuda_->SplitQkvRopeScatter(Dev({2, 48}, Rand(2 * 48)), Tensor(), 1, 1, 16, 10000.0f,
                                         cuda_->Allocate(dt(), {2, 16}).value(), k.view, v.view,
                                         UploadRaw(*cuda_, DType::kI32, {2}, std::vector<int32_t>{1, 9}))
                  .ok());
  EXPECT_EQ(gpu_test::DamagedGuardBytes(*cuda_, k), 0u);
  EXPECT_EQ(gpu_test::DamagedGuardBytes(*cuda_, v), 0u);
  // Shapes: kv_rows must be i32 [T]; the caches at least T rows.
  EXPECT_EQ(cuda_->SplitQkvRopeScatter(Dev({2, 48}, Rand(2 * 48)), Tensor(), 1, 1, 16, 10000.0f,
                                       cuda_->Allocate(dt(), {2, 16}).value(), k.view, v.view,
                                       UploadRaw(*cuda_, DType::kI32, {3}, std::vector<int32_t>{0, 1, 2}))
                .code(),
            absl::StatusCode::kInvalidArgument);
}

// RopeTable's rotations match the CPU's (the device's double pow differs from the host's in the
// last bits, which angles of up to 1000 rad carry into cos / sin at ~1e-13: H100, session 7),
// SplitQkvRope reading them gives bit for bit what it computes from the positions, and
// RmsNormQkvRope with a table matches the reference.
TEST_P(CudaOpTest, RopeTableRotationsAreTheSplitsOwn) {
  for (auto [t, nh, nkv, hd] : {std::tuple<int64_t, int, int, int>{51, 8, 1, 256}, {304, 8, 1, 256}, {9, 2, 2, 6}}) {
    const std::string what = absl::StrCat("T=", t, " NH=", nh, " NKV=", nkv, " HD=", hd);
    std::vector<int32_t> pos(t);
    for (int32_t& p : pos) p = static_cast<int32_t>(rng_->NextU64() % 1000);
    const int64_t bytes = Backend::RopeTableBytes(hd);
    Tensor host_pos = Tensor::Host(DType::kI32, {t}).value();
    std::memcpy(host_pos.raw(), pos.data(), pos.size() * 4);
    Tensor host_table = Tensor::Host(DType::kU8, {t, bytes}).value();
    ASSERT_TRUE(cpu_->RopeTable(host_pos, hd, 10000.0f, host_table).ok());
    const Tensor dev_pos = UploadRaw(*cuda_, DType::kI32, {t}, pos);
    Tensor table = cuda_->Allocate(DType::kU8, {t, bytes}).value();
    ASSERT_TRUE(cuda_->RopeTable(dev_pos, hd, 10000.0f, table).ok()) << what;
    Tensor back = Tensor::Host(DType::kU8, {t, bytes}).value();
    ASSERT_TRUE(cuda_->CopyToHost(table, back).ok());
    const double* got = static_cast<const double*>(back.raw());
    const double* want = static_cast<const double*>(host_table.raw());
    for (int64_t e = 0; e < t * hd; ++e) ASSERT_NEAR(got[e], want[e], 1e-11) << what << " entry " << e;

    const int64_t qw = int64_t{nh} * hd, kvw = int64_t{nkv} * hd, width = qw + 2 * kvw;
    const Tensor qkv = Dev({t, width}, Rand(t * width));
    std::vector<float> from_positions[3], from_table[3];
    for (int use_table = 0; use_table < 2; ++use_table) {
      Tensor q = cuda_->Allocate(dt(), {t, qw}).value(), k = cuda_->Allocate(dt(), {t, kvw}).value(),
             v = cuda_->Allocate(dt(), {t, kvw}).value();
      ASSERT_TRUE(cuda_->SplitQkvRope(qkv, use_table ? table : dev_pos, nh, nkv, hd, 10000.0f, q, k, v).ok()) << what;
      std::vector<float>* out = use_table ? from_table : from_positions;
      out[0] = Download(*cuda_, q);
      out[1] = Download(*cuda_, k);
      out[2] = Download(*cuda_, v);
    }
    for (int i = 0; i < 3; ++i) EXPECT_EQ(from_table[i], from_positions[i]) << what << " output " << i;

    // RmsNormQkvRope with the table against the reference's norm, GEMM and split from positions.
    const int64_t kdim = 64;
    const std::vector<float> x = Rand(t * kdim, 2.0f), norm_w = Rand(kdim, 0.1f), w = Rand(width * kdim, 0.2f);
    Tensor rq = HostF32({t, qw}, std::vector<float>(t * qw)), rk = HostF32({t, kvw}, std::vector<float>(t * kvw)),
           rv = HostF32({t, kvw}, std::vector<float>(t * kvw));
    ASSERT_TRUE(cpu_->RmsNormQkvRope(HostF32({t, kdim}, x), HostF32({kdim}, norm_w), 1e-6f, HostF32({width, kdim}, w),
                                     host_pos, nh, nkv, hd, 10000.0f, rq, rk, rv)
                    .ok());
    Guarded q = Out({t, qw}), k = Out({t, kvw}), v = Out({t, kvw});
    ASSERT_TRUE(cuda_->RmsNormQkvRope(Dev({t, kdim}, x), Dev({kdim}, norm_w), 1e-6f, Dev({width, kdim}, w), table, nh,
                                      nkv, hd, 10000.0f, q.view, k.view, v.view)
                    .ok())
        << what;
    EXPECT_LE(RelL2(ReadChecked(*cuda_, q, what + " q"), HostValues(rq)), Tol()) << what;
    EXPECT_LE(RelL2(ReadChecked(*cuda_, k, what + " k"), HostValues(rk)), Tol()) << what;
    EXPECT_LE(RelL2(ReadChecked(*cuda_, v, what + " v"), HostValues(rv)), Tol()) << what;
  }
  // A table of another head dim is refused.
  Tensor table = cuda_->Allocate(DType::kU8, {4, Backend::RopeTableBytes(8)}).value();
  ASSERT_TRUE(cuda_->RopeTable(UploadRaw(*cuda_, DType::kI32, {4}, std::vector<int32_t>{0, 1, 2, 3}), 8, 10000.0f,
                               table)
                  .ok());
  EXPECT_EQ(cuda_->SplitQkvRope(Dev({4, 48}, Rand(4 * 48)), table, 1, 1, 16, 10000.0f, cuda_->Allocate(dt(), {4, 16}).value(),
                                cuda_->Allocate(dt(), {4, 16}).value(), cuda_->Allocate(dt(), {4, 16}).value())
                .code(),
            absl::StatusCode::kInvalidArgument);
}

TEST_P(CudaOpTest, GeluTanhGateAndActivations) {
  // Widths that are a multiple of the 16-byte vector take the vector kernel (the prefix's
  // 304 x 16384 among them), the others the scalar one.
  for (auto [m, f] : {std::pair<int64_t, int64_t>{1, 1}, {5, 7}, {3, 12}, {51, 4096}, {300, 128}, {304, 16384}}) {
    const std::vector<float> gu = Rand(m * 2 * f, 1.5f);
    Tensor ref = HostF32({m, f}, std::vector<float>(m * f));
    ASSERT_TRUE(cpu_->GeluTanhGate(HostF32({m, 2 * f}, gu), ref).ok());
    Guarded out = Out({m, f});
    ASSERT_TRUE(cuda_->GeluTanhGate(Dev({m, 2 * f}, gu), out.view).ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, out, "GeluTanhGate"), HostValues(ref)), Tol()) << m << "x" << f;
  }
  for (GemmEpilogue act : {GemmEpilogue::kNone, GemmEpilogue::kGeluTanh, GemmEpilogue::kSilu}) {
    for (bool in_place : {false, true}) {
      const std::vector<float> x = Rand(1001, 3.0f);
      Tensor ref = HostF32({7, 143}, std::vector<float>(1001));
      ASSERT_TRUE(cpu_->Activation(HostF32({7, 143}, x), act, ref).ok());
      Guarded out = in_place ? MakeGuardedWith(*cuda_, dt(), {7, 143}, x) : Out({7, 143});
      ASSERT_TRUE(cuda_->Activation(in_place ? out.view : Dev({7, 143}, x), act, out.view).ok());
      EXPECT_LE(RelL2(ReadChecked(*cuda_, out, EpilogueName(act)), HostValues(ref)), Tol())
          << EpilogueName(act) << (in_place ? " in place" : "");
    }
  }
}

TEST_P(CudaOpTest, SoftmaxRowsIncludingMaskedOnes) {
  const int64_t r = 37, n = 301;
  std::vector<float> x = RandF32(r * n, 4.0f);
  for (int64_t j = 0; j < n; j += 3) x[5 * n + j] = -INFINITY;  // partly masked row
  for (int64_t j = 0; j < n; ++j) x[11 * n + j] = -INFINITY;     // fully masked row: zeros
  Tensor ref = HostF32({r, n}, std::vector<float>(r * n));
  ASSERT_TRUE(cpu_->Softmax(HostF32({r, n}, x), ref).ok());
  Guarded out = MakeGuarded(*cuda_, DType::kF32, {r, n});
  ASSERT_TRUE(cuda_->Softmax(DevF32({r, n}, x), out.view).ok());
  const std::vector<float> got = ReadChecked(*cuda_, out, "Softmax");
  EXPECT_LE(RelL2(got, HostValues(ref)), 1e-5);
  for (int64_t j = 0; j < n; ++j) EXPECT_EQ(got[11 * n + j], 0.0f);
}

TEST_P(CudaOpTest, EulerUpdateIsExact) {
  const std::vector<float> x = RandF32(50 * 32), v = RandF32(50 * 32);
  Tensor ref = HostF32({50, 32}, x);
  ASSERT_TRUE(cpu_->EulerUpdate(ref, HostF32({50, 32}, v), -0.1f).ok());
  Guarded dx = MakeGuardedWith(*cuda_, DType::kF32, {50, 32}, x);
  ASSERT_TRUE(cuda_->EulerUpdate(dx.view, DevF32({50, 32}, v), -0.1f).ok());
  EXPECT_EQ(ReadChecked(*cuda_, dx, "EulerUpdate"), HostValues(ref));
}

TEST_P(CudaOpTest, TimeEmbedding) {
  for (int64_t dim : {2, 8, 1024, 2048}) {
    std::vector<float> times = RandF32(11);
    for (float& t : times) t = std::fabs(t) / 3.0f;
    times[0] = 1.0f;
    times[1] = 0.0f;
    Tensor ref = HostF32({11, dim}, std::vector<float>(11 * dim));
    ASSERT_TRUE(cpu_->TimeEmbedding(HostF32({11}, times), 4e-3f, 4.0f, ref).ok());
    Guarded out = Out({11, dim});
    ASSERT_TRUE(cuda_->TimeEmbedding(DevF32({11}, times), 4e-3f, 4.0f, out.view).ok());
    EXPECT_LE(RelL2(ReadChecked(*cuda_, out, "TimeEmbedding"), HostValues(ref)), dt() == DType::kF32 ? 1e-6 : 1e-2)
        << "dim " << dim;
  }
}

// ---- images --------------------------------------------------------------------------------------

TEST_P(CudaOpTest, ResizeWithPadMatchesTheReferenceExactly) {
  struct Case {
    int64_t h, w, s;
  };
  const Case cases[] = {{1, 1, 32},    {32, 32, 32},   {37, 45, 32},  {480, 640, 224}, {224, 224, 224},
                        {100, 7, 224}, {3, 500, 224}, {255, 256, 224}, {27, 41, 32}};
  for (const Case& c : cases) {
    const std::string what = absl::StrCat(c.h, "x", c.w, " -> ", c.s);
    std::vector<uint8_t> rgb(static_cast<size_t>(c.h * c.w * 3));
    for (uint8_t& px : rgb) px = static_cast<uint8_t>(rng_->NextU64() & 0xff);
    Tensor host_rgb = Tensor::Host(DType::kU8, {c.h, c.w, 3}).value();
    std::memcpy(host_rgb.raw(), rgb.data(), rgb.size());
    Tensor ref = HostF32({3, c.s, c.s}, std::vector<float>(3 * c.s * c.s));
    ASSERT_TRUE(cpu_->ResizeWithPad(host_rgb, ref).ok()) << what;
    Guarded out = MakeGuarded(*cuda_, DType::kF32, {3, c.s, c.s});
    ASSERT_TRUE(cuda_->ResizeWithPad(UploadRaw(*cuda_, DType::kU8, {c.h, c.w, 3}, rgb), out.view).ok()) << what;
    const std::vector<float> got = ReadChecked(*cuda_, out, what);
    const std::vector<float> want = HostValues(ref);
    size_t differ = 0;
    for (size_t i = 0; i < got.size(); ++i) differ += got[i] != want[i];
    EXPECT_EQ(differ, 0u) << what << ": pixels differing from the CPU reference (rel L2 " << RelL2(got, want) << ")";
  }
}

TEST_P(CudaOpTest, PatchEmbed) {
  struct Case {
    int64_t n, s, p, d;
  };
  for (const Case& c : {Case{1, 32, 8, 48}, Case{2, 28, 14, 5}, Case{3, 224, 14, 1152}}) {
    const std::string what = absl::StrCat("N=", c.n, " S=", c.s, " p=", c.p, " D=", c.d);
    const int64_t tokens = (c.s / c.p) * (c.s / c.p);
    std::vector<float> images = RandF32(c.n * 3 * c.s * c.s);
    for (float& v : images) v = std::tanh(v);  // in [-1, 1] as preprocessing leaves them
    const std::vector<float> w = Rand(c.d * 3 * c.p * c.p, 1.0f / std::sqrt(3.0f * c.p * c.p));
    const std::vector<float> b = Rand(c.d, 0.02f), pos = Rand(tokens * c.d, 0.02f);
    Tensor ref = HostF32({c.n * tokens, c.d}, std::vector<float>(c.n * tokens * c.d));
    ASSERT_TRUE(cpu_->PatchEmbed(HostF32({c.n, 3, c.s, c.s}, images), HostF32({c.d, 3, c.p, c.p}, w),
                                 HostF32({c.d}, b), HostF32({tokens, c.d}, pos), ref)
                    .ok());
    Guarded out = Out({c.n * tokens, c.d});
    ASSERT_TRUE(cuda_->PatchEmbed(DevF32({c.n, 3, c.s, c.s}, images), Dev({c.d, 3, c.p, c.p}, w), Dev({c.d}, b),
                                  Dev({tokens, c.d}, pos), out.view)
                    .ok())
        << what;
    EXPECT_LE(RelL2(ReadChecked(*cuda_, out, what), HostValues(ref)), Tol()) << what;
  }
}

// ---- graphs --------------------------------------------------------------------------------------

// A small chain of ops touching GEMM (with cuBLASLt workspace), norms, RoPE, both attentions
// (scratch) and elementwise kernels.
struct Chain {
  Tensor x, w1, b1, norm_w, qkv_w, positions, kv_len, key_valid;
  Tensor h, normed, qkv, q, k, v, attn_naive, attn_fused, out;
};

Chain MakeChain(Backend& cuda, Rng& rng, DType dtype) {
  const int64_t t = 40, c = 64, nh = 4, hd = 16;
  Chain ch;
  auto rand = [&](size_t n, float sd) { return AsStored(RandomValues(rng, n, sd), dtype); };
  ch.x = Upload(cuda, dtype, {t, c}, rand(t * c, 1.0f));
  ch.w1 = Upload(cuda, dtype, {c, c}, rand(c * c, 0.125f));
  ch.b1 = Upload(cuda, dtype, {c}, rand(c, 0.1f));
  ch.norm_w = Upload(cuda, dtype, {c}, rand(c, 0.1f));
  ch.qkv_w = Upload(cuda, dtype, {(nh + 2) * hd, c}, rand((nh + 2) * hd * c, 0.125f));
  std::vector<int32_t> pos(t), len(t);
  std::vector<uint8_t> valid(t, 1);
  for (int64_t i = 0; i < t; ++i) {
    pos[i] = static_cast<int32_t>(i);
    len[i] = i < 30 ? 30 : static_cast<int32_t>(t);
  }
  valid[3] = 0;
  ch.positions = UploadRaw(cuda, DType::kI32, {t}, pos);
  ch.kv_len = UploadRaw(cuda, DType::kI32, {t}, len);
  ch.key_valid = UploadRaw(cuda, DType::kU8, {t}, valid);
  for (Tensor* p : {&ch.h, &ch.normed}) *p = cuda.Allocate(dtype, {t, c}).value();
  ch.qkv = cuda.Allocate(dtype, {t, (nh + 2) * hd}).value();
  ch.q = cuda.Allocate(dtype, {t, nh * hd}).value();
  ch.k = cuda.Allocate(dtype, {t, hd}).value();
  ch.v = cuda.Allocate(dtype, {t, hd}).value();
  ch.attn_naive = cuda.Allocate(dtype, {t, nh * hd}).value();
  ch.attn_fused = cuda.Allocate(dtype, {t, nh * hd}).value();
  ch.out = cuda.Allocate(dtype, {t, nh * hd}).value();
  return ch;
}

absl::Status RunChain(Backend& cuda, const Chain& ch) {
  BLURR_RETURN_IF_ERROR(cuda.Gemm(ch.x, ch.w1, ch.b1, GemmEpilogue::kGeluTanh, GemmOutput::kOverwrite, ch.h));
  BLURR_RETURN_IF_ERROR(cuda.Gemm(ch.x, ch.w1, Tensor(), GemmEpilogue::kNone, GemmOutput::kAccumulate, ch.h));
  BLURR_RETURN_IF_ERROR(cuda.RmsNorm(ch.h, ch.norm_w, 1e-6f, ch.normed));
  BLURR_RETURN_IF_ERROR(cuda.Gemm(ch.normed, ch.qkv_w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, ch.qkv));
  BLURR_RETURN_IF_ERROR(cuda.SplitQkvRope(ch.qkv, ch.positions, 4, 1, 16, 10000.0f, ch.q, ch.k, ch.v));
  const AttentionMask mask{ch.kv_len, ch.key_valid};
  BLURR_RETURN_IF_ERROR(cuda.Attention(ch.q, ch.k, ch.v, mask, 4, 1, 16, 0.25f, AttentionImpl::kNaive, ch.attn_naive));
  BLURR_RETURN_IF_ERROR(cuda.Attention(ch.q, ch.k, ch.v, mask, 4, 1, 16, 0.25f, AttentionImpl::kFused, ch.attn_fused));
  return cuda.Add(ch.attn_naive, ch.attn_fused, ch.out);
}

TEST_P(CudaOpTest, GraphReplayEqualsDirectExecution) {
  const Chain ch = MakeChain(*cuda_, *rng_, dt());
  ASSERT_TRUE(RunChain(*cuda_, ch).ok());
  const std::vector<float> direct = Download(*cuda_, ch.out);
  ASSERT_EQ(gpu_test::CountNonFinite(direct), 0u);

  // Poison the output, record the chain: nothing runs while capturing.
  const std::vector<float> nan(direct.size(), NAN);
  ASSERT_TRUE(cuda_->CopyFromHost(HostF32(ch.out.shape(), nan), ch.out).ok());
  ASSERT_TRUE(cuda_->BeginCapture().ok());
  ASSERT_TRUE(RunChain(*cuda_, ch).ok());
  auto graph = cuda_->EndCapture();
  ASSERT_TRUE(graph.ok()) << graph.status();
  EXPECT_EQ(gpu_test::CountNonFinite(Download(*cuda_, ch.out)), direct.size()) << "capture ran the ops";

  ASSERT_TRUE(cuda_->Replay(**graph).ok());
  EXPECT_EQ(Download(*cuda_, ch.out), direct) << "replay differs from direct execution";

  // New inputs in the same buffers: a replay equals a direct run on them.
  ASSERT_TRUE(cuda_->CopyFromHost(HostF32(ch.x.shape(), Rand(ch.x.numel())), ch.x).ok());
  ASSERT_TRUE(cuda_->Replay(**graph).ok());
  ASSERT_TRUE(cuda_->Replay(**graph).ok());  // replays are idempotent here (the chain rewrites h first)
  const std::vector<float> replayed = Download(*cuda_, ch.out);
  ASSERT_TRUE(RunChain(*cuda_, ch).ok());
  EXPECT_EQ(replayed, Download(*cuda_, ch.out));
  EXPECT_NE(replayed, direct);
}

TEST_P(CudaOpTest, TimeMarksAreEventsReadAfterTheStreamPassesThem) {
  // Two marks around real work: the elapsed time is read on the device's clock once synchronized.
  ASSERT_TRUE(cuda_->MarkTime(1).ok());
  const Tensor x = Dev({64, 256}, Rand(64 * 256));
  const Tensor w = Dev({512, 256}, Rand(512 * 256));
  const Tensor y = Dev({64, 512}, std::vector<float>(64 * 512, 0.0f));
  for (int i = 0; i < 8; ++i) {
    ASSERT_TRUE(cuda_->Gemm(x, w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y).ok());
  }
  ASSERT_TRUE(cuda_->MarkTime(2).ok());
  ASSERT_TRUE(cuda_->Synchronize().ok());
  auto elapsed = cuda_->SecondsBetween(1, 2);
  ASSERT_TRUE(elapsed.ok()) << elapsed.status();
  EXPECT_GT(*elapsed, 0.0);
  EXPECT_LT(*elapsed, 10.0);
  EXPECT_EQ(cuda_->SecondsBetween(1, 7).status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(cuda_->MarkTime(Backend::kTimeSlots).code(), absl::StatusCode::kInvalidArgument);
}

TEST_P(CudaOpTest, CaptureRejectsAllocationHostCopiesSyncAndNesting) {
  auto t = std::make_unique<Tensor>(Dev({4, 4}, Rand(16)));
  ASSERT_TRUE(cuda_->BeginCapture().ok());
  EXPECT_EQ(cuda_->BeginCapture().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(cuda_->Allocate(dt(), {4}).status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(cuda_->CopyFromHost(HostF32({4, 4}, RandF32(16)), *t).code(), absl::StatusCode::kFailedPrecondition);
  const std::vector<float> bytes(16);
  EXPECT_EQ(cuda_->CopyBytesFromHost(bytes.data(), *t).code(), absl::StatusCode::kFailedPrecondition);
  Tensor host = Tensor::Host(DType::kF32, {4, 4}).value();
  EXPECT_EQ(cuda_->CopyToHost(*t, host).code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(cuda_->Synchronize().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_EQ(cuda_->MarkTime(0).code(), absl::StatusCode::kFailedPrecondition);
  // Freeing a tensor during capture is deferred, not recorded.
  t.reset();
  auto graph = cuda_->EndCapture();
  ASSERT_TRUE(graph.ok()) << graph.status();
  EXPECT_EQ(cuda_->EndCapture().status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_TRUE(cuda_->Replay(**graph).ok());
  EXPECT_TRUE(cuda_->Synchronize().ok());

  // A graph of another backend is refused.
  auto other = CreateCudaBackend(0, dt());
  ASSERT_TRUE(other.ok());
  ASSERT_TRUE((*other)->BeginCapture().ok());
  auto foreign = (*other)->EndCapture();
  ASSERT_TRUE(foreign.ok());
  EXPECT_EQ(cuda_->Replay(**foreign).code(), absl::StatusCode::kInvalidArgument);
}

// Scratch grows outside capture only; an op that would need more inside a capture says so.
TEST_P(CudaOpTest, ScratchCannotGrowDuringCapture) {
  const int64_t t = 1100, nh = 8, hd = 16;  // naive scores 8 x 1100 x 1100 x 4 bytes > the initial 32 MiB
  const Tensor q = Dev({t, nh * hd}, Rand(t * nh * hd)), k = Dev({t, hd}, Rand(t * hd)), v = Dev({t, hd}, Rand(t * hd));
  const Tensor kv_len = UploadRaw(*cuda_, DType::kI32, {t}, std::vector<int32_t>(t, static_cast<int32_t>(t)));
  Tensor out = cuda_->Allocate(dt(), {t, nh * hd}).value();
  const AttentionMask mask{kv_len, Tensor()};
  ASSERT_LT(GetCudaBackendInfo(*cuda_)->scratch_bytes, static_cast<size_t>(nh * t * t) * sizeof(float));
  ASSERT_TRUE(cuda_->BeginCapture().ok());
  const absl::Status in_capture = cuda_->Attention(q, k, v, mask, nh, 1, hd, 0.25f, AttentionImpl::kNaive, out);
  EXPECT_EQ(in_capture.code(), absl::StatusCode::kFailedPrecondition) << in_capture;
  EXPECT_THAT(std::string(in_capture.message()), HasSubstr("scratch"));
  ASSERT_TRUE(cuda_->EndCapture().ok());
  ASSERT_TRUE(cuda_->Attention(q, k, v, mask, nh, 1, hd, 0.25f, AttentionImpl::kNaive, out).ok());
  const std::vector<float> direct = Download(*cuda_, out);
  ASSERT_TRUE(cuda_->BeginCapture().ok());
  ASSERT_TRUE(cuda_->Attention(q, k, v, mask, nh, 1, hd, 0.25f, AttentionImpl::kNaive, out).ok());
  auto graph = cuda_->EndCapture();
  ASSERT_TRUE(graph.ok()) << graph.status();
  ASSERT_TRUE(cuda_->CopyFromHost(HostF32(out.shape(), std::vector<float>(out.numel(), NAN)), out).ok());
  ASSERT_TRUE(cuda_->Replay(**graph).ok());
  EXPECT_EQ(Download(*cuda_, out), direct);
}

// ---- argument errors -------------------------------------------------------------------------------

TEST_P(CudaOpTest, BadArgumentsAreInvalidArgumentNamingTheOp) {
  const Tensor x = Dev({4, 8}, Rand(32)), w = Dev({6, 8}, Rand(48));
  Tensor y = cuda_->Allocate(dt(), {4, 6}).value();
  auto expect_invalid = [](const absl::Status& s, const char* op) {
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_THAT(std::string(s.message()), HasSubstr(op)) << s;
  };
  expect_invalid(cuda_->Gemm(x, Dev({6, 7}, Rand(42)), Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
                 "Gemm");
  expect_invalid(cuda_->Gemm(x, w, Dev({5}, Rand(5)), GemmEpilogue::kNone, GemmOutput::kOverwrite, y), "Gemm");
  expect_invalid(cuda_->Gemm(x, w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite,
                             cuda_->Allocate(dt(), {4, 5}).value()),
                 "Gemm");
  expect_invalid(cuda_->Gemm(x, w, Tensor(), GemmEpilogue::kSilu, GemmOutput::kAccumulate, y), "Gemm");
  expect_invalid(cuda_->Gemm(HostF32({4, 8}, RandF32(32)), w, Tensor(), GemmEpilogue::kNone, GemmOutput::kOverwrite, y),
                 "Gemm");  // a host tensor
  expect_invalid(cuda_->RmsNorm(x, Dev({7}, Rand(7)), 1e-6f, cuda_->Allocate(dt(), {4, 8}).value()), "RmsNorm");
  expect_invalid(cuda_->RmsNorm(x, Dev({8}, Rand(8)), -1.0f, cuda_->Allocate(dt(), {4, 8}).value()), "RmsNorm");
  expect_invalid(cuda_->Add(x, Dev({3}, Rand(3)), cuda_->Allocate(dt(), {4, 8}).value()), "Add");
  expect_invalid(cuda_->Softmax(x.dtype() == DType::kF32 ? Dev({4}, Rand(4)) : x, cuda_->Allocate(DType::kF32, {4, 8}).value()),
                 "Softmax");
  expect_invalid(cuda_->GeluTanhGate(Dev({4, 7}, Rand(28)), cuda_->Allocate(dt(), {4, 3}).value()), "GeluTanhGate");
  expect_invalid(cuda_->EulerUpdate(DevF32({2, 3}, RandF32(6)), DevF32({3, 2}, RandF32(6)), 0.1f), "EulerUpdate");
  expect_invalid(cuda_->TimeEmbedding(DevF32({3}, RandF32(3)), 4e-3f, 4.0f, cuda_->Allocate(dt(), {3, 5}).value()),
                 "TimeEmbedding");
  expect_invalid(cuda_->ResizeWithPad(UploadRaw(*cuda_, DType::kU8, {2, 2, 3}, std::vector<uint8_t>(12)),
                                      cuda_->Allocate(DType::kF32, {3, 4, 5}).value()),
                 "ResizeWithPad");
  expect_invalid(cuda_->PatchEmbed(DevF32({1, 3, 30, 30}, RandF32(2700)), Dev({4, 3, 8, 8}, Rand(768)), Dev({4}, Rand(4)),
                                   Dev({9, 4}, Rand(36)), cuda_->Allocate(dt(), {9, 4}).value()),
                 "PatchEmbed");
  // SplitQkvRope: odd head dim with RoPE, wrong k rows.
  const Tensor pos = UploadRaw(*cuda_, DType::kI32, {2}, std::vector<int32_t>{0, 1});
  expect_invalid(cuda_->SplitQkvRope(Dev({2, 15}, Rand(30)), pos, 1, 1, 5, 10000.0f, cuda_->Allocate(dt(), {2, 5}).value(),
                                     cuda_->Allocate(dt(), {2, 5}).value(), cuda_->Allocate(dt(), {2, 5}).value()),
                 "SplitQkvRope");
  expect_invalid(cuda_->SplitQkvRope(Dev({2, 48}, Rand(96)), pos, 1, 1, 16, 10000.0f,
                                     cuda_->Allocate(dt(), {2, 16}).value(), cuda_->Allocate(dt(), {3, 16}).value(),
                                     cuda_->Allocate(dt(), {2, 16}).value()),
                 "SplitQkvRope");
  // The wrong dtype for the backend.
  const DType other = dt() == DType::kF32 ? DType::kBF16 : DType::kF32;
  const Tensor x_other = Upload(*cuda_, other, {4, 8}, Rand(32));
  expect_invalid(cuda_->RmsNorm(x_other, Dev({8}, Rand(8)), 1e-6f, cuda_->Allocate(dt(), {4, 8}).value()), "RmsNorm");
}

// A kernel that faults leaves a sticky error: it is reported (by the op that notices it and by
// every later call), never hidden. Runs in a child process: the fault poisons the CUDA context.
TEST(CudaStickyErrorTest, AFaultIsReportedAndPoisonsTheBackend) {
  BLURR_SKIP_WITHOUT_CUDA();
  GTEST_FLAG_SET(death_test_style, "threadsafe");
  EXPECT_EXIT(
      {
        auto backend = CreateCudaBackend(0, DType::kF32).value();
        // A tensor pointing at unmapped device memory.
        auto bogus = WrapStorage(reinterpret_cast<void*>(uintptr_t{0x1000}), 1 << 20, Device::Cuda(0), nullptr);
        const Tensor x = Tensor::FromStorage(bogus, 0, DType::kF32, {64, 1024}).value();
        Tensor w = backend->Allocate(DType::kF32, {1024}).value();
        Tensor out = backend->Allocate(DType::kF32, {64, 1024}).value();
        const absl::Status launched = backend->RmsNorm(x, w, 1e-6f, out);
        const absl::Status synced = backend->Synchronize();
        const absl::Status later = backend->RmsNorm(out, w, 1e-6f, out);
        // An unmapped address faults as an illegal address (or, on some drivers, a launch failure).
        const std::string sync_message(synced.message());
        const bool ok = launched.ok() && synced.code() == absl::StatusCode::kInternal &&
                        (sync_message.find("cudaErrorIllegalAddress") != std::string::npos ||
                         sync_message.find("cudaErrorLaunchFailure") != std::string::npos) &&
                        later.code() == absl::StatusCode::kInternal &&
                        std::string(later.message()).find("unusable") != std::string::npos;
        std::fprintf(stderr, "launched: %s\nsynced: %s\nlater: %s\n", launched.ToString().c_str(),
                     synced.ToString().c_str(), later.ToString().c_str());
        std::fflush(stderr);
        std::_Exit(ok ? 0 : 1);
      },
      ::testing::ExitedWithCode(0), "synced: INTERNAL");
}

}  // namespace
}  // namespace blurr
