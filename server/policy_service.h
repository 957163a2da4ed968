// PolicyService: the gRPC adapter of design.md section 7 over the devices of one host (one engine
// and scheduler each, device_set.h) and their episode store. Callback API: a reactor validates,
// queues engine work on a device's scheduler and finishes from the completion callback (that
// engine's worker thread); it never blocks and never runs engine work itself.
//
// Placement and routing: StartEpisode runs on the device DeviceSet::Place picks (the least loaded,
// or the device of the episode it replaces); every Act, BatchAct item, StreamAct message and
// EndEpisode of an episode runs on its device's scheduler. The items of one BatchAct run on their
// own devices, concurrently; a full queue on one device refuses only the requests for that device.
//
// Lifecycle (one direction only):
//   loading   constructed; every RPC answers UNAVAILABLE ("loading") while the engines are built
//   Attach()  the engines, schedulers and store exist (warm-up runs straight on the schedulers)
//   SetServing()  RPCs are served
//   BeginDrain()  new calls (and new StreamAct messages) answer UNAVAILABLE; calls in flight run
//                 to completion; WaitForIdle() returns once none is left (or at its timeout)
// The caller owns the grpc::Server, the health service and the objects given to Attach(), which
// must outlive every call (shut the grpc::Server down first).
//
// Errors: every status goes through ToGrpcStatus (status_mapping.h). BatchAct and StreamAct report
// per-item errors in their items; the call itself fails only for authentication or serving state.
#pragma once

#include <atomic>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/status/status.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "blurr/v1/policy_service.grpc.pb.h"
#include "engine/runtime/device_set.h"
#include "engine/runtime/engine.h"
#include "engine/runtime/episode_store.h"
#include "engine/runtime/scheduler.h"
#include "server/metrics.h"
#include "server/validation.h"

namespace blurr {

enum class ServingState : uint8_t { kLoading, kServing, kDraining };

struct PolicyServiceOptions {
  std::string version;
  std::string default_preset = "pi0";  // options a StartEpisode leaves unspecified come from it
  std::string auth_token;              // "" = no authentication; else `authorization: Bearer <token>`
  int max_batch_act_items = 256;       // requests per BatchAct
  int max_stream_pipeline = 4;         // messages of one StreamAct queued at once
  // Reported by GetServerInfo (enforced elsewhere).
  int64_t max_receive_bytes = 0;
};

class PolicyService final : public v1::PolicyService::CallbackService {
 public:
  PolicyService(PolicyServiceOptions options, Metrics* metrics);
  ~PolicyService() override;

  // Once, before SetServing(). Every member has an engine; all engines share one model source and
  // are of one device type. The episode store's removal hook should feed the metrics.
  void Attach(DeviceSet* devices);
  void SetServing();
  void BeginDrain();
  // True once no call (or StreamAct message) is in flight; false at the timeout.
  bool WaitForIdle(absl::Duration timeout);
  ServingState state() const { return state_.load(std::memory_order_acquire); }

  // Evicts idle episodes (call periodically) and frees them on the worker.
  void SweepIdleEpisodes();

  // The preset label of an episode's resolved options (one of ActPresetLabels()).
  std::string PresetLabel(const InferenceOptions& resolved) const;

  // Scheduler hooks of device `device` (SchedulerOptions::on_batch / on_queue_depth), from its
  // worker (and Submit): batch-size, queue-depth and device-memory metrics.
  void OnBatch(int device, const SchedulerBatchInfo& batch);
  void OnQueueDepth(int device, int depth);

  grpc::ServerUnaryReactor* StartEpisode(grpc::CallbackServerContext* context, const v1::StartEpisodeRequest* request,
                                         v1::StartEpisodeResponse* response) override;
  grpc::ServerUnaryReactor* Act(grpc::CallbackServerContext* context, const v1::ActRequest* request,
                                v1::ActResponse* response) override;
  grpc::ServerUnaryReactor* BatchAct(grpc::CallbackServerContext* context, const v1::BatchActRequest* request,
                                     v1::BatchActResponse* response) override;
  grpc::ServerBidiReactor<v1::ActRequest, v1::StreamActResponse>* StreamAct(
      grpc::CallbackServerContext* context) override;
  grpc::ServerUnaryReactor* EndEpisode(grpc::CallbackServerContext* context, const v1::EndEpisodeRequest* request,
                                       v1::EndEpisodeResponse* response) override;
  grpc::ServerUnaryReactor* GetServerInfo(grpc::CallbackServerContext* context,
                                          const v1::GetServerInfoRequest* request,
                                          v1::GetServerInfoResponse* response) override;

 private:
  class UnaryCall;
  class StreamCall;

  // Authentication, then serving state: OK, UNAUTHENTICATED or UNAVAILABLE.
  absl::Status CheckCall(const grpc::CallbackServerContext& context) const;
  void BeginCall();
  void EndCall();

  // The Act path shared by Act, BatchAct items and StreamAct messages: validates, finds the
  // episode, queues the Act; fills `response` and calls `done` exactly once (from the worker, or
  // inline when the request is refused). Counts the request in blurr_requests_total under `rpc`.
  void StartAct(Rpc rpc, const v1::ActRequest& request, v1::ActResponse* response, absl::Time received,
                absl::Time deadline, CancelFlag cancelled, std::function<void(const absl::Status&)> done);
  // StartAct up to the queue: the request's job, whose `done` fills `response` and calls `done`
  // (a refused job is answered by calling its `done` with the refusal); nullopt when the request
  // was refused here (answered already).
  std::optional<ActJob> PrepareAct(Rpc rpc, const v1::ActRequest& request, v1::ActResponse* response,
                                   absl::Time received, absl::Time deadline, CancelFlag cancelled,
                                   std::function<void(const absl::Status&)> done);
  // Queues prepared jobs, all of them or none (DeviceSet::SubmitActs); on a refusal answers each
  // through its `done` with it.
  void QueueActs(std::vector<ActJob> jobs);
  // Drops episodes on their devices' workers (device memory is freed there).
  void ReleaseEpisodes(std::vector<std::shared_ptr<StoredEpisode>> episodes);
  // Publishes the device's engine memory to the metrics.
  void UpdateDeviceMemory(int device) const;
  void FillServerInfo(v1::GetServerInfoResponse* response) const;
  // The first device's engine: the model's geometry, options resolution (the same on every device).
  const Engine& engine() const { return *devices_->member(0).engine; }

  const PolicyServiceOptions options_;
  Metrics* const metrics_;
  std::atomic<ServingState> state_{ServingState::kLoading};
  // Set by Attach() before state_ leaves kLoading; read only after.
  DeviceSet* devices_ = nullptr;
  EpisodeStore* store_ = nullptr;  // devices_->store()
  ObservationSpec spec_;
  InferenceOptions default_options_;
  std::vector<std::pair<std::string, InferenceOptions>> resolved_presets_;

  mutable absl::Mutex in_flight_mu_;
  int in_flight_ ABSL_GUARDED_BY(in_flight_mu_) = 0;
};

// The deadline of a call as absl::Time (InfiniteFuture when it has none).
absl::Time CallDeadline(const grpc::CallbackServerContext& context);

}  // namespace blurr
