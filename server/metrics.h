// Prometheus metrics of blurr-server (design.md section 8), exposed by prometheus-cpp's Exposer.
//
// Base units; low-cardinality labels only (never an episode ID). Every child (label set) is created
// once: the request counters, eviction counters and per-device series in Create() (the devices
// come from --device, known before the model loads), the per-model Act histograms in SetModel()
// when the model is known (still at startup). Recording is lock-free and never blocks.
//
// `device` is a device name of the server ("cuda:0", "cpu:1": device_set.h), one value per engine,
// so its cardinality is the number of devices of the host.
//
//   blurr_act_duration_seconds{preset,model,device} histogram server time of an Act, receipt to reply
//   blurr_act_stage_duration_seconds{stage}        histogram  stage=queue|preprocess|vision|prefix|
//                                                             denoise|postprocess
//   blurr_requests_total{rpc,code}                 counter    rpc=StartEpisode|Act|BatchAct|StreamAct|
//                                                             EndEpisode|GetServerInfo, code=OK|...; one
//                                                             per unary call, per BatchAct item, per
//                                                             StreamAct message (a BatchAct/StreamAct
//                                                             refused as a whole counts once)
//   blurr_batch_size{device}                       histogram  Acts launched together
//   blurr_queue_depth{device}                      gauge      items waiting for the device's engine worker
//   blurr_episodes_active{device}                  gauge      episodes placed on the device
//   blurr_episode_evictions_total{reason}          counter    reason=lru|idle_ttl
//   blurr_episode_cache_bytes{device}              gauge      bytes charged to the device's episode pool
//   blurr_gpu_memory_used_bytes{device}            gauge      Engine::MemoryStats().current_bytes
//   blurr_gpu_memory_peak_bytes{device}            gauge      Engine::MemoryStats().peak_bytes
//   blurr_model_flops_total{device}                counter    FLOPs executed by Acts (GFLOPS = rate/1e9)
//   blurr_act_gflops{device}                       gauge      last model pass's FLOPs / its engine time / 1e9
//                                                             (a batched pass counts every robot's FLOPs)
//   blurr_act_graphs_total{device,use}             counter    Acts by how their pass used CUDA graphs:
//                                                             use=replayed|eager|recorded|off (eager and
//                                                             recorded passes are a new shape's slow ones)
//   blurr_build_info{version,git}                  gauge      1
#pragma once

#include <array>
#include <memory>
#include <string>
#include <vector>

#include <grpcpp/support/status.h>
#include <prometheus/counter.h>
#include <prometheus/exposer.h>
#include <prometheus/family.h>
#include <prometheus/gauge.h>
#include <prometheus/histogram.h>
#include <prometheus/registry.h>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "engine/backend/backend.h"
#include "engine/runtime/episode_store.h"
#include "server/status_mapping.h"

namespace blurr {

constexpr int kNumGraphUses = 4;  // GraphUse's values

enum class Rpc : uint8_t { kStartEpisode, kAct, kBatchAct, kStreamAct, kEndEpisode, kGetServerInfo };
constexpr int kNumRpcs = 6;
absl::string_view RpcName(Rpc rpc);

// The `preset` label values of blurr_act_duration_seconds: the inference presets, and "custom" for
// options that match none of them.
std::vector<std::string> ActPresetLabels();

struct MetricsOptions {
  std::string listen;  // "host:port" for the Exposer; "" = no HTTP endpoint (registry only)
  std::string version;
  std::string git;
  // The `device` label values, in device order (index = the `device` argument below); empty: one
  // device, "cpu:0".
  std::vector<std::string> devices;
};

class Metrics {
 public:
  static absl::StatusOr<std::unique_ptr<Metrics>> Create(const MetricsOptions& options);
  ~Metrics();

  // The bound HTTP port (useful with port 0), or 0 without an endpoint.
  int port() const;
  std::shared_ptr<prometheus::Registry> registry() const { return registry_; }

  // Creates the per-model children; call once, before any RecordAct.
  void SetModel(absl::string_view model_name);

  void RecordRequest(Rpc rpc, grpc::StatusCode code);
  // `preset` is one of ActPresetLabels(); `device` an index into MetricsOptions::devices (as for
  // every per-device series below; out of range is ignored).
  // `flops` are this Act's; `pass_flops` those of the model pass it ran in (more when batched).
  void RecordAct(int device, absl::string_view preset, double total_s, double queue_s, const ActTimings& engine,
                 double flops, double pass_flops, GraphUse graph_use = GraphUse::kOff);
  void RecordBatch(int device, int size);
  void SetQueueDepth(int device, int depth);
  // One entry per device (EpisodeStore::DeviceStats()).
  void SetEpisodes(const std::vector<EpisodeStoreStats>& per_device);
  void RecordEpisodeRemoval(EpisodeRemoval reason);
  void SetDeviceMemory(int device, const BackendMemoryStats& stats);

 private:
  // The series of one device.
  struct DeviceSeries {
    std::string name;
    // By preset label (ActPresetLabels() order), once SetModel() ran.
    std::vector<std::pair<std::string, prometheus::Histogram*>> act_duration;
    prometheus::Histogram* batch_size = nullptr;
    prometheus::Gauge* queue_depth = nullptr;
    prometheus::Gauge* episodes_active = nullptr;
    prometheus::Gauge* episode_cache_bytes = nullptr;
    prometheus::Gauge* gpu_memory_used = nullptr;
    prometheus::Gauge* gpu_memory_peak = nullptr;
    prometheus::Counter* model_flops = nullptr;
    prometheus::Gauge* act_gflops = nullptr;
    std::array<prometheus::Counter*, kNumGraphUses> act_graphs{};  // by GraphUse
  };

  Metrics() = default;
  DeviceSeries* SeriesOf(int device);

  std::shared_ptr<prometheus::Registry> registry_;
  std::unique_ptr<prometheus::Exposer> exposer_;
  std::array<std::array<prometheus::Counter*, kNumGrpcCodes>, kNumRpcs> requests_{};
  std::vector<DeviceSeries> devices_;  // index = device
  prometheus::Histogram* stage_queue_ = nullptr;
  prometheus::Histogram* stage_preprocess_ = nullptr;
  prometheus::Histogram* stage_vision_ = nullptr;
  prometheus::Histogram* stage_prefix_ = nullptr;
  prometheus::Histogram* stage_denoise_ = nullptr;
  prometheus::Histogram* stage_postprocess_ = nullptr;
  prometheus::Counter* evictions_lru_ = nullptr;
  prometheus::Counter* evictions_idle_ttl_ = nullptr;
  prometheus::Family<prometheus::Histogram>* act_duration_family_ = nullptr;
  bool model_set_ = false;
};

}  // namespace blurr
