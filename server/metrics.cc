#include "server/metrics.h"

#include <algorithm>
#include <exception>
#include <map>

#include "absl/strings/str_cat.h"
#include "engine/core/logging.h"
#include "engine/model/inference_options.h"

namespace blurr {
namespace {

// Control budgets run from 1 ms (a fast 1-step Act) to 2 s (a slow CPU baseline).
const prometheus::Histogram::BucketBoundaries& ActBuckets() {
  static const auto* b = new prometheus::Histogram::BucketBoundaries{
      0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.2, 0.5, 1.0, 2.0};
  return *b;
}
// Stages are fractions of an Act: the same range, with sub-millisecond resolution below it.
const prometheus::Histogram::BucketBoundaries& StageBuckets() {
  static const auto* b = new prometheus::Histogram::BucketBoundaries{
      0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0};
  return *b;
}

}  // namespace

absl::string_view RpcName(Rpc rpc) {
  switch (rpc) {
    case Rpc::kStartEpisode: return "StartEpisode";
    case Rpc::kAct: return "Act";
    case Rpc::kBatchAct: return "BatchAct";
    case Rpc::kStreamAct: return "StreamAct";
    case Rpc::kEndEpisode: return "EndEpisode";
    case Rpc::kGetServerInfo: return "GetServerInfo";
  }
  return "?";
}

std::vector<std::string> ActPresetLabels() {
  std::vector<std::string> labels = InferencePresetNames();
  labels.push_back("custom");
  return labels;
}

absl::StatusOr<std::unique_ptr<Metrics>> Metrics::Create(const MetricsOptions& options) {
  std::unique_ptr<Metrics> m(new Metrics());
  m->registry_ = std::make_shared<prometheus::Registry>();
  prometheus::Registry& r = *m->registry_;

  auto& requests = prometheus::BuildCounter()
                       .Name("blurr_requests_total")
                       .Help("Requests by RPC and canonical status code (BatchAct items and StreamAct messages "
                             "count one each)")
                       .Register(r);
  for (int rpc = 0; rpc < kNumRpcs; ++rpc) {
    for (int code = 0; code < kNumGrpcCodes; ++code) {
      m->requests_[rpc][code] =
          &requests.Add({{"rpc", std::string(RpcName(static_cast<Rpc>(rpc)))},
                         {"code", std::string(GrpcCodeName(static_cast<grpc::StatusCode>(code)))}});
    }
  }
  m->act_duration_family_ = &prometheus::BuildHistogram()
                                 .Name("blurr_act_duration_seconds")
                                 .Help("Server time of one Act, from receipt to reply")
                                 .Register(r);
  auto& stages = prometheus::BuildHistogram()
                     .Name("blurr_act_stage_duration_seconds")
                     .Help("Time of one stage of an Act (queue = waiting for the engine)")
                     .Register(r);
  m->stage_queue_ = &stages.Add({{"stage", "queue"}}, StageBuckets());
  m->stage_preprocess_ = &stages.Add({{"stage", "preprocess"}}, StageBuckets());
  m->stage_vision_ = &stages.Add({{"stage", "vision"}}, StageBuckets());
  m->stage_prefix_ = &stages.Add({{"stage", "prefix"}}, StageBuckets());
  m->stage_denoise_ = &stages.Add({{"stage", "denoise"}}, StageBuckets());
  m->stage_postprocess_ = &stages.Add({{"stage", "postprocess"}}, StageBuckets());
  auto& evictions = prometheus::BuildCounter()
                        .Name("blurr_episode_evictions_total")
                        .Help("Episodes evicted from the store, by reason (lru: to make room; idle_ttl: idle too long)")
                        .Register(r);
  m->evictions_lru_ = &evictions.Add({{"reason", std::string(EpisodeRemovalName(EpisodeRemoval::kLru))}});
  m->evictions_idle_ttl_ = &evictions.Add({{"reason", std::string(EpisodeRemovalName(EpisodeRemoval::kIdleTtl))}});

  // Per device.
  auto& batch_size = prometheus::BuildHistogram()
                         .Name("blurr_batch_size")
                         .Help("Acts launched together in one engine batch, by device")
                         .Register(r);
  auto& queue_depth = prometheus::BuildGauge()
                          .Name("blurr_queue_depth")
                          .Help("Requests waiting for the device's engine worker")
                          .Register(r);
  auto& episodes_active =
      prometheus::BuildGauge().Name("blurr_episodes_active").Help("Episodes placed on the device").Register(r);
  auto& episode_cache_bytes = prometheus::BuildGauge()
                                  .Name("blurr_episode_cache_bytes")
                                  .Help("Bytes charged to the device's episode pool (device caches and host state)")
                                  .Register(r);
  auto& gpu_memory_used = prometheus::BuildGauge()
                              .Name("blurr_gpu_memory_used_bytes")
                              .Help("Device memory allocated by the device's engine")
                              .Register(r);
  auto& gpu_memory_peak = prometheus::BuildGauge()
                              .Name("blurr_gpu_memory_peak_bytes")
                              .Help("High-water mark of the device engine's memory")
                              .Register(r);
  auto& model_flops = prometheus::BuildCounter()
                          .Name("blurr_model_flops_total")
                          .Help("FLOPs executed by Acts on the device (GFLOPS = rate / 1e9)")
                          .Register(r);
  auto& act_gflops = prometheus::BuildGauge()
                         .Name("blurr_act_gflops")
                         .Help("The device's last Act's FLOPs over its engine time, in GFLOP/s")
                         .Register(r);
  auto& act_graphs = prometheus::BuildCounter()
                         .Name("blurr_act_graphs_total")
                         .Help("Acts by how their model pass used CUDA graphs (eager, recorded: a new shape's slow "
                               "first passes)")
                         .Register(r);
  const std::vector<std::string> names = options.devices.empty() ? std::vector<std::string>{"cpu:0"} : options.devices;
  for (const std::string& name : names) {
    const std::map<std::string, std::string> label = {{"device", name}};
    DeviceSeries d;
    d.name = name;
    d.batch_size = &batch_size.Add(label, prometheus::Histogram::BucketBoundaries{1, 2, 4, 8, 16, 32, 64});
    d.queue_depth = &queue_depth.Add(label);
    d.episodes_active = &episodes_active.Add(label);
    d.episode_cache_bytes = &episode_cache_bytes.Add(label);
    d.gpu_memory_used = &gpu_memory_used.Add(label);
    d.gpu_memory_peak = &gpu_memory_peak.Add(label);
    d.model_flops = &model_flops.Add(label);
    d.act_gflops = &act_gflops.Add(label);
    for (int use = 0; use < kNumGraphUses; ++use) {
      d.act_graphs[use] =
          &act_graphs.Add({{"device", name}, {"use", std::string(GraphUseName(static_cast<GraphUse>(use)))}});
    }
    m->devices_.push_back(std::move(d));
  }
  prometheus::BuildGauge()
      .Name("blurr_build_info")
      .Help("Build of this server (value 1)")
      .Register(r)
      .Add({{"version", options.version}, {"git", options.git}})
      .Set(1);

  if (!options.listen.empty()) {
    try {
      m->exposer_ = std::make_unique<prometheus::Exposer>(options.listen);
    } catch (const std::exception& e) {
      return absl::UnavailableError(
          absl::StrCat("cannot serve metrics on ", options.listen, ": ", e.what(), " (check --metrics_listen)"));
    }
    m->exposer_->RegisterCollectable(m->registry_);
  }
  return m;
}

Metrics::~Metrics() = default;

int Metrics::port() const {
  if (!exposer_) return 0;
  const std::vector<int> ports = exposer_->GetListeningPorts();
  return ports.empty() ? 0 : ports.front();
}

void Metrics::SetModel(absl::string_view model_name) {
  if (model_set_) return;
  model_set_ = true;
  for (DeviceSeries& d : devices_) {
    for (const std::string& preset : ActPresetLabels()) {
      d.act_duration.emplace_back(preset, &act_duration_family_->Add({{"preset", preset},
                                                                       {"model", std::string(model_name)},
                                                                       {"device", d.name}},
                                                                      ActBuckets()));
    }
  }
}

Metrics::DeviceSeries* Metrics::SeriesOf(int device) {
  return device >= 0 && device < static_cast<int>(devices_.size()) ? &devices_[device] : nullptr;
}

void Metrics::RecordRequest(Rpc rpc, grpc::StatusCode code) {
  const int c = static_cast<int>(code);
  requests_[static_cast<int>(rpc)][c >= 0 && c < kNumGrpcCodes ? c : static_cast<int>(grpc::StatusCode::UNKNOWN)]
      ->Increment();
}

static_assert(kNumGraphUses == static_cast<int>(GraphUse::kRecorded) + 1, "one act_graphs child per GraphUse");

void Metrics::RecordAct(int device, absl::string_view preset, double total_s, double queue_s,
                        const ActTimings& engine, double flops, double pass_flops, GraphUse graph_use) {
  stage_queue_->Observe(queue_s);
  stage_preprocess_->Observe(engine.preprocess);
  stage_vision_->Observe(engine.vision);
  stage_prefix_->Observe(engine.prefix);
  stage_denoise_->Observe(engine.denoise);
  stage_postprocess_->Observe(engine.postprocess);
  DeviceSeries* d = SeriesOf(device);
  if (d == nullptr) return;
  for (auto& [label, histogram] : d->act_duration) {
    if (label == preset) histogram->Observe(total_s);
  }
  d->model_flops->Increment(flops);
  const int use = static_cast<int>(graph_use);
  if (use >= 0 && use < kNumGraphUses) d->act_graphs[use]->Increment();
  if (engine.total > 0) d->act_gflops->Set(std::max(flops, pass_flops) / engine.total / 1e9);
}

void Metrics::RecordBatch(int device, int size) {
  if (DeviceSeries* d = SeriesOf(device)) d->batch_size->Observe(size);
}

void Metrics::SetQueueDepth(int device, int depth) {
  if (DeviceSeries* d = SeriesOf(device)) d->queue_depth->Set(depth);
}

void Metrics::SetEpisodes(const std::vector<EpisodeStoreStats>& per_device) {
  for (size_t i = 0; i < per_device.size(); ++i) {
    if (DeviceSeries* d = SeriesOf(static_cast<int>(i))) {
      d->episodes_active->Set(per_device[i].episodes);
      d->episode_cache_bytes->Set(static_cast<double>(per_device[i].cache_bytes));
    }
  }
}

void Metrics::RecordEpisodeRemoval(EpisodeRemoval reason) {
  switch (reason) {
    case EpisodeRemoval::kLru: evictions_lru_->Increment(); break;
    case EpisodeRemoval::kIdleTtl: evictions_idle_ttl_->Increment(); break;
    case EpisodeRemoval::kEnded:
    case EpisodeRemoval::kReplaced: break;  // not evictions
  }
}

void Metrics::SetDeviceMemory(int device, const BackendMemoryStats& stats) {
  if (DeviceSeries* d = SeriesOf(device)) {
    d->gpu_memory_used->Set(static_cast<double>(stats.current_bytes));
    d->gpu_memory_peak->Set(static_cast<double>(stats.peak_bytes));
  }
}

}  // namespace blurr
