// gpu::SmallMGemm (kernels/gemm_smallm.cu, the action expert's few-row GEMMs) against a double
// reference on fresh random bf16 inputs: the K-sliced fp32 partials at the expert's shapes (q|k|v,
// o, down) and at small awkward ones (1, 17, 64 rows), and the gated form (gelu_tanh(gate) * up,
// each rounded to bf16 as a GEMM's output would be) at the expert's MLP and small shapes. The
// kernel reads its activations only after the kernel ahead has finished (griddepcontrol.wait):
// every case produces x with a kernel (Convert f32 -> bf16) right before it, on the same stream,
// eagerly and in a CUDA graph, over an x that held NaN before. Nothing outside the output is
// written. The rotated form (q|k|v split and rotated in the epilogue) is bitwise the one-slice
// partials form followed by SplitQkvRopeOfPartials, from a RoPE table and from positions. Which
// shapes the kernel takes and how many K-slices the planner gives the expert's.
//
// Every test skips when no CUDA device is present.
#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "engine/backend/cuda/kernels/kernels.h"
#include "engine/core/dtype.h"
#include "engine/core/random.h"
#include "gpu_test_util.h"

namespace blurr {
namespace {

using gpu_test::AsStored;
using gpu_test::RandomValues;

constexpr uint8_t kPoison = 0xFF;  // an f32 or bf16 NaN in every element
constexpr size_t kGuard = 256;     // bytes after an output that must stay poisoned

#define CUDA_OK(expr) ASSERT_EQ((expr), cudaSuccess) << #expr

struct DeviceBuffer {
  void* p = nullptr;
  size_t bytes = 0;
  DeviceBuffer(size_t n, uint8_t fill) : bytes(n) {
    EXPECT_EQ(cudaMalloc(&p, n), cudaSuccess);
    EXPECT_EQ(cudaMemset(p, fill, n), cudaSuccess);
  }
  ~DeviceBuffer() { (void)cudaFree(p); }
  DeviceBuffer(const DeviceBuffer&) = delete;
  DeviceBuffer& operator=(const DeviceBuffer&) = delete;
  template <typename T>
  T* as() const {
    return static_cast<T*>(p);
  }
};

double GeluTanhRef(double v) {
  return 0.5 * v * (1.0 + std::tanh(0.7978845608028654 * (v + 0.044715 * v * v * v)));
}

float RoundBf16(float v) { return __bfloat162float(__float2bfloat16_rn(v)); }

struct Case {
  int64_t m, n, k;
  int splits;
  bool gated;
  int tile_n = 64;
  std::string Name() const {
    return absl::StrCat(gated ? "gated " : "", m, "x", n, "x", k, " S=", splits, " tile ", tile_n);
  }
};

// x (f32 staging, converted on the stream right before the GEMM), w (bf16), the output (poisoned,
// with a guard), and the double reference of every K-slice.
struct Problem {
  std::vector<float> x, w;
  DeviceBuffer x_f32, x_bf16, w_bf16, out;
  size_t out_bytes;
  Problem(const Case& c, Rng& rng)
      : x(AsStored(RandomValues(rng, static_cast<size_t>(c.m * c.k), 1.0f, 0.05f), DType::kBF16)),
        w(AsStored(RandomValues(rng, static_cast<size_t>(c.n * c.k), 1.0f / std::sqrt(static_cast<float>(c.k))),
                   DType::kBF16)),
        x_f32(x.size() * sizeof(float), 0),
        x_bf16(x.size() * sizeof(__nv_bfloat16), kPoison),
        w_bf16(w.size() * sizeof(__nv_bfloat16), 0),
        out(OutBytes(c) + kGuard, kPoison),
        out_bytes(OutBytes(c)) {
    std::vector<__nv_bfloat16> wb(w.size());
    for (size_t i = 0; i < w.size(); ++i) wb[i] = __float2bfloat16_rn(w[i]);
    EXPECT_EQ(cudaMemcpy(x_f32.p, x.data(), x.size() * sizeof(float), cudaMemcpyHostToDevice), cudaSuccess);
    EXPECT_EQ(cudaMemcpy(w_bf16.p, wb.data(), wb.size() * sizeof(__nv_bfloat16), cudaMemcpyHostToDevice),
              cudaSuccess);
  }
  static size_t OutBytes(const Case& c) {
    return c.gated ? static_cast<size_t>(c.m * c.n / 2) * sizeof(__nv_bfloat16)
                   : static_cast<size_t>(c.splits * c.m * c.n) * sizeof(float);
  }
  gpu::SmallMGemmArgs Args(const Case& c) const {
    gpu::SmallMGemmArgs a;
    a.x = x_bf16.as<const __nv_bfloat16>();
    a.w = w_bf16.as<const __nv_bfloat16>();
    a.m = c.m;
    a.n = c.n;
    a.k = c.k;
    a.splits = c.splits;
    a.tile_n = c.tile_n;
    if (c.gated) {
      a.f = c.n / 2;
      a.out = out.as<__nv_bfloat16>();
    } else {
      a.partials = out.as<float>();
    }
    return a;
  }
  // Sum over K-slice s of x[r, :] w[col, :] in double, and the sum of |terms| (the rounding scale).
  void Dot(const Case& c, int64_t r, int64_t col, int s, double* sum, double* scale) const {
    const int64_t ks = c.k / c.splits;
    *sum = 0;
    *scale = 0;
    for (int64_t i = s * ks; i < (s + 1) * ks; ++i) {
      const double term =
          static_cast<double>(x[static_cast<size_t>(r * c.k + i)]) * w[static_cast<size_t>(col * c.k + i)];
      *sum += term;
      *scale += std::fabs(term);
    }
  }
};

// Enqueues Convert (the kernel ahead, writing x) and the GEMM of `a` (p.Args(c) by default) on
// `stream`.
cudaError_t Enqueue(const Case& c, const Problem& p, cudaStream_t stream, const gpu::SmallMGemmArgs* a = nullptr) {
  if (const cudaError_t e = gpu::Convert(p.x_f32.as<const float>(), c.m * c.k, p.x_bf16.as<__nv_bfloat16>(), stream);
      e != cudaSuccess) {
    return e;
  }
  return gpu::SmallMGemm(a != nullptr ? *a : p.Args(c), stream);
}

// A device buffer's bytes (p.out's with the guard, for a Problem).
std::vector<uint8_t> ReadOut(const DeviceBuffer& b) {
  std::vector<uint8_t> bytes(b.bytes);
  EXPECT_EQ(cudaMemcpy(bytes.data(), b.p, bytes.size(), cudaMemcpyDeviceToHost), cudaSuccess);
  return bytes;
}
std::vector<uint8_t> ReadOut(const Problem& p) { return ReadOut(p.out); }

// Checks the output bytes against the reference; the guard after it must still be poison.
void CheckOut(const Case& c, const Problem& p, const std::vector<uint8_t>& bytes, const std::string& what) {
  for (size_t i = p.out_bytes; i < bytes.size(); ++i) {
    ASSERT_EQ(bytes[i], kPoison) << what << ": byte " << i - p.out_bytes << " past the output was written";
  }
  if (!c.gated) {
    std::vector<float> got(static_cast<size_t>(c.splits * c.m * c.n));
    std::memcpy(got.data(), bytes.data(), got.size() * sizeof(float));
    for (int s = 0; s < c.splits; ++s) {
      for (int64_t r = 0; r < c.m; ++r) {
        for (int64_t col = 0; col < c.n; ++col) {
          double want, scale;
          p.Dot(c, r, col, s, &want, &scale);
          const float v = got[static_cast<size_t>((s * c.m + r) * c.n + col)];
          // fp32 accumulation of exact bf16 products (the tensor cores add with a few bits less than
          // round-to-nearest): well under 1e-4 of the terms' magnitude.
          ASSERT_LE(std::fabs(v - want), 1e-4 * scale + 1e-30)
              << what << ": slice " << s << " row " << r << " col " << col << " got " << v << " want " << want;
        }
      }
    }
    return;
  }
  const int64_t f = c.n / 2;
  std::vector<__nv_bfloat16> got(static_cast<size_t>(c.m * f));
  std::memcpy(got.data(), bytes.data(), got.size() * sizeof(__nv_bfloat16));
  for (int64_t r = 0; r < c.m; ++r) {
    for (int64_t col = 0; col < f; ++col) {
      double gate, gate_scale, up, up_scale;
      p.Dot(c, r, col, 0, &gate, &gate_scale);
      p.Dot(c, r, f + col, 0, &up, &up_scale);
      // The kernel rounds its fp32 sums to bf16 before the gate; the sums may round to the bf16
      // neighbour of the double's rounding, so the bound is one bf16 ulp of each factor, carried
      // through gelu (slope <= 1.13) and the product, plus the output's own rounding.
      const double g = RoundBf16(static_cast<float>(gate)), u = RoundBf16(static_cast<float>(up));
      const double want = GeluTanhRef(g) * u;
      const double ulp_g = std::max(std::fabs(g), gate_scale * 1e-5) / 128.0;
      const double ulp_u = std::max(std::fabs(u), up_scale * 1e-5) / 128.0;
      const double bound = 1.13 * ulp_g * (std::fabs(u) + ulp_u) + std::fabs(GeluTanhRef(g)) * ulp_u +
                           std::fabs(want) / 128.0 + 1e-30;
      const float v = __bfloat162float(got[static_cast<size_t>(r * f + col)]);
      ASSERT_LE(std::fabs(v - want), bound) << what << ": row " << r << " col " << col << " got " << v << " want "
                                            << want << " (gate " << g << ", up " << u << ")";
    }
  }
}

class CudaSmallMGemmTest : public ::testing::Test {
 protected:
  void SetUp() override {
    BLURR_SKIP_WITHOUT_CUDA();
    ASSERT_EQ(gpu::InitSmallMGemm(), cudaSuccess);
  }
};

const std::vector<Case>& Cases() {
  static const std::vector<Case> cases = {
      {51, 2560, 1024, 4, false},  // the expert's q|k|v
      {51, 1024, 2048, 8, false},  // o
      {51, 1024, 4096, 8, false},  // down
      {51, 8192, 1024, 1, true},   // gate|up, gated
      {1, 64, 128, 1, false},      {17, 192, 1024, 1, false}, {64, 128, 512, 4, false},
      {64, 64, 128, 1, true},      {3, 128, 1024, 1, true},   {33, 640, 768, 2, false},
  };
  return cases;
}

TEST_F(CudaSmallMGemmTest, MatchesTheReferenceEagerlyAndInAGraph) {
  Rng rng(2026'12'24);
  cudaStream_t stream;
  CUDA_OK(cudaStreamCreateWithFlags(&stream, cudaStreamNonBlocking));
  std::vector<Case> cases = Cases();
  for (const Case& c : Cases()) {  // each again in blocks of 32 weight rows
    cases.push_back(c);
    cases.back().tile_n = 32;
  }
  for (const Case& c : cases) {
    ASSERT_TRUE(gpu::SmallMGemmTakes(c.m, c.n, c.k, c.gated, c.splits, c.tile_n)) << c.Name();
    const Problem p(c, rng);
    CUDA_OK(Enqueue(c, p, stream));
    CUDA_OK(cudaStreamSynchronize(stream));
    const std::vector<uint8_t> eager = ReadOut(p);
    CheckOut(c, p, eager, c.Name() + " (eager)");
    if (HasFatalFailure()) break;

    // The same work recorded into a graph (the GEMM a programmatic dependent of Convert there),
    // replayed over poisoned x and output: the same bytes.
    CUDA_OK(cudaMemset(p.x_bf16.p, kPoison, p.x_bf16.bytes));
    CUDA_OK(cudaMemset(p.out.p, kPoison, p.out.bytes));
    cudaGraph_t graph;
    CUDA_OK(cudaStreamBeginCapture(stream, cudaStreamCaptureModeThreadLocal));
    const cudaError_t enq = Enqueue(c, p, stream);
    CUDA_OK(cudaStreamEndCapture(stream, &graph));
    CUDA_OK(enq);
    cudaGraphExec_t exec;
    CUDA_OK(cudaGraphInstantiate(&exec, graph, 0));
    for (int replay = 0; replay < 2; ++replay) {
      CUDA_OK(cudaGraphLaunch(exec, stream));
      CUDA_OK(cudaStreamSynchronize(stream));
      EXPECT_EQ(ReadOut(p), eager) << c.Name() << " replay " << replay;
    }
    CUDA_OK(cudaGraphExecDestroy(exec));
    CUDA_OK(cudaGraphDestroy(graph));
  }
  CUDA_OK(cudaStreamDestroy(stream));
}

struct RotatedCase {
  int64_t m, k;
  int nh, nkv, hd;
  bool table;
  int tile_n = 64;
  std::string Name() const {
    return absl::StrCat("rotated ", m, "x", k, " heads ", nh, "/", nkv, " of ", hd, table ? " (table)" : " (positions)",
                        " tile ", tile_n);
  }
};

// The rotated form against the composition it replaces, on the same x and w: the one-slice
// partials (the same accumulation in the same order), then the split kernel over them.
TEST_F(CudaSmallMGemmTest, TheRotatedFormIsTheGemmThenTheSplit) {
  Rng rng(2026'12'25);
  cudaStream_t stream;
  CUDA_OK(cudaStreamCreateWithFlags(&stream, cudaStreamNonBlocking));
  constexpr float kMaxWavelength = 10000.0f;
  for (const RotatedCase& rc :
       {RotatedCase{51, 1024, 8, 1, 256, true}, RotatedCase{51, 1024, 8, 1, 256, false},
        RotatedCase{17, 256, 2, 1, 128, true}, RotatedCase{64, 512, 4, 2, 64, false},
        RotatedCase{1, 128, 0, 1, 64, true}, RotatedCase{51, 1024, 8, 1, 256, true, 32},
        RotatedCase{33, 256, 2, 2, 64, false, 32}}) {
    const int64_t qw = int64_t{rc.nh} * rc.hd, kvw = int64_t{rc.nkv} * rc.hd, n = qw + 2 * kvw;
    const Case c{rc.m, n, rc.k, 1, false, rc.tile_n};
    ASSERT_TRUE(gpu::SmallMGemmRotatedTakes(rc.m, rc.k, rc.nh, rc.nkv, rc.hd, rc.tile_n)) << rc.Name();
    const Problem p(c, rng);  // its output: the one-slice partials of the composition
    std::vector<int32_t> positions(static_cast<size_t>(rc.m));
    for (int64_t r = 0; r < rc.m; ++r) positions[static_cast<size_t>(r)] = static_cast<int32_t>(300 + 7 * r);
    DeviceBuffer pos(positions.size() * sizeof(int32_t), 0);
    DeviceBuffer table(static_cast<size_t>(rc.m * rc.hd / 2) * sizeof(double2), 0);
    CUDA_OK(cudaMemcpy(pos.p, positions.data(), pos.bytes, cudaMemcpyHostToDevice));
    CUDA_OK(gpu::RopeTable(pos.as<const int32_t>(), rc.m, rc.hd, kMaxWavelength, table.as<double2>(), stream));
    const int32_t* pos_arg = rc.table ? nullptr : pos.as<const int32_t>();
    const double2* table_arg = rc.table ? table.as<const double2>() : nullptr;
    // q | k | v of each path, each with a guard.
    const size_t qb = static_cast<size_t>(rc.m * qw) * 2, kvb = static_cast<size_t>(rc.m * kvw) * 2;
    DeviceBuffer want_q(qb + kGuard, kPoison), want_k(kvb + kGuard, kPoison), want_v(kvb + kGuard, kPoison);
    DeviceBuffer got_q(qb + kGuard, kPoison), got_k(kvb + kGuard, kPoison), got_v(kvb + kGuard, kPoison);
    CUDA_OK(Enqueue(c, p, stream));
    CUDA_OK(gpu::SplitQkvRopeOfPartials<__nv_bfloat16>(
        p.out.as<const float>(), 1, pos_arg, table_arg, rc.m, rc.nh, rc.nkv, rc.hd, kMaxWavelength,
        rc.nh > 0 ? want_q.as<__nv_bfloat16>() : nullptr, want_k.as<__nv_bfloat16>(), want_v.as<__nv_bfloat16>(),
        stream));
    gpu::SmallMGemmArgs a = p.Args(c);
    a.partials = nullptr;
    a.q = rc.nh > 0 ? got_q.as<__nv_bfloat16>() : nullptr;
    a.k_out = got_k.as<__nv_bfloat16>();
    a.v_out = got_v.as<__nv_bfloat16>();
    a.positions = pos_arg;
    a.rope_table = table_arg;
    a.num_heads = rc.nh;
    a.num_kv_heads = rc.nkv;
    a.head_dim = rc.hd;
    a.max_wavelength = kMaxWavelength;
    CUDA_OK(Enqueue(c, p, stream, &a));
    CUDA_OK(cudaStreamSynchronize(stream));
    const std::vector<uint8_t> got[3] = {ReadOut(got_q), ReadOut(got_k), ReadOut(got_v)};
    const std::vector<uint8_t> want[3] = {ReadOut(want_q), ReadOut(want_k), ReadOut(want_v)};
    const char* names[3] = {"q", "k", "v"};
    for (int i = 0; i < 3; ++i) {
      EXPECT_EQ(got[i], want[i]) << rc.Name() << ": " << names[i] << " (guard included)";
    }
    // Sanity against the double reference: k row 0's first pair, rotated from bf16-rounded sums.
    {
      double x1, x2, scale;
      p.Dot(c, 0, qw, 0, &x1, &scale);
      p.Dot(c, 0, qw + rc.hd / 2, 0, &x2, &scale);
      const double angle = positions[0];  // pair 0: timescale 1
      const double want0 = RoundBf16(static_cast<float>(x1)) * std::cos(angle) -
                           RoundBf16(static_cast<float>(x2)) * std::sin(angle);
      __nv_bfloat16 v;
      std::memcpy(&v, got[1].data(), sizeof(v));
      EXPECT_NEAR(__bfloat162float(v), want0, 2e-2 * (std::fabs(x1) + std::fabs(x2)) + 1e-6) << rc.Name();
    }
    if (HasFatalFailure()) break;

    // In a graph, over poisoned x and outputs: the same bytes.
    const DeviceBuffer* const poisoned[] = {&p.x_bf16, &got_q, &got_k, &got_v};
    for (const DeviceBuffer* b : poisoned) CUDA_OK(cudaMemset(b->p, kPoison, b->bytes));
    cudaGraph_t graph;
    CUDA_OK(cudaStreamBeginCapture(stream, cudaStreamCaptureModeThreadLocal));
    const cudaError_t enq = Enqueue(c, p, stream, &a);
    CUDA_OK(cudaStreamEndCapture(stream, &graph));
    CUDA_OK(enq);
    cudaGraphExec_t exec;
    CUDA_OK(cudaGraphInstantiate(&exec, graph, 0));
    CUDA_OK(cudaGraphLaunch(exec, stream));
    CUDA_OK(cudaStreamSynchronize(stream));
    EXPECT_EQ(ReadOut(got_q), got[0]) << rc.Name() << " (graph)";
    EXPECT_EQ(ReadOut(got_k), got[1]) << rc.Name() << " (graph)";
    EXPECT_EQ(ReadOut(got_v), got[2]) << rc.Name() << " (graph)";
    CUDA_OK(cudaGraphExecDestroy(exec));
    CUDA_OK(cudaGraphDestroy(graph));
  }
  CUDA_OK(cudaStreamDestroy(stream));
}

// Host-side: no device needed.
TEST(CudaSmallMGemmPlanTest, TakesOnlyItsShapes) {
  EXPECT_TRUE(gpu::SmallMGemmTakes(51, 1024, 2048, false, 8));
  EXPECT_TRUE(gpu::SmallMGemmTakes(64, 64, 128, true, 1));
  EXPECT_FALSE(gpu::SmallMGemmTakes(0, 1024, 2048, false, 8)) << "no rows";
  EXPECT_FALSE(gpu::SmallMGemmTakes(65, 1024, 2048, false, 8)) << "past 64 rows";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 1000, 2048, false, 8)) << "N not a multiple of 64";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 1024, 2048, false, 32)) << "a slice of 64 columns";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 1024, 4096, false, 2)) << "a slice of 2048 columns";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 1024, 1000, false, 1)) << "K not a multiple of 128";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 8192, 1024, true, 2)) << "the gated form takes no K-slices";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 96, 1024, true, 1)) << "gate|up of 48 columns";
  EXPECT_TRUE(gpu::SmallMGemmTakes(51, 96, 1024, true, 1, 32)) << "... in blocks of 32 rows";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 1024, 2048, false, 8, 48)) << "a tile of 48 rows";
  EXPECT_FALSE(gpu::SmallMGemmTakes(51, 1008, 2048, false, 8, 32)) << "N not a multiple of 32";

  EXPECT_TRUE(gpu::SmallMGemmRotatedTakes(51, 1024, 8, 1, 256));
  EXPECT_TRUE(gpu::SmallMGemmRotatedTakes(1, 128, 0, 1, 64)) << "k and v only";
  EXPECT_FALSE(gpu::SmallMGemmRotatedTakes(51, 1024, 8, 1, 72)) << "a head of 72";
  EXPECT_FALSE(gpu::SmallMGemmRotatedTakes(51, 2048, 8, 1, 256)) << "past one slice of 1024";
  EXPECT_FALSE(gpu::SmallMGemmRotatedTakes(51, 1024, 8, 0, 256)) << "no k / v head";

  gpu::SmallMGemmArgs none;  // no output at all
  none.m = 51, none.n = 1024, none.k = 2048, none.splits = 8;
  EXPECT_EQ(gpu::SmallMGemm(none, nullptr), cudaErrorInvalidValue);
}

// The expert's projections on an H100 / H200 (132 multiprocessors): slices until the blocks cover
// ~3/4 of them, at least enough for shared memory, none for the gated MLP.
TEST(CudaSmallMGemmPlanTest, PlansTheExpertsSlices) {
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 2560, 1024, false, 132), 4);  // 40 tiles -> 160 blocks
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 1024, 2048, false, 132), 8);  // 16 tiles -> 128 blocks
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 1024, 4096, false, 132), 8);
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 8192, 1024, true, 132), 1);
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 64, 4096, false, 1), 4) << "slices of at most 1024 columns";
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 1000, 2048, false, 132), 0) << "a shape it does not take";
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(200, 1024, 2048, false, 132), 0);
  // Blocks of 32 rows: twice the tiles, so half the slices for the same cover.
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 2560, 1024, false, 132, 32), 2);  // 80 tiles -> 160 blocks
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 1024, 2048, false, 132, 32), 4);  // 32 tiles -> 128 blocks
  EXPECT_EQ(gpu::PlanSmallMGemmSplits(51, 1024, 4096, false, 132, 32), 4);
}

}  // namespace
}  // namespace blurr
