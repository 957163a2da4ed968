// Backend::DecoderLayer on the CUDA backend (the composition of its ops: the action expert's
// layer in the denoise) against the CPU reference's composition in F32, at the action expert's
// shape (50 and 51 rows, width 1024, 8 heads of 256, MLP 4096, behind a prefix of 304 keys) and at
// small awkward ones (1 row, 64 rows, two or four heads, widths 256 and 512), through a RoPE table
// and through positions, in bf16 and F32. The K/V cache rows past the prefix hold NaN until the
// layer writes them, and padding keys (key_valid 0) hold NaN too: neither may leak. Also: the layer
// is bitwise repeatable eagerly and in graph replays, a bad cache range is INVALID_ARGUMENT, and
// the o and down projections as K-slices reduced with the norm after them
// (BLURR_CUDA_SPLIT_RESIDUAL), with the norm carried to the next layer (DecoderLayerOp::h), match
// the reference.
// (The opt-in fused decoder layer kernel that these tests also covered, decoder_layer.cu, measured
// slower than the composition in every session and was removed in session 16.)
//
// Every test skips when no CUDA device is present.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

#include <gtest/gtest.h>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "engine/backend/backend.h"
#include "engine/backend/cpu/cpu_backend.h"
#include "engine/backend/cuda/cuda_backend.h"
#include "engine/core/dtype.h"
#include "engine/core/random.h"
#include "engine/core/tensor.h"
#include "gpu_test_util.h"

namespace blurr {
namespace {

using gpu_test::AsStored;
using gpu_test::Download;
using gpu_test::HostF32;
using gpu_test::HostValues;
using gpu_test::RandomValues;
using gpu_test::RelL2;
using gpu_test::ScopedEnv;
using gpu_test::Upload;
using gpu_test::UploadRaw;

struct LayerCase {
  std::string name;
  int64_t t = 0, w = 0, f = 0;
  int nh = 1, hd = 256;
  int64_t prefix = 0;     // cache rows before these rows (the prefix's keys)
  int64_t pad_keys = 0;   // prefix keys marked padding (key_valid 0), spread over the prefix
  bool state_row = true;  // row 0 sees only the prefix and itself (pi0's state token)
};

// The host-side inputs of one layer, values exactly representable in bf16.
struct LayerInputs {
  std::vector<float> x, attn_norm, qkv_w, o_w, ffw_norm, gate_up_w, down_w;
  std::vector<float> k_cache, v_cache;  // [prefix + t, hd]: the prefix rows random, the rest NaN
  std::vector<int32_t> positions, kv_len;
  std::vector<uint8_t> key_valid;
};

LayerInputs MakeInputs(const LayerCase& c, Rng& rng) {
  auto rnd = [&](size_t n, float stddev, float mean = 0.0f) {
    return AsStored(RandomValues(rng, n, stddev, mean), DType::kBF16);
  };
  LayerInputs in;
  const int64_t qw = int64_t{c.nh} * c.hd, tk = c.prefix + c.t;
  in.x = rnd(c.t * c.w, 1.0f, 0.05f);
  in.attn_norm = rnd(c.w, 0.2f);
  in.ffw_norm = rnd(c.w, 0.2f);
  in.qkv_w = rnd((qw + 2 * c.hd) * c.w, 1.0f / std::sqrt(static_cast<float>(c.w)));
  in.o_w = rnd(c.w * qw, 1.0f / std::sqrt(static_cast<float>(qw)));
  in.gate_up_w = rnd(2 * c.f * c.w, 1.0f / std::sqrt(static_cast<float>(c.w)));
  in.down_w = rnd(c.w * c.f, 1.0f / std::sqrt(static_cast<float>(c.f)));
  const float nan = std::numeric_limits<float>::quiet_NaN();
  in.k_cache.assign(static_cast<size_t>(tk * c.hd), nan);
  in.v_cache.assign(static_cast<size_t>(tk * c.hd), nan);
  const std::vector<float> kp = rnd(c.prefix * c.hd, 1.0f), vp = rnd(c.prefix * c.hd, 1.0f);
  std::copy(kp.begin(), kp.end(), in.k_cache.begin());
  std::copy(vp.begin(), vp.end(), in.v_cache.begin());
  in.key_valid.assign(static_cast<size_t>(tk), 1);
  for (int64_t i = 0; i < c.pad_keys; ++i) {
    const int64_t j = (i * 37 + 5) % c.prefix;
    in.key_valid[j] = 0;
    for (int64_t d = 0; d < c.hd; ++d) {
      in.k_cache[j * c.hd + d] = nan;
      in.v_cache[j * c.hd + d] = nan;
    }
  }
  for (int64_t i = 0; i < c.t; ++i) in.positions.push_back(static_cast<int32_t>(c.prefix - c.pad_keys + i));
  in.kv_len.assign(static_cast<size_t>(c.t), static_cast<int32_t>(tk));
  if (c.state_row) in.kv_len[0] = static_cast<int32_t>(c.prefix + 1);
  return in;
}

// Device tensors of a layer on `b` (dtype `dt`), with q / attn / act working buffers.
struct LayerTensors {
  DecoderLayerOp op;
  Tensor table;
};

LayerTensors MakeOp(Backend& b, DType dt, const LayerCase& c, const LayerInputs& in, bool rope_table) {
  const int64_t qw = int64_t{c.nh} * c.hd, tk = c.prefix + c.t;
  LayerTensors lt;
  DecoderLayerOp& op = lt.op;
  op.attn_norm = Upload(b, dt, {c.w}, in.attn_norm);
  op.ffw_norm = Upload(b, dt, {c.w}, in.ffw_norm);
  op.qkv_w = Upload(b, dt, {qw + 2 * c.hd, c.w}, in.qkv_w);
  op.o_w = Upload(b, dt, {c.w, qw}, in.o_w);
  op.gate_up_w = Upload(b, dt, {2 * c.f, c.w}, in.gate_up_w);
  op.down_w = Upload(b, dt, {c.w, c.f}, in.down_w);
  op.eps = 1e-6f;
  op.num_heads = c.nh;
  op.num_kv_heads = 1;
  op.head_dim = c.hd;
  op.scale = 1.0f / std::sqrt(static_cast<float>(c.hd));
  op.attention = AttentionImpl::kFused;
  op.x = Upload(b, dt, {c.t, c.w}, in.x);
  const Tensor positions = UploadRaw(b, DType::kI32, {c.t}, in.positions);
  if (rope_table) {
    lt.table = b.Allocate(DType::kU8, {c.t, Backend::RopeTableBytes(c.hd)}).value();
    EXPECT_TRUE(b.RopeTable(positions, c.hd, 10000.0f, lt.table).ok());
    op.positions = lt.table;
  } else {
    op.positions = positions;
  }
  op.k_cache = Upload(b, dt, {tk, c.hd}, in.k_cache);
  op.v_cache = Upload(b, dt, {tk, c.hd}, in.v_cache);
  op.cache_row0 = c.prefix;
  op.key_rows = tk;
  // kv_len as a view one element into a larger tensor: only 4-byte aligned, like the suffix's
  // slice of the Act's kv_len after the first step.
  std::vector<int32_t> padded_len = {0};
  padded_len.insert(padded_len.end(), in.kv_len.begin(), in.kv_len.end());
  op.mask.kv_len = UploadRaw(b, DType::kI32, {c.t + 1}, padded_len).Slice(1, c.t + 1);
  op.mask.key_valid = UploadRaw(b, DType::kU8, {tk}, in.key_valid);
  op.q = b.Allocate(dt, {c.t, qw}).value();
  op.attn = b.Allocate(dt, {c.t, qw}).value();
  op.act = b.Allocate(dt, {c.t, c.f}).value();
  return lt;
}

struct LayerResult {
  std::vector<float> x, k_rows, v_rows;
};

LayerResult Read(Backend& b, const DecoderLayerOp& op, int64_t t) {
  LayerResult r;
  r.x = Download(b, op.x);
  r.k_rows = Download(b, op.k_cache.Slice(op.cache_row0, op.cache_row0 + t));
  r.v_rows = Download(b, op.v_cache.Slice(op.cache_row0, op.cache_row0 + t));
  return r;
}

LayerResult CpuReference(const LayerCase& c, const LayerInputs& in) {
  auto cpu = CreateCpuBackend().value();
  LayerTensors lt = MakeOp(*cpu, DType::kF32, c, in, /*rope_table=*/false);
  const absl::Status st = cpu->DecoderLayer(lt.op);
  EXPECT_TRUE(st.ok()) << c.name << ": " << st;
  return Read(*cpu, lt.op, c.t);
}

std::vector<LayerCase> Cases() {
  return {
      {"expert-51", 51, 1024, 4096, 8, 256, 304, 7, true},
      {"expert-50", 50, 1024, 4096, 8, 256, 305, 0, false},
      {"one-row", 1, 256, 512, 2, 256, 40, 3, true},
      {"64-rows", 64, 512, 1024, 4, 256, 33, 2, true},
      {"no-prefix", 9, 256, 256, 2, 256, 0, 0, false},
  };
}

double MaxNonFiniteOrRel(const std::vector<float>& got, const std::vector<float>& want) {
  if (gpu_test::CountNonFinite(got) != 0) return std::numeric_limits<double>::infinity();
  return RelL2(got, want);
}

class CudaDecoderLayerTest : public ::testing::Test {
 protected:
  void SetUp() override { BLURR_SKIP_WITHOUT_CUDA(); }
};

TEST_F(CudaDecoderLayerTest, TheLayerMatchesTheReference) {
  Rng rng(2026'12'14);
  for (const auto& [dt, rope_table, tol] : {std::tuple{DType::kBF16, true, 2e-2}, std::tuple{DType::kBF16, false, 2e-2},
                                           std::tuple{DType::kF32, true, 1e-4}}) {
    auto cuda = CreateCudaBackend(0, dt);
    ASSERT_TRUE(cuda.ok()) << cuda.status();
    for (const LayerCase& c : Cases()) {
      const std::string what = absl::StrCat(c.name, " ", DTypeName(dt), rope_table ? " (RoPE table)" : " (positions)");
      const LayerInputs in = MakeInputs(c, rng);
      const LayerResult ref = CpuReference(c, in);
      LayerTensors lt = MakeOp(**cuda, dt, c, in, rope_table);
      const absl::Status st = (*cuda)->DecoderLayer(lt.op);
      ASSERT_TRUE(st.ok()) << what << ": " << st;
      const LayerResult got = Read(**cuda, lt.op, c.t);
      EXPECT_LE(MaxNonFiniteOrRel(got.x, ref.x), tol) << what << " x";
      EXPECT_LE(MaxNonFiniteOrRel(got.k_rows, ref.k_rows), tol / 2) << what << " k";
      EXPECT_LE(MaxNonFiniteOrRel(got.v_rows, ref.v_rows), tol / 2) << what << " v";
      // The prefix rows of the cache are untouched.
      const std::vector<float> k_all = Download(**cuda, lt.op.k_cache);
      for (int64_t i = 0; i < c.prefix * c.hd; ++i) {
        const float want = in.k_cache[static_cast<size_t>(i)];
        if (std::isnan(want)) {
          ASSERT_TRUE(std::isnan(k_all[static_cast<size_t>(i)])) << what << " prefix element " << i;
        } else {
          ASSERT_EQ(k_all[static_cast<size_t>(i)], want) << what << " prefix element " << i;
        }
      }
    }
  }
}

// After its first run (which times the cuBLASLt plans), the layer gives the same bits every time,
// eagerly and in replays of a graph.
TEST_F(CudaDecoderLayerTest, BitwiseRepeatableEagerAndInGraphReplays) {
  auto cuda = CreateCudaBackend(0, DType::kBF16);
  ASSERT_TRUE(cuda.ok()) << cuda.status();
  Rng rng(7);
  const LayerCase c = Cases()[0];
  const LayerInputs in = MakeInputs(c, rng);
  LayerTensors lt = MakeOp(**cuda, DType::kBF16, c, in, true);
  const Tensor x0 = Upload(**cuda, DType::kBF16, {c.t, c.w}, in.x);
  auto run = [&]() -> LayerResult {
    EXPECT_TRUE((*cuda)->Copy(x0, lt.op.x).ok());
    EXPECT_TRUE((*cuda)->DecoderLayer(lt.op).ok());
    return Read(**cuda, lt.op, c.t);
  };
  (void)run();  // the plans' timing
  const LayerResult first = run();
  for (int i = 0; i < 3; ++i) {
    const LayerResult again = run();
    ASSERT_EQ(again.x, first.x) << "eager run " << i;
    ASSERT_EQ(again.k_rows, first.k_rows) << "eager run " << i;
  }
  ASSERT_TRUE((*cuda)->BeginCapture().ok());
  ASSERT_TRUE((*cuda)->Copy(x0, lt.op.x).ok());
  ASSERT_TRUE((*cuda)->DecoderLayer(lt.op).ok());
  auto graph = (*cuda)->EndCapture();
  ASSERT_TRUE(graph.ok()) << graph.status();
  for (int i = 0; i < 5; ++i) {
    ASSERT_TRUE((*cuda)->Replay(**graph).ok());
    const LayerResult replayed = Read(**cuda, lt.op, c.t);
    ASSERT_EQ(replayed.x, first.x) << "replay " << i;
    ASSERT_EQ(replayed.v_rows, first.v_rows) << "replay " << i;
  }
}

TEST_F(CudaDecoderLayerTest, ABadCacheRangeIsInvalidArgument) {
  auto bf16 = CreateCudaBackend(0, DType::kBF16);
  ASSERT_TRUE(bf16.ok()) << bf16.status();
  Rng rng(5);
  const LayerCase c = Cases()[2];
  const LayerInputs in = MakeInputs(c, rng);
  LayerTensors lt = MakeOp(**bf16, DType::kBF16, c, in, true);
  lt.op.cache_row0 = lt.op.key_rows;  // the rows would lie past the keys
  EXPECT_EQ((*bf16)->DecoderLayer(lt.op).code(), absl::StatusCode::kInvalidArgument);
}

// BLURR_CUDA_SPLIT_RESIDUAL=S (bf16): o and down run as S K-slices into fp32 partials, each
// reduced into the residual by ResidualNorm together with the norm after it (the MLP's; the next
// layer's into h). At every shape and slice count (fewer run where the slices would not be
// multiples of 8 elements), with h on entry (h_ready) and without, the layer matches the CPU
// reference's x and h, and its graph replay is bitwise its eager run. S = 0 is the plain
// composition with the carried norm.
TEST_F(CudaDecoderLayerTest, TheSplitResidualLayerAndItsCarriedNormMatchTheReference) {
  Rng rng(2026'12'23);
  for (const LayerCase& c : Cases()) {
    const LayerInputs in = MakeInputs(c, rng);
    const std::vector<float> next_norm = AsStored(RandomValues(rng, static_cast<size_t>(c.w), 0.2f), DType::kBF16);
    auto cpu = CreateCpuBackend().value();
    LayerTensors ref_lt = MakeOp(*cpu, DType::kF32, c, in, /*rope_table=*/false);
    // h on entry: RmsNorm(x, attn_norm), stored as a bf16 layer would hold it.
    const Tensor h_cpu = cpu->Allocate(DType::kF32, {c.t, c.w}).value();
    ASSERT_TRUE(cpu->RmsNorm(ref_lt.op.x, ref_lt.op.attn_norm, ref_lt.op.eps, h_cpu).ok());
    const std::vector<float> h_entry = AsStored(Download(*cpu, h_cpu), DType::kBF16);
    ref_lt.op.h = cpu->Allocate(DType::kF32, {c.t, c.w}).value();
    ref_lt.op.next_attn_norm = Upload(*cpu, DType::kF32, {c.w}, next_norm);
    ASSERT_TRUE(cpu->DecoderLayer(ref_lt.op).ok());
    const LayerResult ref = Read(*cpu, ref_lt.op, c.t);
    const std::vector<float> ref_h = Download(*cpu, ref_lt.op.h);
    for (const char* splits : {"0", "1", "4", "16"}) {
      LayerResult eager_ready;
      std::vector<float> eager_ready_h;
      for (const auto& [ready, graph] : {std::pair{false, false}, std::pair{true, false}, std::pair{true, true}}) {
        const std::string what =
            absl::StrCat(c.name, " S=", splits, ready ? " h_ready" : "", graph ? " (graph)" : "");
        const ScopedEnv untimed("BLURR_CUDA_LT_AUTOTUNE", "0");  // the same cuBLASLt picks in every backend
        const ScopedEnv env("BLURR_CUDA_SPLIT_RESIDUAL", splits);
        auto cuda = CreateCudaBackend(0, DType::kBF16);
        ASSERT_TRUE(cuda.ok()) << cuda.status();
        LayerTensors lt = MakeOp(**cuda, DType::kBF16, c, in, /*rope_table=*/true);
        lt.op.h = Upload(**cuda, DType::kBF16, {c.t, c.w}, h_entry);
        lt.op.h_ready = ready;
        lt.op.next_attn_norm = Upload(**cuda, DType::kBF16, {c.w}, next_norm);
        if (graph) {
          ASSERT_TRUE((*cuda)->BeginCapture().ok());
          ASSERT_TRUE((*cuda)->DecoderLayer(lt.op).ok()) << what;
          auto g = (*cuda)->EndCapture();
          ASSERT_TRUE(g.ok()) << what << ": " << g.status();
          ASSERT_TRUE((*cuda)->Replay(**g).ok()) << what;
        } else {
          const absl::Status st = (*cuda)->DecoderLayer(lt.op);
          ASSERT_TRUE(st.ok()) << what << ": " << st;
        }
        const LayerResult got = Read(**cuda, lt.op, c.t);
        const std::vector<float> got_h = Download(**cuda, lt.op.h);
        EXPECT_LE(MaxNonFiniteOrRel(got.x, ref.x), 2e-2) << what << " x";
        EXPECT_LE(MaxNonFiniteOrRel(got_h, ref_h), 2e-2) << what << " h";
        EXPECT_LE(MaxNonFiniteOrRel(got.k_rows, ref.k_rows), 1e-2) << what << " k";
        if (ready && !graph) {
          eager_ready = got;
          eager_ready_h = got_h;
        } else if (graph) {
          EXPECT_EQ(got.x, eager_ready.x) << what;
          EXPECT_EQ(got_h, eager_ready_h) << what;
        }
      }
    }
  }
}

}  // namespace
}  // namespace blurr
