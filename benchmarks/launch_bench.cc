// blurr-launch-bench: what one kernel launch costs inside a CUDA graph on this GPU, the floor under
// each of the ~2,000 kernels of a pi0 Act (blurr-bench reports the count per Act).
//
// Each row is a graph of --kernels launches, back to back on one stream, replayed --reps times
// (CUDA events around each replay; median / kernels = microseconds per kernel):
//   empty        1 block of 32 threads that does nothing: the launch and drain alone
//   grid         one block of 128 threads per SM, each block writing one word: a full-width launch
//   grid+pdl     the same with programmatic dependent launch: each kernel triggers its dependents at
//                entry and waits for its predecessor (griddepcontrol) before its write
//   grid+2us     one block per SM spinning ~2 us (globaltimer) before its write: with real work,
//                how much of the gap stays
// Then the weight-stream rows: graphs of kernels that only read S bytes each (4 blocks of 256
// threads per SM, 16-byte streaming loads, four in flight per thread), each kernel a different copy
// of a 256 MiB pool so every read comes from HBM, at the sizes of the action expert's weight
// matrices and of its whole layer: the floor that a kernel streaming those weights meets in a graph
// at that size (launch, ramp and drain included), against which the expert's GEMMs are compared
// (RESULTS.md). With +pdl each read is a programmatic dependent launch that reads before it waits.
// A benchmark measures: nothing here passes or fails but a CUDA error.
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "benchmarks/launch_kernels.h"
#include "engine/backend/cuda/cuda_device.h"
#include "nlohmann/json.hpp"
#include "tools/cli_flags.h"

ABSL_FLAG(int, kernels, 2000, "kernel launches per graph");
ABSL_FLAG(int, reps, 30, "timed replays per row");
ABSL_FLAG(int, device, 0, "CUDA device index");
ABSL_FLAG(std::string, json_out, "", "also write the rows as JSON to this file");

namespace blurr {
namespace {

using cuda_internal::CudaStatus;

#define BLURR_CUDA_OR_RETURN(expr) \
  if (absl::Status _s = CudaStatus((expr), #expr); !_s.ok()) return _s

struct Row {
  std::string name;
  double bytes = 0;  // read rows: the bytes each kernel reads
  double us_per_kernel_median = 0;
  double us_per_kernel_p10 = 0;
  double us_per_kernel_p90 = 0;
  double graph_ms_median = 0;
};

// Captures `launch` `kernels` times into a graph, replays it, and times the replays.
template <typename Launch>
absl::StatusOr<Row> TimeGraph(const std::string& name, int kernels, int reps, cudaStream_t stream, Launch launch) {
  cudaGraph_t graph = nullptr;
  cudaGraphExec_t exec = nullptr;
  BLURR_CUDA_OR_RETURN(cudaStreamBeginCapture(stream, cudaStreamCaptureModeThreadLocal));
  cudaError_t launched = cudaSuccess;
  for (int i = 0; i < kernels && launched == cudaSuccess; ++i) launched = launch(stream);
  const cudaError_t ended = cudaStreamEndCapture(stream, &graph);
  if (launched != cudaSuccess) {
    if (graph != nullptr) (void)cudaGraphDestroy(graph);
    return CudaStatus(launched, "a launch during the capture");
  }
  BLURR_CUDA_OR_RETURN(ended);
  const cudaError_t instantiated = cudaGraphInstantiate(&exec, graph, 0);
  (void)cudaGraphDestroy(graph);
  BLURR_CUDA_OR_RETURN(instantiated);
  cudaEvent_t start = nullptr, stop = nullptr;
  BLURR_CUDA_OR_RETURN(cudaEventCreate(&start));
  BLURR_CUDA_OR_RETURN(cudaEventCreate(&stop));
  std::vector<double> ms;
  for (int r = 0; r < reps + 3; ++r) {  // the first three replays are warm-up
    BLURR_CUDA_OR_RETURN(cudaEventRecord(start, stream));
    BLURR_CUDA_OR_RETURN(cudaGraphLaunch(exec, stream));
    BLURR_CUDA_OR_RETURN(cudaEventRecord(stop, stream));
    BLURR_CUDA_OR_RETURN(cudaEventSynchronize(stop));
    float elapsed = 0;
    BLURR_CUDA_OR_RETURN(cudaEventElapsedTime(&elapsed, start, stop));
    if (r >= 3) ms.push_back(elapsed);
  }
  (void)cudaEventDestroy(start);
  (void)cudaEventDestroy(stop);
  (void)cudaGraphExecDestroy(exec);
  std::sort(ms.begin(), ms.end());
  auto at = [&](double q) { return ms[static_cast<size_t>(q * static_cast<double>(ms.size() - 1) + 0.5)]; };
  Row row;
  row.name = name;
  row.graph_ms_median = at(0.5);
  row.us_per_kernel_median = at(0.5) * 1e3 / kernels;
  row.us_per_kernel_p10 = at(0.1) * 1e3 / kernels;
  row.us_per_kernel_p90 = at(0.9) * 1e3 / kernels;
  return row;
}

absl::Status Run() {
  const int kernels = std::max(1, absl::GetFlag(FLAGS_kernels));
  const int reps = std::max(1, absl::GetFlag(FLAGS_reps));
  BLURR_CUDA_OR_RETURN(cudaSetDevice(absl::GetFlag(FLAGS_device)));
  cudaDeviceProp prop = {};
  BLURR_CUDA_OR_RETURN(cudaGetDeviceProperties(&prop, absl::GetFlag(FLAGS_device)));
  const int sms = prop.multiProcessorCount;
  cudaStream_t stream = nullptr;
  BLURR_CUDA_OR_RETURN(cudaStreamCreateWithFlags(&stream, cudaStreamNonBlocking));
  unsigned* out = nullptr;
  BLURR_CUDA_OR_RETURN(cudaMalloc(&out, sizeof(unsigned) * static_cast<size_t>(sms)));
  BLURR_CUDA_OR_RETURN(cudaMemset(out, 0, sizeof(unsigned) * static_cast<size_t>(sms)));

  std::vector<Row> rows;
  constexpr unsigned long long kSpinNs = 2000;
  const struct {
    const char* name;
    launch_bench::Kind kind;
    int blocks;
  } cases[] = {{"empty", launch_bench::Kind::kEmpty, 1},
               {"grid", launch_bench::Kind::kGrid, sms},
               {"grid+pdl", launch_bench::Kind::kGridPdl, sms},
               {"grid+2us", launch_bench::Kind::kGridSpin, sms}};
  for (const auto& c : cases) {
    absl::StatusOr<Row> row = TimeGraph(c.name, kernels, reps, stream, [&](cudaStream_t st) {
      return launch_bench::Launch(c.kind, c.blocks, out, kSpinNs, st);
    });
    if (!row.ok()) return row.status();
    rows.push_back(*std::move(row));
  }
  // The weight-stream rows.
  constexpr size_t kPoolBytes = size_t{256} << 20;
  void* pool = nullptr;
  BLURR_CUDA_OR_RETURN(cudaMalloc(&pool, kPoolBytes));
  BLURR_CUDA_OR_RETURN(cudaMemset(pool, 0x5a, kPoolBytes));
  const struct {
    const char* what;
    size_t bytes;
  } reads[] = {{"expert o", size_t{1024} * 2048 * 2},
               {"expert q|k|v", size_t{2560} * 1024 * 2},
               {"expert down", size_t{1024} * 4096 * 2},
               {"expert gate_up", size_t{8192} * 1024 * 2},
               {"expert layer", size_t{17301504} * 2}};
  std::vector<Row> read_rows;
  for (const auto& r : reads) {
    const size_t copies = std::max<size_t>(2, kPoolBytes / r.bytes);
    const int n = static_cast<int>((std::max<size_t>(60, copies) + copies - 1) / copies * copies);
    for (bool dependent : {false, true}) {
      int next = 0;
      absl::StatusOr<Row> row = TimeGraph(
          absl::StrCat("read ", r.what, dependent ? " +pdl" : ""), n, reps, stream, [&](cudaStream_t st) {
            const char* src = static_cast<const char*>(pool) + (static_cast<size_t>(next++) % copies) * r.bytes;
            return launch_bench::LaunchRead(src, r.bytes, 4 * sms, out, dependent, st);
          });
      if (!row.ok()) return row.status();
      row->bytes = static_cast<double>(r.bytes);
      read_rows.push_back(*std::move(row));
    }
  }
  BLURR_CUDA_OR_RETURN(cudaStreamSynchronize(stream));
  (void)cudaFree(pool);
  (void)cudaFree(out);
  (void)cudaStreamDestroy(stream);

  std::printf("blurr-launch-bench: %s (%d SMs); graphs of %d kernels, %d timed replays each (CUDA events)\n",
              prop.name, sms, kernels, reps);
  std::printf("%-10s %14s %10s %10s %12s\n", "row", "us/kernel", "p10", "p90", "graph ms");
  for (const Row& r : rows) {
    std::printf("%-10s %14.3f %10.3f %10.3f %12.3f\n", r.name.c_str(), r.us_per_kernel_median, r.us_per_kernel_p10,
                r.us_per_kernel_p90, r.graph_ms_median);
  }
  std::printf("(grid+2us: each kernel spins 2 us, so its us/kernel minus 2 is the gap that remains with work)\n");
  std::printf("weight-stream kernels in a graph, each reading its own copy from HBM:\n");
  std::printf("%-26s %8s %14s %10s %10s %8s\n", "row", "MB", "us/kernel", "p10", "p90", "GB/s");
  for (const Row& r : read_rows) {
    std::printf("%-26s %8.2f %14.3f %10.3f %10.3f %8.0f\n", r.name.c_str(), r.bytes / 1e6, r.us_per_kernel_median,
                r.us_per_kernel_p10, r.us_per_kernel_p90, r.bytes / (r.us_per_kernel_median * 1e-6) / 1e9);
  }
  const std::string json_out = absl::GetFlag(FLAGS_json_out);
  if (!json_out.empty()) {
    nlohmann::json j;
    j["card"] = prop.name;
    j["multiprocessors"] = sms;
    j["kernels_per_graph"] = kernels;
    j["reps"] = reps;
    for (const Row& r : rows) {
      j["rows"].push_back({{"name", r.name},
                           {"us_per_kernel", {{"median", r.us_per_kernel_median},
                                              {"p10", r.us_per_kernel_p10},
                                              {"p90", r.us_per_kernel_p90}}},
                           {"graph_ms_median", r.graph_ms_median}});
    }
    for (const Row& r : read_rows) {
      j["read_rows"].push_back({{"name", r.name},
                                {"bytes", r.bytes},
                                {"us_per_kernel", {{"median", r.us_per_kernel_median},
                                                   {"p10", r.us_per_kernel_p10},
                                                   {"p90", r.us_per_kernel_p90}}},
                                {"gb_per_s", r.bytes / (r.us_per_kernel_median * 1e-6) / 1e9}});
    }
    std::ofstream f(json_out);
    f << j.dump(2) << "\n";
    if (!f) return absl::InternalError(absl::StrCat("cannot write ", json_out));
  }
  return absl::OkStatus();
}

}  // namespace
}  // namespace blurr

int main(int argc, char** argv) {
  constexpr const char* kUsage =
      "usage: blurr-launch-bench [--kernels 2000] [--reps 30] [--device 0] [--json_out FILE]";
  if (int rc = blurr::ParseFlagsOrExitCode(argc, argv, "blurr-launch-bench", kUsage, "launch_bench"); rc >= 0) {
    return rc;
  }
  const absl::Status s = blurr::Run();
  if (!s.ok()) {
    std::fprintf(stderr, "blurr-launch-bench: %s\n", std::string(s.message()).c_str());
    return 1;
  }
  return 0;
}
