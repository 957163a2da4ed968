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

absl::StatusOr<std::unique_ptr<LtGemm>> LtGemm::Create(void* workspace, size_t workspace_bytes,
                                                       const LtGemmOptions& options) {
  cublasLtHandle_t handle = nullptr;
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtCreate(&handle), "cublasLtCreate"));
  return std::unique_ptr<LtGemm>(new LtGemm(handle, workspace, workspace_bytes, options));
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
  const auto m = static_cast<uint64_t>(key.m), n = static_cast<uint64_t>(key.n), k = static_cast<uint64_t>(key.k);
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatrixLayoutCreate(&plan->w_layout, ab, k, n, key.k), where + ": layout w"));
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatrixLayoutCreate(&plan->x_layout, ab, k, m, key.k), where + ": layout x"));
  BLURR_RETURN_IF_ERROR(LtStatus(cublasLtMatrixLayoutCreate(&plan->y_layout, cd, n, m, key.n), where + ": layout y"));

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

  const int wanted = options_.autotune ? kCandidates : 1;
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
  if (options_.autotune && options_.search && key.m <= kSearchMaxM) {
    plan->search = true;  // its split and clustered variants are added when the plan is timed
    plan->first_searched = plan->candidates.size();
    AddSearchCandidates(*plan, key);
  } else if (options_.autotune && options_.split_k && key.m <= kSplitKMaxM) {
    std::vector<size_t> bases;
    for (size_t i = 0; i < std::min<size_t>(plan->candidates.size(), kSplitKBases); ++i) bases.push_back(i);
    split_k_candidates_ += AddSplitKVariants(*plan, key.k, bases, {2, 4, 8, 16}, kSplitKMinSlice, {});
  }
  plan->algo = plan->candidates.front().algo;
  plan->tuned = !plan->search && plan->candidates.size() < 2;  // nothing to choose between
  return plan;
}

bool LtGemm::HasCandidate(const Plan& plan, const cublasLtMatmulAlgo_t& algo) {
  for (const cublasLtMatmulHeuristicResult_t& c : plan.candidates) {
    if (std::equal(std::begin(c.algo.data), std::end(c.algo.data), std::begin(algo.data))) return true;
  }
  return false;
}

size_t LtGemm::AddSplitKVariants(Plan& plan, int64_t k, const std::vector<size_t>& bases,
                                 const std::vector<int32_t>& splits, int64_t min_slice,
                                 const std::vector<uint16_t>& clusters) {
  std::vector<cublasLtMatmulHeuristicResult_t> added;
  for (size_t i : bases) {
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
    }
    const bool splittable = can_split != 0 && scheme != CUBLASLT_REDUCTION_SCHEME_NONE;
    // Cluster shapes to try (none asked: the base's own); a split of 1 is the base itself unless a
    // cluster shape is set.
    std::vector<int> cluster_choices;
    if (clusters.empty()) {
      cluster_choices.push_back(-1);
    } else {
      for (uint16_t c : clusters) cluster_choices.push_back(c);
    }
    for (int cluster : cluster_choices) {
      for (int32_t split : splits) {
        if (split > 1 && (!splittable || k / split < min_slice)) continue;
        if (split == 1 && cluster < 0) continue;
        cublasLtMatmulAlgo_t algo = base;
        if (split > 1 &&
            (cublasLtMatmulAlgoConfigSetAttribute(&algo, CUBLASLT_ALGO_CONFIG_SPLITK_NUM, &split, sizeof(split)) !=
                 CUBLAS_STATUS_SUCCESS ||
             cublasLtMatmulAlgoConfigSetAttribute(&algo, CUBLASLT_ALGO_CONFIG_REDUCTION_SCHEME, &scheme,
                                                  sizeof(scheme)) != CUBLAS_STATUS_SUCCESS)) {
          continue;
        }
        if (cluster >= 0) {
          const auto shape = static_cast<uint16_t>(cluster);
          if (cublasLtMatmulAlgoConfigSetAttribute(&algo, CUBLASLT_ALGO_CONFIG_CLUSTER_SHAPE_ID, &shape,
                                                   sizeof(shape)) != CUBLAS_STATUS_SUCCESS) {
            continue;
          }
        }
        if (plan.search) ++search_checks_;
        cublasLtMatmulHeuristicResult_t checked = {};
        if (cublasLtMatmulAlgoCheck(handle_, plan.desc, plan.w_layout, plan.x_layout, plan.y_layout, plan.y_layout,
                                    &algo, &checked) != CUBLAS_STATUS_SUCCESS ||
            checked.workspaceSize > workspace_bytes_ || HasCandidate(plan, algo)) {
          continue;
        }
        checked.algo = algo;  // the check reports on the algo, it does not copy it
        checked.state = CUBLAS_STATUS_SUCCESS;
        added.push_back(checked);
      }
    }
  }
  plan.candidates.insert(plan.candidates.end(), added.begin(), added.end());
  return added.size();
}

namespace {

// The ids an algorithm capability lists (tiles, stages), or {0} (undefined: the kernel's own) when
// it lists none.
std::vector<uint32_t> CapIds(const cublasLtMatmulAlgo_t& algo, cublasLtMatmulAlgoCapAttributes_t attribute) {
  size_t bytes = 0;
  std::vector<uint32_t> ids;
  if (cublasLtMatmulAlgoCapGetAttribute(&algo, attribute, nullptr, 0, &bytes) == CUBLAS_STATUS_SUCCESS &&
      bytes >= sizeof(uint32_t)) {
    ids.resize(bytes / sizeof(uint32_t));
    size_t written = 0;
    if (cublasLtMatmulAlgoCapGetAttribute(&algo, attribute, ids.data(), ids.size() * sizeof(uint32_t), &written) !=
        CUBLAS_STATUS_SUCCESS) {
      ids.clear();
    } else {
      ids.resize(written / sizeof(uint32_t));
    }
  }
  if (ids.empty()) ids.push_back(0);
  return ids;
}

}  // namespace

void LtGemm::AddSearchCandidates(Plan& plan, const Key& key) {
  const auto ab = static_cast<cudaDataType_t>(key.ab_type);
  const auto cd = static_cast<cudaDataType_t>(key.cd_type);
  std::vector<int> ids(kSearchMaxIds);
  int num_ids = 0;
  if (cublasLtMatmulAlgoGetIds(handle_, CUBLAS_COMPUTE_32F, CUDA_R_32F, ab, ab, cd, cd, kSearchMaxIds, ids.data(),
                               &num_ids) != CUBLAS_STATUS_SUCCESS) {
    return;
  }
  uint32_t epilogue = CUBLASLT_EPILOGUE_DEFAULT;
  if (plan.has_bias) epilogue = plan.gelu_fused ? CUBLASLT_EPILOGUE_GELU_BIAS : CUBLASLT_EPILOGUE_BIAS;
  else if (plan.gelu_fused) epilogue = CUBLASLT_EPILOGUE_GELU;
  int checks = 0;
  for (int i = 0; i < num_ids && checks < kSearchMaxChecks; ++i) {
    cublasLtMatmulAlgo_t algo = {};
    if (cublasLtMatmulAlgoInit(handle_, CUBLAS_COMPUTE_32F, CUDA_R_32F, ab, ab, cd, cd, ids[static_cast<size_t>(i)],
                               &algo) != CUBLAS_STATUS_SUCCESS) {
      continue;
    }
    uint32_t epilogues = 0;
    size_t written = 0;
    if (cublasLtMatmulAlgoCapGetAttribute(&algo, CUBLASLT_ALGO_CAP_EPILOGUE_MASK, &epilogues, sizeof(epilogues),
                                          &written) == CUBLAS_STATUS_SUCCESS &&
        epilogues != 0 && (epilogues & epilogue) != epilogue) {
      continue;
    }
    const std::vector<uint32_t> tiles = CapIds(algo, CUBLASLT_ALGO_CAP_TILE_IDS);
    std::vector<uint32_t> stages = CapIds(algo, CUBLASLT_ALGO_CAP_STAGES_IDS);
    // Kernels that size their own pipeline (the "x AUTO" stage ids of the Hopper kernels) are tried
    // with those only: the fixed depths of the same tile add little but checks.
    if (std::any_of(stages.begin(), stages.end(), [](uint32_t s) { return s >= CUBLASLT_MATMUL_STAGES_8xAUTO; })) {
      stages.erase(std::remove_if(stages.begin(), stages.end(),
                                  [](uint32_t s) { return s < CUBLASLT_MATMUL_STAGES_8xAUTO; }),
                   stages.end());
    }
    for (uint32_t tile : tiles) {
      for (uint32_t stage : stages) {
        if (checks >= kSearchMaxChecks) break;
        cublasLtMatmulAlgo_t config = algo;
        if (cublasLtMatmulAlgoConfigSetAttribute(&config, CUBLASLT_ALGO_CONFIG_TILE_ID, &tile, sizeof(tile)) !=
                CUBLAS_STATUS_SUCCESS ||
            cublasLtMatmulAlgoConfigSetAttribute(&config, CUBLASLT_ALGO_CONFIG_STAGES_ID, &stage, sizeof(stage)) !=
                CUBLAS_STATUS_SUCCESS) {
          continue;
        }
        ++checks;
        cublasLtMatmulHeuristicResult_t checked = {};
        if (cublasLtMatmulAlgoCheck(handle_, plan.desc, plan.w_layout, plan.x_layout, plan.y_layout, plan.y_layout,
                                    &config, &checked) != CUBLAS_STATUS_SUCCESS ||
            checked.workspaceSize > workspace_bytes_ || HasCandidate(plan, config)) {
          continue;
        }
        checked.algo = config;
        checked.state = CUBLAS_STATUS_SUCCESS;
        plan.candidates.push_back(checked);
      }
    }
  }
  search_checks_ += static_cast<size_t>(checks);
}

cublasStatus_t LtGemm::Enqueue(const Plan& plan, const cublasLtMatmulAlgo_t& algo, const LtGemmArgs& args, void* y,
                               cudaStream_t stream) {
  const float alpha = 1.0f;
  const float beta = args.accumulate ? 1.0f : 0.0f;
  return cublasLtMatmul(handle_, plan.desc, &alpha, args.w, plan.w_layout, args.x, plan.x_layout, &beta, y,
                        plan.y_layout, y, plan.y_layout, &algo, workspace_, workspace_bytes_, stream);
}

absl::StatusOr<std::vector<float>> LtGemm::TimeCandidates(const Plan& plan, const LtGemmArgs& args,
                                                          const TuneBuffers& buffers,
                                                          const std::vector<size_t>& which, int reps) {
  const std::string where = absl::StrCat("cuBLASLt tuning M=", args.m, " N=", args.n, " K=", args.k);
  auto cuda = [&](cudaError_t e, const char* what) -> absl::Status {
    if (e == cudaSuccess) return absl::OkStatus();
    return absl::InternalError(absl::StrCat(where, ": ", what, ": ", cudaGetErrorName(e), ": ", cudaGetErrorString(e)));
  };
  // Candidates go in groups, each group's runs enqueued back to back between event pairs and
  // synchronized once: the events of a group are reused by the next.
  constexpr size_t kGroup = 32;
  const size_t per_group = kGroup * static_cast<size_t>(reps);
  std::vector<cudaEvent_t> events(2 * per_group, nullptr);
  struct Events {
    std::vector<cudaEvent_t>& e;
    ~Events() {
      for (cudaEvent_t event : e)
        if (event != nullptr) (void)cudaEventDestroy(event);
    }
  } event_guard{events};
  for (cudaEvent_t& e : events) BLURR_RETURN_IF_ERROR(cuda(cudaEventCreate(&e), "cudaEventCreate"));

  std::vector<float> medians(which.size(), -1.0f);
  std::vector<float> ms(static_cast<size_t>(reps));
  for (size_t g0 = 0; g0 < which.size(); g0 += kGroup) {
    const size_t g1 = std::min(which.size(), g0 + kGroup);
    std::vector<bool> ran(g1 - g0, false);
    for (size_t i = g0; i < g1; ++i) {
      const cublasLtMatmulAlgo_t& algo = plan.candidates[which[i]].algo;
      // The warm-up (and the first load of the kernel's module); a candidate that cannot run is skipped.
      if (Enqueue(plan, algo, args, buffers.out, tune_stream_) != CUBLAS_STATUS_SUCCESS) continue;
      bool ok = true;
      for (int r = 0; r < reps && ok; ++r) {
        if (buffers.flush != nullptr) {
          BLURR_RETURN_IF_ERROR(cuda(cudaMemsetAsync(buffers.flush, r, buffers.flush_bytes, tune_stream_), "L2 flush"));
        }
        const size_t e = 2 * ((i - g0) * static_cast<size_t>(reps) + static_cast<size_t>(r));
        BLURR_RETURN_IF_ERROR(cuda(cudaEventRecord(events[e], tune_stream_), "cudaEventRecord"));
        ok = Enqueue(plan, algo, args, buffers.out, tune_stream_) == CUBLAS_STATUS_SUCCESS;
        BLURR_RETURN_IF_ERROR(cuda(cudaEventRecord(events[e + 1], tune_stream_), "cudaEventRecord"));
      }
      ran[i - g0] = ok;
    }
    BLURR_RETURN_IF_ERROR(cuda(cudaStreamSynchronize(tune_stream_), "cudaStreamSynchronize"));
    for (size_t i = g0; i < g1; ++i) {
      if (!ran[i - g0]) continue;
      for (int r = 0; r < reps; ++r) {
        const size_t e = 2 * ((i - g0) * static_cast<size_t>(reps) + static_cast<size_t>(r));
        BLURR_RETURN_IF_ERROR(
            cuda(cudaEventElapsedTime(&ms[static_cast<size_t>(r)], events[e], events[e + 1]), "cudaEventElapsedTime"));
      }
      std::nth_element(ms.begin(), ms.begin() + reps / 2, ms.end());
      medians[i] = ms[static_cast<size_t>(reps / 2)];
    }
  }
  return medians;
}

namespace {

// The entries of `which` ordered by their time (ascending; those that did not run left out), at most `count`.
std::vector<size_t> Fastest(const std::vector<size_t>& which, const std::vector<float>& ms, size_t count) {
  std::vector<size_t> order;
  for (size_t i = 0; i < which.size(); ++i)
    if (ms[i] >= 0.0f) order.push_back(i);
  std::stable_sort(order.begin(), order.end(), [&](size_t a, size_t b) { return ms[a] < ms[b]; });
  if (order.size() > count) order.resize(count);
  for (size_t& i : order) i = which[i];
  return order;
}

}  // namespace

absl::StatusOr<size_t> LtGemm::Search(Plan& plan, const LtGemmArgs& args, const TuneBuffers& buffers) {
  // Round 1: everything the heuristic proposed and the enumeration found, once each.
  std::vector<size_t> all(plan.candidates.size());
  for (size_t i = 0; i < all.size(); ++i) all[i] = i;
  BLURR_ASSIGN_OR_RETURN(std::vector<float> ms, TimeCandidates(plan, args, buffers, all, 1));
  std::vector<float> single(plan.candidates.size(), -1.0f);
  for (size_t i = 0; i < all.size(); ++i) single[i] = ms[i];

  // Round 2: the fastest, split and at fixed cluster shapes (what fills the SMs at small M), once each.
  const std::vector<size_t> bases = Fastest(all, ms, kSearchSplitBases);
  const size_t before = plan.candidates.size();
  const size_t added = AddSplitKVariants(plan, args.k, bases, {1, 2, 3, 4, 6, 8, 12, 16}, kSearchMinSlice,
                                         {CUBLASLT_CLUSTER_SHAPE_AUTO, CUBLASLT_CLUSTER_SHAPE_1x1x1,
                                          CUBLASLT_CLUSTER_SHAPE_2x1x1, CUBLASLT_CLUSTER_SHAPE_1x2x1});
  if (added > 0) {
    std::vector<size_t> fresh(added);
    for (size_t i = 0; i < added; ++i) fresh[i] = before + i;
    BLURR_ASSIGN_OR_RETURN(std::vector<float> fresh_ms, TimeCandidates(plan, args, buffers, fresh, 1));
    single.resize(plan.candidates.size(), -1.0f);
    for (size_t i = 0; i < added; ++i) single[before + i] = fresh_ms[i];
  }
  search_candidates_ += plan.candidates.size();

  // Round 3: the finalists (the heuristic's first among them), timed as the default tuning does.
  std::vector<size_t> everything(plan.candidates.size());
  for (size_t i = 0; i < everything.size(); ++i) everything[i] = i;
  std::vector<size_t> finalists = Fastest(everything, single, kSearchFinalists);
  if (std::find(finalists.begin(), finalists.end(), size_t{0}) == finalists.end()) finalists.push_back(0);
  BLURR_ASSIGN_OR_RETURN(std::vector<float> final_ms, TimeCandidates(plan, args, buffers, finalists, kTimedReps));
  const std::vector<size_t> best = Fastest(finalists, final_ms, 1);
  return best.empty() ? SIZE_MAX : best.front();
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
  const size_t out_bytes = static_cast<size_t>(args.m) * static_cast<size_t>(args.n) * element;
  const size_t flush_bytes = std::max<size_t>(size_t{2} * static_cast<size_t>(l2_bytes), size_t{8} << 20);

  // Temporary device memory (uncounted, freed before returning; no flush buffer when timing warm).
  // Without room for it the plan keeps the heuristic's first choice: timing is an optimization,
  // never a failure.
  TuneBuffers buffers;
  if (cudaMalloc(&buffers.out, out_bytes) != cudaSuccess ||
      (!options_.tune_warm && cudaMalloc(&buffers.flush, flush_bytes) != cudaSuccess)) {
    (void)cudaGetLastError();
    if (buffers.out != nullptr) (void)cudaFree(buffers.out);
    return absl::OkStatus();
  }
  buffers.flush_bytes = flush_bytes;
  struct Free {
    TuneBuffers& b;
    ~Free() {
      (void)cudaFree(b.flush);
      (void)cudaFree(b.out);
    }
  } free_guard{buffers};
  BLURR_RETURN_IF_ERROR(cuda(cudaMemsetAsync(buffers.out, 0, out_bytes, tune_stream_), "cudaMemsetAsync"));

  size_t best = SIZE_MAX;
  if (plan.search) {
    ++searched_plans_;
    BLURR_ASSIGN_OR_RETURN(best, Search(plan, args, buffers));
  } else {
    std::vector<size_t> all(plan.candidates.size());
    for (size_t i = 0; i < all.size(); ++i) all[i] = i;
    BLURR_ASSIGN_OR_RETURN(std::vector<float> ms, TimeCandidates(plan, args, buffers, all, kTimedReps));
    const std::vector<size_t> fastest = Fastest(all, ms, 1);
    if (!fastest.empty()) best = fastest.front();
  }
  ++tuned_plans_;
  if (best == SIZE_MAX) return absl::OkStatus();
  if (best != 0) ++retuned_plans_;
  int32_t splits = 1;
  size_t written = 0;
  if (cublasLtMatmulAlgoConfigGetAttribute(&plan.candidates[best].algo, CUBLASLT_ALGO_CONFIG_SPLITK_NUM, &splits,
                                           sizeof(splits), &written) == CUBLAS_STATUS_SUCCESS &&
      splits > 1) {
    ++split_k_plans_;
  }
  if (plan.search && best >= plan.first_searched) ++search_found_plans_;
  plan.algo = plan.candidates[best].algo;
  return absl::OkStatus();
}

absl::StatusOr<LtGemm::Outcome> LtGemm::Run(const LtGemmArgs& args, cudaStream_t stream) {
  const Key key{args.m,
                args.n,
                args.k,
                static_cast<int>(args.ab_type),
                static_cast<int>(args.cd_type),
                args.bias != nullptr,
                args.gelu,
                args.accumulate,
                Alignment(args.w),
                Alignment(args.x),
                Alignment(args.y),
                Alignment(args.bias)};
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
    cudaStreamCaptureStatus capture = cudaStreamCaptureStatusNone;
    if (cudaStreamIsCapturing(stream, &capture) != cudaSuccess) (void)cudaGetLastError();
    if (capture == cudaStreamCaptureStatusNone) BLURR_RETURN_IF_ERROR(Tune(plan, args, stream));
  }
  BLURR_RETURN_IF_ERROR(LtStatus(Enqueue(plan, plan.algo, args, args.y, stream),
                                 absl::StrCat("cublasLtMatmul M=", args.m, " N=", args.n, " K=", args.k)));
  return args.gelu && !plan.gelu_fused ? Outcome::kDoneApplyActivation : Outcome::kDone;
}

}  // namespace blurr::cuda_internal
