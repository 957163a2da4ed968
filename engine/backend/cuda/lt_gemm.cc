#include "engine/backend/cuda/lt_gemm.h"

#include <algorithm>
#include <string>
#include <utility>

#include "absl/strings/str_cat.h"
#include "engine/core/status.h"

namespace blurr::cuda_internal {
namespace {

absl::Status LtStatus(cublasStatus_t status, absl::string_view what) {
  if (status == CUBLAS_STATUS_SUCCESS) return absl::OkStatus();
  return absl::InternalError(
      absl::StrCat(what, ": ", cublasLtGetStatusName(status), ": ", cublasLtGetStatusString(status)));
}

// Largest power of two (at most 256) dividing the address: what the heuristic must assume.
uint16_t Alignment(const void* ptr) {
  const auto address = reinterpret_cast<uintptr_t>(ptr);
  if (address == 0) return 256;
  const uintptr_t low = address & (~address + 1);
  return static_cast<uint16_t>(low >= 256 ? 256 : low);
}

template <typename V>
cublasStatus_t SetDesc(cublasLtMatmulDesc_t desc, cublasLtMatmulDescAttributes_t attribute, const V& value) {
  return cublasLtMatmulDescSetAttribute(desc, attribute, &value, sizeof(value));
}

template <typename V>
cublasStatus_t SetPref(cublasLtMatmulPreference_t pref, cublasLtMatmulPreferenceAttributes_t attribute,
                       const V& value) {
  return cublasLtMatmulPreferenceSetAttribute(pref, attribute, &value, sizeof(value));
}

}  // namespace

LtGemm::Plan::~Plan() {
  if (y_layout != nullptr) cublasLtMatrixLayoutDestroy(y_layout);
  if (x_layout != nullptr) cublasLtMatrixLayoutDestroy(x_layout);
  if (w_layout != nullptr) cublasLtMatrixLayoutDestroy(w_layout);
  if (desc != nullptr) cublasLtMatmulDescDestroy(desc);
}

absl::StatusOr<std::unique_ptr<LtGemm>> LtGemm::Create(void* workspace, size_t workspace_bytes, bool autotune,
                                                       bool split_k) {
  cublasLtHandle_t handle = nullptr;
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtCreate(&handle), "cublasLtCreate"));
  return std::unique_ptr<LtGemm>(new LtGemm(handle, workspace, workspace_bytes, autotune, split_k));
}

LtGemm::~LtGemm() {
  plans_.clear();
  if (tune_stream_ != nullptr) (void)cudaStreamDestroy(tune_stream_);
  if (handle_ != nullptr) cublasLtDestroy(handle_);
}

absl::StatusOr<std::unique_ptr<LtGemm::Plan>> LtGemm::MakePlan(const Key& key, const void* bias, bool gelu) {
  auto plan = std::make_unique<Plan>();
  plan->has_bias = key.has_bias;
  plan->gelu_fused = gelu;
  const std::string where = absl::StrCat("cuBLASLt plan M=", key.m, " N=", key.n, " K=", key.k);
  BLURR_RETURN_IF_ERROR(
      LtStatus(cublasLtMatmulDescCreate(&plan->desc, CUBLAS_COMPUTE_32F, CUDA_R_32F), where + ": MatmulDescCreate"));
  const cublasOperation_t trans_w = CUBLAS_OP_T;
  const cublasOperation_t trans_x = CUBLAS_OP_N;
  BLURR_RETURN_IF_ERROR(LtStatus(SetDesc(plan->desc, CUBLASLT_MATMUL_DESC_TRANSA, trans_w), where + ": TRANSA"));
  BLURR_RETURN_IF_ERROR(LtStatus(SetDesc(plan->desc, CUBLASLT_MATMUL_DESC_TRANSB, trans_x), where + ": TRANSB"));
  cublasLtEpilogue_t epilogue = CUBLASLT_EPILOGUE_DEFAULT;
  if (key.has_bias) epilogue = gelu ? CUBLASLT_EPILOGUE_GELU_BIAS : CUBLASLT_EPILOGUE_BIAS;
  else if (gelu) epilogue = CUBLASLT_EPILOGUE_GELU;
  BLURR_RETURN_IF_ERROR(LtStatus(SetDesc(plan->desc, CUBLASLT_MATMUL_DESC_EPILOGUE, epilogue), where + ": EPILOGUE"));
  if (key.has_bias) {
    const int32_t bias_type = key.cd_type;
    BLURR_RETURN_IF_ERROR(
        LtStatus(SetDesc(plan->desc, CUBLASLT_MATMUL_DESC_BIAS_DATA_TYPE, bias_type), where + ": BIAS_DATA_TYPE"));
    // The heuristic reads the bias pointer's alignment from the descriptor.
    BLURR_RETURN_IF_ERROR(
        LtStatus(SetDesc(plan->desc, CUBLASLT_MATMUL_DESC_BIAS_POINTER, bias), where + ": BIAS_POINTER"));
  }
  const auto ab = static_cast<cudaDataType_t>(key.ab_type);
  const auto cd = static_cast<cudaDataType_t>(key.cd_type);
  const auto m = static_cast<uint64_t>(key.m), n = static_cast<uint64_t>(key.n);
  const auto slice = static_cast<uint64_t>(key.k / key.k_splits);
  BLURR_RETURN_IF_ERROR(
      LtStatus(cublasLtMatrixLayoutCreate(&plan->w_layout, ab, slice, n, key.k), where + ": layout w"));
  BLURR_RETURN_IF_ERROR(
      LtStatus(cublasLtMatrixLayoutCreate(&plan->x_layout, ab, slice, m, key.k), where + ": layout x"));
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatrixLayoutCreate(&plan->y_layout, cd, n, m, key.n), where + ": layout y"));
  if (key.k_splits > 1) {
    const int32_t count = key.k_splits;
    const int64_t ab_stride = key.k / key.k_splits, y_stride = key.m * key.n;
    for (auto [layout, stride] : {std::pair{plan->w_layout, ab_stride}, std::pair{plan->x_layout, ab_stride},
                                  std::pair{plan->y_layout, y_stride}}) {
      BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatrixLayoutSetAttribute(layout, CUBLASLT_MATRIX_LAYOUT_BATCH_COUNT,
                                                                      &count, sizeof(count)),
                                     where + ": BATCH_COUNT"));
      BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatrixLayoutSetAttribute(
                                         layout, CUBLASLT_MATRIX_LAYOUT_STRIDED_BATCH_OFFSET, &stride, sizeof(stride)),
                                     where + ": STRIDED_BATCH_OFFSET"));
    }
  }

  cublasLtMatmulPreference_t pref = nullptr;
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatmulPreferenceCreate(&pref), where + ": PreferenceCreate"));
  struct PrefGuard {
    cublasLtMatmulPreference_t pref;
    ~PrefGuard() { cublasLtMatmulPreferenceDestroy(pref); }
  } guard{pref};
  const uint64_t workspace = workspace_bytes_;
  const uint32_t align_w = key.align_w, align_x = key.align_x, align_y = key.align_y;
  BLURR_RETURN_IF_ERROR(
      LtStatus(SetPref(pref, CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES, workspace), where + ": MAX_WORKSPACE"));
  BLURR_RETURN_IF_ERROR(LtStatus(SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES, align_w), where + ": ALIGN_A"));
  BLURR_RETURN_IF_ERROR(LtStatus(SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES, align_x), where + ": ALIGN_B"));
  BLURR_RETURN_IF_ERROR(LtStatus(SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES, align_y), where + ": ALIGN_C"));
  BLURR_RETURN_IF_ERROR(LtStatus(SetPref(pref, CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES, align_y), where + ": ALIGN_D"));

  const int wanted = autotune_ ? kCandidates : 1;
  std::vector<cublasLtMatmulHeuristicResult_t> results(static_cast<size_t>(wanted));
  int found = 0;
  const cublasStatus_t status =
      cublasLtMatmulAlgoGetHeuristic(handle_, plan->desc, plan->w_layout, plan->x_layout, plan->y_layout,
                                     plan->y_layout, pref, wanted, results.data(), &found);
  if (status == CUBLAS_STATUS_NOT_SUPPORTED || (status == CUBLAS_STATUS_SUCCESS && found == 0)) {
    return absl::NotFoundError(absl::StrCat(where, ": the cuBLASLt heuristic offers no algorithm"));
  }
  BLURR_RETURN_IF_ERROR(LtStatus(status, where + ": AlgoGetHeuristic"));
  BLURR_RETURN_IF_ERROR(LtStatus(results[0].state, where + ": heuristic result"));
  for (int i = 0; i < found; ++i) {
    const cublasLtMatmulHeuristicResult_t& result = results[static_cast<size_t>(i)];
    if (result.state == CUBLAS_STATUS_SUCCESS) plan->candidates.push_back(result);
  }
  if (autotune_ && split_k_ && key.m <= kSplitKMaxM && key.k_splits == 1) AddSplitKCandidates(*plan, key.k);
  plan->algo = plan->candidates.front().algo;
  plan->tuned = plan->candidates.size() < 2;  // nothing to choose between
  return plan;
}

void LtGemm::AddSplitKCandidates(Plan& plan, int64_t k) {
  std::vector<cublasLtMatmulHeuristicResult_t> added;
  const size_t bases = std::min<size_t>(plan.candidates.size(), kSplitKBases);
  for (size_t i = 0; i < bases; ++i) {
    const cublasLtMatmulAlgo_t base = plan.candidates[i].algo;
    size_t written = 0;
    int32_t splits_now = 1;
    int32_t can_split = 0;
    uint32_t schemes = 0;
    if (cublasLtMatmulAlgoConfigGetAttribute(&base, CUBLASLT_ALGO_CONFIG_SPLITK_NUM, &splits_now, sizeof(splits_now),
                                             &written) != CUBLAS_STATUS_SUCCESS ||
        splits_now > 1) {
      continue;  // already split by the heuristic (it is timed as it is)
    }
    if (cublasLtMatmulAlgoCapGetAttribute(&base, CUBLASLT_ALGO_CAP_SPLITK_SUPPORT, &can_split, sizeof(can_split),
                                          &written) != CUBLAS_STATUS_SUCCESS ||
        can_split == 0 ||
        cublasLtMatmulAlgoCapGetAttribute(&base, CUBLASLT_ALGO_CAP_REDUCTION_SCHEME_MASK, &schemes, sizeof(schemes),
                                          &written) != CUBLAS_STATUS_SUCCESS) {
      continue;
    }
    // fp32 partials in the workspace, else the in-place reduction in split order (never the bf16
    // partials of OUTPUT_TYPE: a second rounding).
    uint32_t scheme = CUBLASLT_REDUCTION_SCHEME_NONE;
    if ((schemes & CUBLASLT_REDUCTION_SCHEME_COMPUTE_TYPE) != 0) {
      scheme = CUBLASLT_REDUCTION_SCHEME_COMPUTE_TYPE;
    } else if ((schemes & CUBLASLT_REDUCTION_SCHEME_INPLACE) != 0) {
      scheme = CUBLASLT_REDUCTION_SCHEME_INPLACE;
    } else {
      continue;
    }
    for (int32_t splits : {2, 4, 8, 16}) {
      if (k / splits < kSplitKMinSlice) break;
      cublasLtMatmulAlgo_t algo = base;
      if (cublasLtMatmulAlgoConfigSetAttribute(&algo, CUBLASLT_ALGO_CONFIG_SPLITK_NUM, &splits, sizeof(splits)) !=
              CUBLAS_STATUS_SUCCESS ||
          cublasLtMatmulAlgoConfigSetAttribute(&algo, CUBLASLT_ALGO_CONFIG_REDUCTION_SCHEME, &scheme,
                                               sizeof(scheme)) != CUBLAS_STATUS_SUCCESS) {
        continue;
      }
      cublasLtMatmulHeuristicResult_t checked = {};
      if (cublasLtMatmulAlgoCheck(handle_, plan.desc, plan.w_layout, plan.x_layout, plan.y_layout, plan.y_layout,
                                  &algo, &checked) != CUBLAS_STATUS_SUCCESS ||
          checked.workspaceSize > workspace_bytes_) {
        continue;
      }
      checked.algo = algo;  // the check reports on the algo, it does not copy it
      checked.state = CUBLAS_STATUS_SUCCESS;
      added.push_back(checked);
    }
  }
  if (added.empty()) return;
  plan.first_split_k = plan.candidates.size();
  plan.candidates.insert(plan.candidates.end(), added.begin(), added.end());
  split_k_candidates_ += added.size();
}

cublasStatus_t LtGemm::Enqueue(const Plan& plan, const cublasLtMatmulAlgo_t& algo, const LtGemmArgs& args, void* y,
                               cudaStream_t stream) {
  const float alpha = 1.0f;
  const float beta = args.accumulate ? 1.0f : 0.0f;
  return cublasLtMatmul(handle_, plan.desc, &alpha, args.w, plan.w_layout, args.x, plan.x_layout, &beta, y,
                        plan.y_layout, y, plan.y_layout, &algo, workspace_, workspace_bytes_, stream);
}

absl::Status LtGemm::Tune(Plan& plan, const LtGemmArgs& args, cudaStream_t stream) {
  plan.tuned = true;  // timed at most once, whatever happens below
  const std::string where = absl::StrCat("cuBLASLt tuning M=", args.m, " N=", args.n, " K=", args.k);
  auto cuda = [&](cudaError_t e, const char* what) -> absl::Status {
    if (e == cudaSuccess) return absl::OkStatus();
    return absl::InternalError(absl::StrCat(where, ": ", what, ": ", cudaGetErrorName(e), ": ", cudaGetErrorString(e)));
  };
  // The caller's queued work first: the timed runs get the GPU (and the workspace) to themselves.
  BLURR_RETURN_IF_ERROR(cuda(cudaStreamSynchronize(stream), "cudaStreamSynchronize"));
  if (tune_stream_ == nullptr) {
    BLURR_RETURN_IF_ERROR(cuda(cudaStreamCreateWithFlags(&tune_stream_, cudaStreamNonBlocking), "cudaStreamCreate"));
  }
  int device = 0, l2_bytes = 0;
  BLURR_RETURN_IF_ERROR(cuda(cudaGetDevice(&device), "cudaGetDevice"));
  BLURR_RETURN_IF_ERROR(cuda(cudaDeviceGetAttribute(&l2_bytes, cudaDevAttrL2CacheSize, device), "L2 size"));
  const size_t element = args.cd_type == CUDA_R_32F ? 4 : 2;
  const size_t out_bytes =
      static_cast<size_t>(args.m) * static_cast<size_t>(args.n) * static_cast<size_t>(args.k_splits) * element;
  const size_t flush_bytes = std::max<size_t>(size_t{2} * static_cast<size_t>(l2_bytes), size_t{8} << 20);

  // Temporary device memory (uncounted, freed before returning).
  // Without room for it the plan keeps the heuristic's first choice: timing is an optimization,
  // never a failure.
  void* out = nullptr;
  void* flush = nullptr;
  if (cudaMalloc(&out, out_bytes) != cudaSuccess ||
      cudaMalloc(&flush, flush_bytes) != cudaSuccess) {
    (void)cudaGetLastError();
    if (out != nullptr) (void)cudaFree(out);
    return absl::OkStatus();
  }
  struct Buffers {
    void* out;
    void* flush;
    ~Buffers() {
      (void)cudaFree(flush);
      (void)cudaFree(out);
    }
  } buffers{out, flush};
  constexpr int kReps = 5;
  cudaEvent_t events[2 * kReps] = {};
  struct Events {
    cudaEvent_t* e;
    ~Events() {
      for (int i = 0; i < 2 * kReps; ++i)
        if (e[i] != nullptr) (void)cudaEventDestroy(e[i]);
    }
  } event_guard{events};
  for (cudaEvent_t& e : events) BLURR_RETURN_IF_ERROR(cuda(cudaEventCreate(&e), "cudaEventCreate"));
  BLURR_RETURN_IF_ERROR(cuda(cudaMemsetAsync(out, 0, out_bytes, tune_stream_), "cudaMemsetAsync"));

  auto matmul = [&](const cublasLtMatmulAlgo_t& algo) { return Enqueue(plan, algo, args, out, tune_stream_); };
  float best_ms = 0.0f;
  size_t best = 0;
  bool any = false;
  for (size_t c = 0; c < plan.candidates.size(); ++c) {
    const cublasLtMatmulAlgo_t& algo = plan.candidates[c].algo;
    if (matmul(algo) != CUBLAS_STATUS_SUCCESS) continue;  // warm-up; a candidate that cannot run is skipped
    bool ran = true;
    for (int r = 0; r < kReps && ran; ++r) {
      BLURR_RETURN_IF_ERROR(cuda(cudaMemsetAsync(flush, r, flush_bytes, tune_stream_), "L2 flush"));
      BLURR_RETURN_IF_ERROR(cuda(cudaEventRecord(events[2 * r], tune_stream_), "cudaEventRecord"));
      ran = matmul(algo) == CUBLAS_STATUS_SUCCESS;
      BLURR_RETURN_IF_ERROR(cuda(cudaEventRecord(events[2 * r + 1], tune_stream_), "cudaEventRecord"));
    }
    BLURR_RETURN_IF_ERROR(cuda(cudaStreamSynchronize(tune_stream_), "cudaStreamSynchronize"));
    if (!ran) continue;
    float ms[kReps];
    for (int r = 0; r < kReps; ++r) {
      BLURR_RETURN_IF_ERROR(
          cuda(cudaEventElapsedTime(&ms[r], events[2 * r], events[2 * r + 1]), "cudaEventElapsedTime"));
    }
    std::nth_element(ms, ms + kReps / 2, ms + kReps);
    const float median = ms[kReps / 2];
    if (!any || median < best_ms) {
      any = true;
      best_ms = median;
      best = c;
    }
  }
  ++tuned_plans_;
  if (any && best != 0) ++retuned_plans_;
  if (any && best >= plan.first_split_k) ++split_k_plans_;
  if (any) plan.algo = plan.candidates[best].algo;
  return absl::OkStatus();
}

int64_t LtGemm::TuneBucket(int64_t m) {
  if (m <= 8) return m;
  int64_t power = 1;
  while (power * 2 <= m) power *= 2;
  const int64_t step = std::max<int64_t>(8, power / 8);
  return (m + step - 1) / step * step;
}

absl::StatusOr<LtGemm::Outcome> LtGemm::Run(const LtGemmArgs& args, cudaStream_t stream) {
  if (args.k_splits < 1 || args.k % args.k_splits != 0 ||
      (args.k_splits > 1 && (args.bias != nullptr || args.gelu || args.accumulate))) {
    return absl::InvalidArgumentError(absl::StrCat("cuBLASLt: k_splits=", args.k_splits, " must divide K=", args.k,
                                                   " and, above 1, comes without bias, gelu or accumulate"));
  }
  // A batch of K-slices starts each slice at a stride from the pointer: the alignment the heuristic
  // is told is the lesser of the pointer's and the stride's.
  auto aligned = [](const void* ptr, int64_t stride_bytes) {
    const uint16_t a = Alignment(ptr);
    if (stride_bytes <= 0) return a;
    return std::min(a, Alignment(reinterpret_cast<const void*>(static_cast<uintptr_t>(stride_bytes))));
  };
  const int64_t ab_size = args.ab_type == CUDA_R_32F ? 4 : 2, cd_size = args.cd_type == CUDA_R_32F ? 4 : 2;
  const int64_t ab_stride = args.k_splits > 1 ? args.k / args.k_splits * ab_size : 0;
  const int64_t y_stride = args.k_splits > 1 ? args.m * args.n * cd_size : 0;
  const Key key{args.m,
                args.n,
                args.k,
                static_cast<int>(args.ab_type),
                static_cast<int>(args.cd_type),
                args.bias != nullptr,
                args.gelu,
                args.accumulate,
                aligned(args.w, ab_stride),
                aligned(args.x, ab_stride),
                aligned(args.y, y_stride),
                Alignment(args.bias),
                args.k_splits};
  auto it = plans_.find(key);
  if (it == plans_.end()) {
    absl::StatusOr<std::unique_ptr<Plan>> plan = MakePlan(key, args.bias, args.gelu);
    if (!plan.ok() && absl::IsNotFound(plan.status()) && args.gelu) {
      plan = MakePlan(key, args.bias, /*gelu=*/false);  // the caller applies the gelu
    }
    if (!plan.ok() && absl::IsNotFound(plan.status())) {
      plan = std::make_unique<Plan>();
      (*plan)->supported = false;
    }
    if (!plan.ok()) return plan.status();
    it = plans_.emplace(key, *std::move(plan)).first;
  }
  Plan& plan = *it->second;
  if (!plan.supported) return Outcome::kUnsupported;
  if (plan.has_bias) {
    BLURR_RETURN_IF_ERROR(
        LtStatus(SetDesc(plan.desc, CUBLASLT_MATMUL_DESC_BIAS_POINTER, args.bias), "cuBLASLt: BIAS_POINTER"));
  }
  if (!plan.tuned) {
    Key bucket = key;
    bucket.m = TuneBucket(key.m);
    if (auto timed = bucket_algos_.find(bucket); timed != bucket_algos_.end()) {
      // Another M of the bucket was timed: its choice, if cuBLASLt takes it for this M (host work
      // only, so also during a capture).
      cublasLtMatmulHeuristicResult_t checked = {};
      if (cublasLtMatmulAlgoCheck(handle_, plan.desc, plan.w_layout, plan.x_layout, plan.y_layout, plan.y_layout,
                                  &timed->second, &checked) == CUBLAS_STATUS_SUCCESS &&
          checked.workspaceSize <= workspace_bytes_) {
        plan.algo = timed->second;
        ++bucket_plans_;
      }
      plan.tuned = true;  // else the heuristic's first, untimed: the bucket was timed once already
    } else {
      cudaStreamCaptureStatus capture = cudaStreamCaptureStatusNone;
      if (cudaStreamIsCapturing(stream, &capture) != cudaSuccess) (void)cudaGetLastError();
      if (capture == cudaStreamCaptureStatusNone) {
        BLURR_RETURN_IF_ERROR(Tune(plan, args, stream));
        bucket_algos_.emplace(bucket, plan.algo);
      }
    }
  }
  BLURR_RETURN_IF_ERROR(LtStatus(Enqueue(plan, plan.algo, args, args.y, stream),
                                 absl::StrCat("cublasLtMatmul M=", args.m, " N=", args.n, " K=", args.k)));
  return args.gelu && !plan.gelu_fused ? Outcome::kDoneApplyActivation : Outcome::kDone;
}

}  // namespace blurr::cuda_internal
