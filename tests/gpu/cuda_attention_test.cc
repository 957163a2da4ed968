// Attention of the CUDA backend, naive and fused, in F32 and BF16, against the CPU reference:
// pi0's shapes (the prefix of 1 and 3 cameras over the MQA head dim 256, the 51 suffix queries over
// P + 51 keys with the pi0 kv_len pattern, the joint pass of the baseline, SigLIP's 256 x 256 over
// 16 heads of 72) and odd sizes (GQA, tiles cut mid-way, kv_len 0, fully masked rows, no keys at
// all). Key padding comes from key_valid; keys no query may see hold NaN, which must not leak. In
// BF16 the fused cases of head dims 64, 72, 128 and 256 run the tensor-core kernel (MQA, GQA and
// MHA alike), the others the SIMT one; with the cluster combine on (a third parameter, with its
// row-block threshold lowered to 1), every tensor-core case that splits its keys (the suffix shapes,
// SigLIP, the prefix, the GQA and ragged cases) merges its splits in a thread-block cluster instead
// of global partials and a combine kernel.
// Outputs are poisoned and guarded (gpu_test_util.h).
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <string>
#include <tuple>
#include <vector>

#include <gmock/gmock.h>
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
using gpu_test::Guarded;
using gpu_test::HostF32;
using gpu_test::HostValues;
using gpu_test::MakeGuarded;
using gpu_test::RandomValues;
using gpu_test::ReadChecked;
using gpu_test::RelL2;
using gpu_test::ScopedEnv;
using gpu_test::Upload;
using gpu_test::UploadRaw;

struct AttnCase {
  std::string name;
  int64_t tq = 0, tk = 0;
  int nh = 1, nkv = 1, hd = 16;
  std::vector<int32_t> kv_len;     // [tq]
  std::vector<uint8_t> key_valid;  // [tk], or empty: undefined (every key valid)
};

void Append(std::vector<uint8_t>& v, int64_t n, uint8_t value) { v.insert(v.end(), static_cast<size_t>(n), value); }

// The pi0 prefix key mask: camera blocks of 256 (valid or masked), then 48 text slots of which
// `text_valid` are real tokens.
std::vector<uint8_t> PrefixValid(std::initializer_list<bool> cameras, int text_valid) {
  std::vector<uint8_t> v;
  for (bool c : cameras) Append(v, 256, c ? 1 : 0);
  Append(v, text_valid, 1);
  Append(v, 48 - text_valid, 0);
  return v;
}

AttnCase Prefix(const std::string& name, std::vector<uint8_t> valid) {
  AttnCase c;
  c.name = name;
  c.tq = c.tk = static_cast<int64_t>(valid.size());
  c.nh = 8;
  c.nkv = 1;
  c.hd = 256;
  c.kv_len.assign(static_cast<size_t>(c.tq), static_cast<int32_t>(c.tk));
  c.key_valid = std::move(valid);
  return c;
}

// The 51 suffix queries (state, then 50 actions) over [prefix | suffix] keys.
AttnCase Suffix(const std::string& name, std::vector<uint8_t> prefix_valid) {
  const int64_t p = static_cast<int64_t>(prefix_valid.size());
  AttnCase c;
  c.name = name;
  c.tq = 51;
  c.tk = p + 51;
  c.nh = 8;
  c.nkv = 1;
  c.hd = 256;
  c.kv_len.assign(51, static_cast<int32_t>(p + 51));
  c.kv_len[0] = static_cast<int32_t>(p + 1);
  c.key_valid = std::move(prefix_valid);
  Append(c.key_valid, 51, 1);
  return c;
}

// The baseline's joint pass: prefix rows see the prefix, the state row prefix + itself, actions all.
AttnCase Joint(const std::string& name, std::vector<uint8_t> prefix_valid) {
  const int64_t p = static_cast<int64_t>(prefix_valid.size());
  AttnCase c = Suffix(name, std::move(prefix_valid));
  c.tq = p + 51;
  std::vector<int32_t> len(static_cast<size_t>(p), static_cast<int32_t>(p));
  len.insert(len.end(), c.kv_len.begin(), c.kv_len.end());
  c.kv_len = std::move(len);
  return c;
}

AttnCase SigLip() {
  AttnCase c;
  c.name = "siglip_256x256_hd72";
  c.tq = c.tk = 256;
  c.nh = c.nkv = 16;
  c.hd = 72;
  c.kv_len.assign(256, 256);
  return c;
}

// Random kv_len and key_valid, a kv_len of 0, and a row whose visible range is all padding.
AttnCase Odd(const std::string& name, Rng& rng, int64_t tq, int64_t tk, int nh, int nkv, int hd, bool with_valid) {
  AttnCase c;
  c.name = name;
  c.tq = tq;
  c.tk = tk;
  c.nh = nh;
  c.nkv = nkv;
  c.hd = hd;
  c.kv_len.resize(static_cast<size_t>(tq));
  for (int32_t& l : c.kv_len) l = static_cast<int32_t>(rng.NextU64() % static_cast<uint64_t>(tk + 1));
  if (tq > 3) c.kv_len[3] = 0;
  if (with_valid) {
    c.key_valid.resize(static_cast<size_t>(tk));
    for (uint8_t& v : c.key_valid) v = rng.Uniform() < 0.7f ? 1 : 0;
    if (tq > 5 && tk >= 4) {
      c.kv_len[5] = 4;
      for (int j = 0; j < 4; ++j) c.key_valid[j] = 0;
    }
  }
  return c;
}

// Whether query i sees any key (its output must then be exactly zero otherwise).
bool SeesAnyKey(const AttnCase& c, int64_t i) {
  for (int64_t j = 0; j < std::min<int64_t>(c.kv_len[i], c.tk); ++j) {
    if (c.key_valid.empty() || c.key_valid[j] != 0) return true;
  }
  return false;
}

// How the fused bf16 tensor-core kernel's splits merge: the defaults of the test (the cluster
// combine off, so a combine kernel), or in a cluster for every split problem
// (BLURR_CUDA_ATTN_CLUSTER_COMBINE with no minimum of row blocks).
enum class Merge { kCombineKernel, kCluster };

// dtype, implementation, and for the fused bf16 kernels how the splits merge.
using Param = std::tuple<DType, AttentionImpl, Merge>;

std::string ParamName(const ::testing::TestParamInfo<Param>& info) {
  return absl::StrCat(DTypeName(std::get<0>(info.param)),
                      std::get<1>(info.param) == AttentionImpl::kNaive ? "_naive" : "_fused",
                      std::get<2>(info.param) == Merge::kCluster ? "_cluster" : "");
}

class CudaAttentionTest : public ::testing::TestWithParam<Param> {
 protected:
  void SetUp() override {
    BLURR_SKIP_WITHOUT_CUDA();
    if (cluster() && (dt() != DType::kBF16 || impl() != AttentionImpl::kFused)) {
      GTEST_SKIP() << "the cluster combine is the fused bf16 tensor-core kernel's";
    }
    const ScopedEnv cluster_env("BLURR_CUDA_ATTN_CLUSTER_COMBINE", cluster() ? "1" : "0");
    // Every split problem takes the cluster (by default only those of 16+ row blocks do).
    const ScopedEnv cluster_blocks("BLURR_CUDA_ATTN_CLUSTER_MIN_BLOCKS", cluster() ? "1" : "");
    auto cuda = CreateCudaBackend(0, dt());
    ASSERT_TRUE(cuda.ok()) << cuda.status();
    cuda_ = *std::move(cuda);
    cpu_ = CreateCpuBackend().value();
    const ::testing::UnitTest* unit = ::testing::UnitTest::GetInstance();
    const std::string name = unit->current_test_info()->name();
    rng_ = std::make_unique<Rng>(DeriveSeed(static_cast<uint64_t>(unit->random_seed()) + 5, name.data(), name.size()));
  }

  DType dt() const { return std::get<0>(GetParam()); }
  AttentionImpl impl() const { return std::get<1>(GetParam()); }
  Merge merge() const { return std::get<2>(GetParam()); }
  bool cluster() const { return merge() == Merge::kCluster; }
  double Tol() const { return dt() == DType::kF32 ? 1e-5 : 1e-2; }

  // A case's inputs on the device and its CPU reference output.
  struct Prepared {
    Tensor ref;  // host F32 [Tq, NH·HD]
    Tensor q, k, v;
    AttentionMask mask;
    Guarded out;
    float scale = 1.0f;
  };
  Prepared Prepare(const AttnCase& c) {
    const int64_t qw = int64_t{c.nh} * c.hd, kvw = int64_t{c.nkv} * c.hd;
    std::vector<float> q = AsStored(RandomValues(*rng_, c.tq * qw), dt());
    std::vector<float> k = AsStored(RandomValues(*rng_, c.tk * kvw), dt());
    std::vector<float> v = AsStored(RandomValues(*rng_, c.tk * kvw), dt());
    // Keys no query may see hold NaN: they must never enter the arithmetic.
    int32_t max_len = 0;
    for (int32_t l : c.kv_len) max_len = std::max(max_len, l);
    for (int64_t j = 0; j < c.tk; ++j) {
      if (j < max_len && (c.key_valid.empty() || c.key_valid[j] != 0)) continue;
      for (int64_t d = 0; d < kvw; ++d) k[j * kvw + d] = v[j * kvw + d] = NAN;
    }
    Prepared p;
    p.scale = 1.0f / std::sqrt(static_cast<float>(c.hd));
    p.ref = HostF32({c.tq, qw}, std::vector<float>(c.tq * qw));
    AttentionMask host_mask;
    host_mask.kv_len = Tensor::Host(DType::kI32, {c.tq}).value();
    std::memcpy(host_mask.kv_len.raw(), c.kv_len.data(), c.kv_len.size() * 4);
    if (!c.key_valid.empty()) {
      host_mask.key_valid = Tensor::Host(DType::kU8, {c.tk}).value();
      std::memcpy(host_mask.key_valid.raw(), c.key_valid.data(), c.key_valid.size());
    }
    const absl::Status cpu_status = cpu_->Attention(HostF32({c.tq, qw}, q), HostF32({c.tk, kvw}, k),
                                                    HostF32({c.tk, kvw}, v), host_mask, c.nh, c.nkv, c.hd, p.scale,
                                                    AttentionImpl::kNaive, p.ref);
    EXPECT_TRUE(cpu_status.ok()) << cpu_status;
    p.mask.kv_len = UploadRaw(*cuda_, DType::kI32, {c.tq}, c.kv_len);
    if (!c.key_valid.empty()) p.mask.key_valid = UploadRaw(*cuda_, DType::kU8, {c.tk}, c.key_valid);
    p.q = Upload(*cuda_, dt(), {c.tq, qw}, q);
    p.k = Upload(*cuda_, dt(), {c.tk, kvw}, k);
    p.v = Upload(*cuda_, dt(), {c.tk, kvw}, v);
    p.out = MakeGuarded(*cuda_, dt(), {c.tq, qw});
    return p;
  }

  // The device output of `c` against its reference (and zeros where a query sees no key).
  std::vector<float> Verify(const AttnCase& c, const Prepared& p) {
    const int64_t qw = int64_t{c.nh} * c.hd;
    const std::vector<float> got = ReadChecked(*cuda_, p.out, c.name);
    EXPECT_LE(RelL2(got, HostValues(p.ref)), Tol());
    for (int64_t i = 0; i < c.tq; ++i) {
      if (SeesAnyKey(c, i)) continue;
      size_t nonzero = 0;
      for (int64_t d = 0; d < qw; ++d) nonzero += got[i * qw + d] != 0.0f;
      EXPECT_EQ(nonzero, 0u) << "query " << i << " sees no key: its output must be zeros";
    }
    return got;
  }

  // Runs `c` on both backends and compares; returns the device output.
  std::vector<float> Check(const AttnCase& c) {
    SCOPED_TRACE(c.name);
    const Prepared p = Prepare(c);
    const absl::Status st = cuda_->Attention(p.q, p.k, p.v, p.mask, c.nh, c.nkv, c.hd, p.scale, impl(), p.out.view);
    EXPECT_TRUE(st.ok()) << st;
    if (!st.ok()) return {};
    return Verify(c, p);
  }

  // Runs the cases (one head layout) as one AttentionBatch and checks each against its reference.
  void CheckBatch(const std::vector<AttnCase>& cases) {
    std::vector<Prepared> prepared;
    std::vector<Backend::AttentionProblem> problems;
    for (const AttnCase& c : cases) prepared.push_back(Prepare(c));
    for (const Prepared& p : prepared) problems.push_back({p.q, p.k, p.v, p.mask, p.out.view});
    const AttnCase& c0 = cases.front();
    const absl::Status st = cuda_->AttentionBatch(problems, c0.nh, c0.nkv, c0.hd, prepared[0].scale, impl());
    ASSERT_TRUE(st.ok()) << st;
    for (size_t i = 0; i < cases.size(); ++i) {
      SCOPED_TRACE(absl::StrCat("batch of ", cases.size(), ", problem ", i, ": ", cases[i].name));
      Verify(cases[i], prepared[i]);
    }
  }

  std::unique_ptr<Backend> cuda_;
  std::unique_ptr<Backend> cpu_;
  std::unique_ptr<Rng> rng_;
};

INSTANTIATE_TEST_SUITE_P(Impls, CudaAttentionTest,
                         ::testing::Combine(::testing::Values(DType::kF32, DType::kBF16),
                                            ::testing::Values(AttentionImpl::kNaive, AttentionImpl::kFused),
                                            ::testing::Values(Merge::kCombineKernel, Merge::kCluster)),
                         ParamName);

TEST_P(CudaAttentionTest, Pi0PrefixShapes) {
  Check(Prefix("prefix_304_one_camera", PrefixValid({true}, 30)));
  Check(Prefix("prefix_816_middle_camera_masked", PrefixValid({true, false, true}, 20)));
}

TEST_P(CudaAttentionTest, Pi0SuffixShapes) {
  Check(Suffix("suffix_51_over_355", PrefixValid({true}, 30)));
  Check(Suffix("suffix_51_over_867", PrefixValid({true, false, true}, 20)));
  AttnCase actions_only = Suffix("suffix_50_actions_over_867", PrefixValid({true, true, true}, 48));
  actions_only.tq = 50;  // the state row's K/V cached: only the actions query
  actions_only.kv_len.erase(actions_only.kv_len.begin());
  Check(actions_only);
}

// A batch of robots' attention in one AttentionBatch (the bf16 fused path: one launch of the
// tensor-core kernel per 32 problems, split-KV merged in a cluster; otherwise one call each): every
// problem equals its own reference, whatever its neighbours' lengths.
TEST_P(CudaAttentionTest, AttentionBatchEqualsEachProblemAlone) {
  const int64_t launches0 = GetCudaBackendInfo(*cuda_)->attention_batch_launches;
  // The denoise of three robots at step 0: each one's state query alone and its 50 actions.
  std::vector<AttnCase> suffix;
  for (const auto& [name, valid] :
       std::vector<std::pair<std::string, std::vector<uint8_t>>>{{"robot_a", PrefixValid({true}, 30)},
                                                                 {"robot_b", PrefixValid({true, false}, 12)},
                                                                 {"robot_c", PrefixValid({true, true, true}, 48)}}) {
    AttnCase all = Suffix(name, valid);
    AttnCase state = all;
    state.name = name + "_state";
    state.tq = 1;
    state.kv_len.resize(1);
    AttnCase actions = all;
    actions.name = name + "_actions";
    actions.tq = 50;
    actions.kv_len.erase(actions.kv_len.begin());
    suffix.push_back(state);
    suffix.push_back(actions);
  }
  CheckBatch(suffix);
  // The prefixes of two robots of different camera counts.
  CheckBatch({Prefix("prefix_a", PrefixValid({true}, 30)), Prefix("prefix_b", PrefixValid({true, false, true}, 7))});
  // Two SigLIP images (multi-head, head dim 72).
  AttnCase second = SigLip();
  second.name += "_second";
  CheckBatch({SigLip(), second});
  // 40 small grouped-query problems: two launches of the batch kernel.
  std::vector<AttnCase> many;
  for (int i = 0; i < 40; ++i) {
    many.push_back(Odd(absl::StrCat("gqa_", i), *rng_, 1 + (i * 7) % 45, 5 + (i * 13) % 150, 4, 2, 64, i % 2 == 0));
  }
  CheckBatch(many);
  const int64_t launches = GetCudaBackendInfo(*cuda_)->attention_batch_launches - launches0;
  if (dt() == DType::kBF16 && impl() == AttentionImpl::kFused) {
    EXPECT_EQ(launches, 5) << "one launch per batch, two for the 40 problems";
  } else {
    EXPECT_EQ(launches, 0) << "only bf16 fused attention has the batch kernel";
  }
}

TEST_P(CudaAttentionTest, Pi0JointPass) { Check(Joint("joint_867", PrefixValid({true, true, false}, 9))); }

TEST_P(CudaAttentionTest, SigLipShape) { Check(SigLip()); }

TEST_P(CudaAttentionTest, OddSizesAndMasks) {
  Check(Odd("gqa_37x53_hd16", *rng_, 37, 53, 4, 2, 16, true));
  Check(Odd("mha_70x95_hd64", *rng_, 70, 95, 3, 3, 64, true));
  Check(Odd("mqa_130x200_hd128", *rng_, 130, 200, 4, 1, 128, false));
  Check(Odd("mqa_3x5_hd256", *rng_, 3, 5, 8, 1, 256, true));
  Check(Odd("gqa_129x33_hd72", *rng_, 129, 33, 6, 3, 72, true));
  Check(Odd("gqa_90x300_hd128", *rng_, 90, 300, 4, 2, 128, true));
  Check(Odd("gqa_40x300_hd72", *rng_, 40, 300, 6, 3, 72, true));  // split GQA at head dim 72 (padded to 80)
  Check(Odd("one_query_one_key", *rng_, 1, 1, 1, 1, 16, false));
  // A batch's suffix per robot: its state query alone, its 50 action queries alone (pi0 MQA, HD 256).
  Check(Odd("mqa_1x310_hd256", *rng_, 1, 310, 8, 1, 256, true));
  Check(Odd("mqa_50x357_hd256", *rng_, 50, 357, 8, 1, 256, true));
  AttnCase all_masked = Odd("every_row_masked", *rng_, 9, 40, 2, 1, 16, true);
  for (uint8_t& v : all_masked.key_valid) v = 0;
  Check(all_masked);
  AttnCase no_keys;
  no_keys.name = "no_keys";
  no_keys.tq = 4;
  no_keys.tk = 0;
  no_keys.nh = 2;
  no_keys.nkv = 1;
  no_keys.hd = 16;
  no_keys.kv_len.assign(4, 0);
  Check(no_keys);
}

// Long key ranges (fused: several key splits), kv_len varying inside a query tile.
TEST_P(CudaAttentionTest, LongKeysWithRaggedLengths) {
  AttnCase c = Odd("ragged_200x2000_hd64", *rng_, 200, 2000, 2, 1, 64, true);
  for (size_t i = 0; i < c.kv_len.size(); ++i) c.kv_len[i] = static_cast<int32_t>(1000 + (i * 37) % 1001);
  c.kv_len[7] = 0;
  Check(c);
}

TEST_P(CudaAttentionTest, HeadDimsTheFusedKernelLacks) {
  AttnCase c = Odd("hd40", *rng_, 20, 30, 2, 1, 40, true);
  if (impl() == AttentionImpl::kNaive) {
    Check(c);
    return;
  }
  const Tensor q = cuda_->Allocate(dt(), {20, 80}).value(), k = cuda_->Allocate(dt(), {30, 40}).value();
  Tensor out = cuda_->Allocate(dt(), {20, 80}).value();
  const AttentionMask mask{UploadRaw(*cuda_, DType::kI32, {20}, c.kv_len), Tensor()};
  const absl::Status st = cuda_->Attention(q, k, k, mask, 2, 1, 40, 0.1f, AttentionImpl::kFused, out);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << st;
  EXPECT_THAT(std::string(st.message()), ::testing::HasSubstr("Attention"));
}

TEST_P(CudaAttentionTest, MaskArgumentsAreChecked) {
  const Tensor q = cuda_->Allocate(dt(), {4, 32}).value(), k = cuda_->Allocate(dt(), {6, 16}).value();
  Tensor out = cuda_->Allocate(dt(), {4, 32}).value();
  const Tensor len4 = UploadRaw(*cuda_, DType::kI32, {4}, std::vector<int32_t>(4, 6));
  const Tensor len5 = UploadRaw(*cuda_, DType::kI32, {5}, std::vector<int32_t>(5, 6));
  const Tensor valid5 = UploadRaw(*cuda_, DType::kU8, {5}, std::vector<uint8_t>(5, 1));
  for (const AttentionMask& bad : {AttentionMask{Tensor(), Tensor()}, AttentionMask{len5, Tensor()},
                                   AttentionMask{len4, valid5}}) {
    const absl::Status st = cuda_->Attention(q, k, k, bad, 2, 1, 16, 0.25f, impl(), out);
    EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << st;
  }
  EXPECT_EQ(cuda_->Attention(q, k, k, AttentionMask{len4, Tensor()}, 2, 2, 16, 0.25f, impl(), out).code(),
            absl::StatusCode::kInvalidArgument);  // k is [Tk, NKV·HD = 32] for 2 KV heads
  EXPECT_EQ(cuda_->Attention(q, k, k, AttentionMask{len4, Tensor()}, 3, 1, 16, 0.25f, impl(), out).code(),
            absl::StatusCode::kInvalidArgument);
}

// AttentionOfQkv reads q, k and v in place as column views of the fused projection: each problem
// equals SplitQkvRope then AttentionBatch on this backend bit for bit, and the CPU reference's
// AttentionOfQkv within the tolerance, and the workspace q, k, v is never written (no split ran).
// SigLIP's layer (1 and 3 images of 16 heads of 72; tensor cores in bf16, one launch of the batch
// kernel for several), grouped- and multi-query layouts with ragged masks, head dim 16 (the SIMT
// kernel), and a projection one element off 16-byte alignment (the SIMT kernel with strides: against
// the reference only, since the split's aligned outputs take the tensor cores). Then the checks: a
// problem count that does not divide the rows, a projection of another dtype, a mask on the host.
TEST_P(CudaAttentionTest, AttentionOfQkvIsTheSplitThenTheAttention) {
  struct QkvCase {
    std::string name;
    int64_t problems = 1, t = 1;
    int nh = 1, nkv = 1, hd = 16;
    bool ragged = false;
    bool misaligned = false;  // qkv starts one element past a 16-byte boundary
  };
  for (const QkvCase& c : {QkvCase{"siglip_1_image", 1, 256, 16, 16, 72, false},
                           QkvCase{"siglip_3_images", 3, 256, 16, 16, 72, false},
                           QkvCase{"gqa_2x70_hd64", 2, 70, 4, 2, 64, true},
                           QkvCase{"mqa_3x33_hd128", 3, 33, 2, 1, 128, true},
                           QkvCase{"mha_1x40_hd72", 1, 40, 3, 3, 72, true},
                           QkvCase{"mha_2x21_hd16", 2, 21, 2, 2, 16, true},
                           QkvCase{"siglip_2_images_misaligned", 2, 256, 16, 16, 72, false, true}}) {
    SCOPED_TRACE(c.name);
    const int64_t rows = c.problems * c.t;
    const int64_t qw = int64_t{c.nh} * c.hd, kvw = int64_t{c.nkv} * c.hd, width = qw + 2 * kvw;
    const std::vector<float> qkv = AsStored(RandomValues(*rng_, rows * width), dt());
    std::vector<int32_t> kv_len(static_cast<size_t>(c.t), static_cast<int32_t>(c.t));
    std::vector<uint8_t> key_valid;
    if (c.ragged) {
      for (int32_t& l : kv_len) l = static_cast<int32_t>(rng_->NextU64() % static_cast<uint64_t>(c.t + 1));
      key_valid.resize(static_cast<size_t>(c.t));
      for (uint8_t& v : key_valid) v = rng_->Uniform() < 0.7f ? 1 : 0;
    }
    const float scale = 1.0f / std::sqrt(static_cast<float>(c.hd));
    AttentionMask host_mask;
    host_mask.kv_len = Tensor::Host(DType::kI32, {c.t}).value();
    std::memcpy(host_mask.kv_len.raw(), kv_len.data(), kv_len.size() * 4);
    AttentionMask mask;
    mask.kv_len = UploadRaw(*cuda_, DType::kI32, {c.t}, kv_len);
    if (c.ragged) {
      host_mask.key_valid = Tensor::Host(DType::kU8, {c.t}).value();
      std::memcpy(host_mask.key_valid.raw(), key_valid.data(), key_valid.size());
      mask.key_valid = UploadRaw(*cuda_, DType::kU8, {c.t}, key_valid);
    }
    Tensor ref = HostF32({rows, qw}, std::vector<float>(rows * qw));
    const absl::Status cpu_status = cpu_->AttentionOfQkv(
        HostF32({rows, width}, qkv), c.problems, host_mask, c.nh, c.nkv, c.hd, scale, AttentionImpl::kNaive,
        HostF32({rows, qw}, std::vector<float>(rows * qw)), HostF32({rows, kvw}, std::vector<float>(rows * kvw)),
        HostF32({rows, kvw}, std::vector<float>(rows * kvw)), ref);
    ASSERT_TRUE(cpu_status.ok()) << cpu_status;

    Tensor d_qkv;
    if (c.misaligned) {
      const size_t es = DTypeSize(dt());
      auto storage = cuda_->AllocateStorage(static_cast<size_t>(rows * width + 8) * es);
      ASSERT_TRUE(storage.ok()) << storage.status();
      d_qkv = Tensor::FromStorage(*storage, es, dt(), {rows, width}).value();
      ASSERT_TRUE(cuda_->CopyFromHost(HostF32({rows, width}, qkv), d_qkv).ok());
    } else {
      d_qkv = Upload(*cuda_, dt(), {rows, width}, qkv);
    }
    const int64_t launches0 = GetCudaBackendInfo(*cuda_)->attention_batch_launches;
    const Guarded wq = MakeGuarded(*cuda_, dt(), {rows, qw});
    const Guarded wk = MakeGuarded(*cuda_, dt(), {rows, kvw});
    const Guarded wv = MakeGuarded(*cuda_, dt(), {rows, kvw});
    const Guarded out = MakeGuarded(*cuda_, dt(), {rows, qw});
    const absl::Status st = cuda_->AttentionOfQkv(d_qkv, c.problems, mask, c.nh, c.nkv, c.hd, scale, impl(), wq.view,
                                                  wk.view, wv.view, out.view);
    ASSERT_TRUE(st.ok()) << st;
    const bool batch_kernel = dt() == DType::kBF16 && impl() == AttentionImpl::kFused && c.problems >= 2 &&
                              c.hd != 16 && !c.misaligned;
    EXPECT_EQ(GetCudaBackendInfo(*cuda_)->attention_batch_launches - launches0, batch_kernel ? 1 : 0)
        << "the batch kernel runs several problems of the tensor-core layouts in one launch";
    const std::vector<float> got = ReadChecked(*cuda_, out, c.name);
    EXPECT_LE(RelL2(got, HostValues(ref)), Tol());
    for (const Guarded* w : {&wq, &wk, &wv}) {
      EXPECT_EQ(gpu_test::DamagedGuardBytes(*cuda_, *w), 0u);
      EXPECT_EQ(gpu_test::CountNonFinite(Download(*cuda_, w->view)), static_cast<size_t>(w->view.numel()))
          << "the workspace must still hold its poison: the projection is read in place";
    }

    const Tensor q = cuda_->Allocate(dt(), {rows, qw}).value();
    const Tensor k = cuda_->Allocate(dt(), {rows, kvw}).value();
    const Tensor v = cuda_->Allocate(dt(), {rows, kvw}).value();
    const Tensor split_out = cuda_->Allocate(dt(), {rows, qw}).value();
    ASSERT_TRUE(cuda_->SplitQkvRope(d_qkv, Tensor(), c.nh, c.nkv, c.hd, 0.0f, q, k, v).ok());
    std::vector<Backend::AttentionProblem> problems;
    for (int64_t i = 0; i < c.problems; ++i) {
      problems.push_back({q.Slice(i * c.t, (i + 1) * c.t), k.Slice(i * c.t, (i + 1) * c.t),
                          v.Slice(i * c.t, (i + 1) * c.t), mask, split_out.Slice(i * c.t, (i + 1) * c.t)});
    }
    ASSERT_TRUE(cuda_->AttentionBatch(problems, c.nh, c.nkv, c.hd, scale, impl()).ok());
    if (!c.misaligned) {
      EXPECT_EQ(Download(*cuda_, split_out), got) << "in place and split differ";
    }
  }
  // The shared checks, with the op's name.
  const Tensor qkv = Upload(*cuda_, dt(), {10, 64}, AsStored(RandomValues(*rng_, 640), dt()));
  const Tensor q = cuda_->Allocate(dt(), {10, 32}).value(), k = cuda_->Allocate(dt(), {10, 16}).value();
  Tensor out = cuda_->Allocate(dt(), {10, 32}).value();
  const AttentionMask mask{UploadRaw(*cuda_, DType::kI32, {5}, std::vector<int32_t>(5, 5)), Tensor()};
  EXPECT_TRUE(cuda_->AttentionOfQkv(qkv, 2, mask, 2, 1, 16, 0.25f, impl(), q, k, k, out).ok());
  const absl::Status bad = cuda_->AttentionOfQkv(qkv, 3, mask, 2, 1, 16, 0.25f, impl(), q, k, k, out);
  EXPECT_EQ(bad.code(), absl::StatusCode::kInvalidArgument) << bad;
  EXPECT_THAT(std::string(bad.message()), ::testing::HasSubstr("AttentionOfQkv"));
  // The backend's own: a projection not in the activation dtype, a kv_len on the host.
  const Tensor other = cuda_->Allocate(dt() == DType::kF32 ? DType::kBF16 : DType::kF32, {10, 64}).value();
  const absl::Status wrong_dtype = cuda_->AttentionOfQkv(other, 2, mask, 2, 1, 16, 0.25f, impl(), q, k, k, out);
  EXPECT_EQ(wrong_dtype.code(), absl::StatusCode::kInvalidArgument) << wrong_dtype;
  EXPECT_THAT(std::string(wrong_dtype.message()), ::testing::HasSubstr("qkv"));
  Tensor host_len = Tensor::Host(DType::kI32, {5}).value();
  for (int i = 0; i < 5; ++i) host_len.data<int32_t>()[i] = 5;
  const absl::Status host_mask =
      cuda_->AttentionOfQkv(qkv, 2, AttentionMask{host_len, Tensor()}, 2, 1, 16, 0.25f, impl(), q, k, k, out);
  EXPECT_EQ(host_mask.code(), absl::StatusCode::kInvalidArgument) << host_mask;
  EXPECT_THAT(std::string(host_mask.message()), ::testing::HasSubstr("kv_len"));
}

// A captured attention replays to the same bits as the direct call (the fused split-KV partials
// and the naive scores live in the backend's scratch, which the graph keeps).
TEST_P(CudaAttentionTest, GraphReplayIsBitwiseTheDirectCall) {
  const AttnCase c = Suffix("suffix_51_over_355", PrefixValid({true}, 30));
  const int64_t qw = int64_t{c.nh} * c.hd, kvw = int64_t{c.nkv} * c.hd;
  const Tensor q = Upload(*cuda_, dt(), {c.tq, qw}, AsStored(RandomValues(*rng_, c.tq * qw), dt()));
  const Tensor k = Upload(*cuda_, dt(), {c.tk, kvw}, AsStored(RandomValues(*rng_, c.tk * kvw), dt()));
  const Tensor v = Upload(*cuda_, dt(), {c.tk, kvw}, AsStored(RandomValues(*rng_, c.tk * kvw), dt()));
  const AttentionMask mask{UploadRaw(*cuda_, DType::kI32, {c.tq}, c.kv_len),
                           UploadRaw(*cuda_, DType::kU8, {c.tk}, c.key_valid)};
  Tensor out = cuda_->Allocate(dt(), {c.tq, qw}).value();
  ASSERT_TRUE(cuda_->Attention(q, k, v, mask, c.nh, c.nkv, c.hd, 0.0625f, impl(), out).ok());
  const std::vector<float> direct = Download(*cuda_, out);
  ASSERT_TRUE(cuda_->BeginCapture().ok());
  ASSERT_TRUE(cuda_->Attention(q, k, v, mask, c.nh, c.nkv, c.hd, 0.0625f, impl(), out).ok());
  auto graph = cuda_->EndCapture();
  ASSERT_TRUE(graph.ok()) << graph.status();
  ASSERT_TRUE(cuda_->CopyFromHost(HostF32(out.shape(), std::vector<float>(out.numel(), NAN)), out).ok());
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(cuda_->Replay(**graph).ok());
  EXPECT_EQ(Download(*cuda_, out), direct);
}

}  // namespace
}  // namespace blurr
