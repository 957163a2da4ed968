#include "server/policy_service.h"

#include <chrono>
#include <deque>
#include <optional>
#include <random>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/core/logging.h"
#include "server/options_mapping.h"
#include "server/status_mapping.h"

namespace blurr {
namespace {

constexpr char kResizeMethod[] = "resize_with_pad_bilinear_centered";

uint64_t RandomSeed() {
  thread_local std::mt19937_64 rng{std::random_device{}()};
  return rng();
}

bool ConstantTimeEquals(absl::string_view a, absl::string_view b) {
  unsigned char diff = a.size() == b.size() ? 0 : 1;
  const size_t n = std::min(a.size(), b.size());
  for (size_t i = 0; i < n; ++i) diff |= static_cast<unsigned char>(a[i] ^ b[i]);
  return diff == 0;
}

absl::Status NotServing(ServingState state) {
  if (state == ServingState::kLoading) {
    return absl::UnavailableError(
        "the server is loading and warming up the model; retry when grpc.health.v1.Health reports SERVING");
  }
  return absl::UnavailableError("the server is shutting down (draining); retry on another replica");
}

}  // namespace

absl::Time CallDeadline(const grpc::CallbackServerContext& context) {
  const std::chrono::system_clock::time_point deadline = context.deadline();
  if (deadline == std::chrono::system_clock::time_point::max()) return absl::InfiniteFuture();
  return absl::FromChrono(deadline);
}

// ---- unary calls -----------------------------------------------------------------------------------

// A unary call's reactor: counts the call in flight until OnDone and carries its cancellation.
class PolicyService::UnaryCall final : public grpc::ServerUnaryReactor {
 public:
  enum class Count : uint8_t { kYes, kNo };  // kNo: the Act path counted it already

  UnaryCall(PolicyService* service, Rpc rpc) : service_(service), rpc_(rpc) { service_->BeginCall(); }

  absl::Time received() const { return received_; }
  const CancelFlag& cancelled() const { return cancelled_; }

  // Finishes the call. The reactor may be gone when this returns.
  void Reply(const absl::Status& status, Count count = Count::kYes) {
    if (count == Count::kYes) service_->metrics_->RecordRequest(rpc_, ToGrpcCode(status.code()));
    Finish(ToGrpcStatus(status));
  }

  void OnCancel() override { cancelled_->store(true, std::memory_order_relaxed); }
  void OnDone() override {
    service_->EndCall();
    delete this;
  }

 private:
  PolicyService* const service_;
  const Rpc rpc_;
  const absl::Time received_ = absl::Now();
  const CancelFlag cancelled_ = MakeCancelFlag();
};

// ---- StreamAct -----------------------------------------------------------------------------------

// One StreamAct: reads up to max_stream_pipeline messages ahead, runs each as an Act, and writes
// one response per message in order. Each message's Act is queued before the next read starts, so
// the stream's Acts reach the scheduler, and an episode's run, in the order received. Every gRPC
// operation is decided under `mu_` and issued after it is released (Finish last), so a reaction
// running inline never meets the lock. The reactor is deleted only when gRPC is done with it
// (OnDone) and no Act of it is still queued or running.
class PolicyService::StreamCall final : public grpc::ServerBidiReactor<v1::ActRequest, v1::StreamActResponse> {
 public:
  StreamCall(PolicyService* service, grpc::CallbackServerContext* context)
      : service_(service), deadline_(CallDeadline(*context)) {
    const absl::Status admission = service_->CheckCall(*context);
    if (!admission.ok()) {
      service_->metrics_->RecordRequest(Rpc::kStreamAct, ToGrpcCode(admission.code()));
      {
        absl::MutexLock lock(&mu_);
        finished_ = true;
      }
      Finish(ToGrpcStatus(admission));
      return;
    }
    Ops ops;
    {
      absl::MutexLock lock(&mu_);
      ops = PlanLocked();
    }
    Issue(ops);
  }

  void OnReadDone(bool ok) override {
    Slot* slot = nullptr;
    Ops ops;
    {
      absl::MutexLock lock(&mu_);
      if (!ok) {
        read_outstanding_ = false;
        reads_done_ = true;
        ops = PlanLocked();
      } else {
        slots_.push_back(std::make_unique<Slot>());
        slot = slots_.back().get();
        slot->request = std::move(reading_);
        ++pending_;
        // Counted in flight from here until its response is written (or the stream is gone).
        service_->BeginCall();
        // read_outstanding_ stays set until the Act is queued: no reaction may start the next
        // read before then (its OnReadDone, on another thread, would queue its Act first, and the
        // scheduler runs an episode's Acts in submission order), nor finish the call.
      }
    }
    if (slot == nullptr) return Issue(ops);
    // `slot` lives as long as the reactor, which waits for this Act (pending_) before deletion.
    service_->StartAct(Rpc::kStreamAct, *slot->request, slot->response.mutable_response(), absl::Now(), deadline_,
                       cancelled_, [this, slot](const absl::Status& status) { OnActDone(slot, status); });
    {
      absl::MutexLock lock(&mu_);
      read_outstanding_ = false;
      ops = PlanLocked();
    }
    Issue(ops);
  }

  void OnWriteDone(bool ok) override {
    Ops ops;
    {
      absl::MutexLock lock(&mu_);
      write_outstanding_ = false;
      if (ok) {
        slots_.pop_front();
        service_->EndCall();
      } else {
        broken_ = true;
      }
      ops = PlanLocked();
    }
    Issue(ops);
  }

  void OnCancel() override {
    cancelled_->store(true, std::memory_order_relaxed);
    Ops ops;
    {
      absl::MutexLock lock(&mu_);
      ops = PlanLocked();
    }
    Issue(ops);
  }

  void OnDone() override {
    bool last = false;
    {
      absl::MutexLock lock(&mu_);
      done_ = true;
      last = pending_ == 0;
      // Messages whose responses were never written are no longer in flight. The slots stay (Acts
      // still running hold pointers into them) until the reactor is deleted.
      for (size_t i = 0; i < slots_.size(); ++i) service_->EndCall();
    }
    if (last) delete this;
  }

 private:
  struct Slot {
    std::unique_ptr<v1::ActRequest> request;
    v1::StreamActResponse response;
    bool ready = false;
  };
  struct Ops {
    v1::ActRequest* read = nullptr;
    const v1::StreamActResponse* write = nullptr;
    std::optional<grpc::Status> finish;
  };

  void OnActDone(Slot* slot, const absl::Status& status) {
    Ops ops;
    bool last = false;
    {
      absl::MutexLock lock(&mu_);
      --pending_;
      if (done_) {
        last = pending_ == 0;
      } else {
        if (!status.ok()) {
          const grpc::Status g = ToGrpcStatus(status);
          slot->response.set_code(g.error_code());
          slot->response.set_message(g.error_message());
          slot->response.clear_response();
        }
        slot->ready = true;
        ops = PlanLocked();
      }
    }
    if (last) {
      delete this;
      return;
    }
    Issue(ops);
  }

  Ops PlanLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_) {
    Ops ops;
    if (finished_) return ops;
    const bool cancelled = cancelled_->load(std::memory_order_relaxed);
    if (!write_outstanding_ && !broken_ && !slots_.empty() && slots_.front()->ready) {
      write_outstanding_ = true;
      ops.write = &slots_.front()->response;
    }
    // No new messages once draining: the drain waits only for what was already read.
    if (!reads_done_ && !read_outstanding_ && !broken_ && !cancelled &&
        static_cast<int>(slots_.size()) < service_->options_.max_stream_pipeline &&
        service_->state() == ServingState::kServing) {
      read_outstanding_ = true;
      reading_ = std::make_unique<v1::ActRequest>();
      ops.read = reading_.get();
    }
    if (!read_outstanding_ && !write_outstanding_) {
      if (broken_ || cancelled) {
        finished_ = true;
        ops.finish = grpc::Status(grpc::StatusCode::CANCELLED, "the stream was cancelled");
      } else if (reads_done_ && slots_.empty()) {
        finished_ = true;
        ops.finish = grpc::Status::OK;
      }
    }
    return ops;
  }

  // Issues the planned operations; Finish last (the reactor may be deleted right after it).
  void Issue(const Ops& ops) {
    if (ops.read != nullptr) StartRead(ops.read);
    if (ops.write != nullptr) StartWrite(ops.write);
    if (ops.finish.has_value()) Finish(*ops.finish);
  }

  PolicyService* const service_;
  const absl::Time deadline_;
  const CancelFlag cancelled_ = MakeCancelFlag();
  absl::Mutex mu_;
  std::deque<std::unique_ptr<Slot>> slots_ ABSL_GUARDED_BY(mu_);  // request order; front = next to write
  std::unique_ptr<v1::ActRequest> reading_ ABSL_GUARDED_BY(mu_);
  // A read is started, or done and its message's Act not yet queued (so Acts queue in read order).
  bool read_outstanding_ ABSL_GUARDED_BY(mu_) = false;
  bool write_outstanding_ ABSL_GUARDED_BY(mu_) = false;
  bool reads_done_ ABSL_GUARDED_BY(mu_) = false;  // the client half-closed (or the read failed)
  bool broken_ ABSL_GUARDED_BY(mu_) = false;      // a write failed: the client is gone
  bool finished_ ABSL_GUARDED_BY(mu_) = false;
  bool done_ ABSL_GUARDED_BY(mu_) = false;  // OnDone ran
  int pending_ ABSL_GUARDED_BY(mu_) = 0;    // Acts started and not yet completed
};

// ---- the service -----------------------------------------------------------------------------------

PolicyService::PolicyService(PolicyServiceOptions options, Metrics* metrics)
    : options_(std::move(options)), metrics_(metrics) {}

PolicyService::~PolicyService() = default;

void PolicyService::Attach(DeviceSet* devices) {
  devices_ = devices;
  store_ = &devices->store();
  const Pi0Config& c = engine().config();
  spec_.cameras = c.camera_names;
  spec_.state_dim = engine().robot_state_dim();
  spec_.noise_values = c.action_horizon * c.action_dim;
  for (const std::string& name : InferencePresetNames()) {
    absl::StatusOr<InferenceOptions> resolved = engine().ResolveOptions(InferenceOptionsFromPreset(name).value());
    if (resolved.ok()) resolved_presets_.emplace_back(name, *resolved);
  }
  default_options_ = InferenceOptionsFromPreset(options_.default_preset).value();
  metrics_->SetModel(c.name);
  metrics_->SetEpisodes(store_->DeviceStats());
  for (int d = 0; d < devices_->size(); ++d) UpdateDeviceMemory(d);
}

void PolicyService::OnBatch(int device, const SchedulerBatchInfo& batch) {
  metrics_->RecordBatch(device, batch.size);
  UpdateDeviceMemory(device);
}

void PolicyService::OnQueueDepth(int device, int depth) { metrics_->SetQueueDepth(device, depth); }

void PolicyService::UpdateDeviceMemory(int device) const {
  metrics_->SetDeviceMemory(device, devices_->member(device).engine->MemoryStats());
}

void PolicyService::SetServing() { state_.store(ServingState::kServing, std::memory_order_release); }

void PolicyService::BeginDrain() { state_.store(ServingState::kDraining, std::memory_order_release); }

bool PolicyService::WaitForIdle(absl::Duration timeout) {
  absl::MutexLock lock(&in_flight_mu_);
  auto idle = [this]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(in_flight_mu_) { return in_flight_ == 0; };
  return in_flight_mu_.AwaitWithTimeout(absl::Condition(&idle), timeout);
}

void PolicyService::BeginCall() {
  absl::MutexLock lock(&in_flight_mu_);
  ++in_flight_;
}

void PolicyService::EndCall() {
  absl::MutexLock lock(&in_flight_mu_);
  --in_flight_;
}

absl::Status PolicyService::CheckCall(const grpc::CallbackServerContext& context) const {
  if (!options_.auth_token.empty()) {
    const std::string expected = absl::StrCat("Bearer ", options_.auth_token);
    bool authorized = false;
    auto range = context.client_metadata().equal_range("authorization");
    for (auto it = range.first; it != range.second; ++it) {
      if (ConstantTimeEquals(absl::string_view(it->second.data(), it->second.size()), expected)) authorized = true;
    }
    if (!authorized) {
      return absl::UnauthenticatedError(
          "missing or wrong bearer token: send the metadata 'authorization: Bearer <token>' with the token this "
          "server was started with");
    }
  }
  if (const ServingState s = state(); s != ServingState::kServing) return NotServing(s);
  return absl::OkStatus();
}

std::string PolicyService::PresetLabel(const InferenceOptions& resolved) const {
  for (const auto& [name, options] : resolved_presets_) {
    if (options == resolved) return name;
  }
  return "custom";
}

void PolicyService::ReleaseEpisodes(std::vector<std::shared_ptr<StoredEpisode>> episodes) {
  if (episodes.empty()) return;
  devices_->Release(std::move(episodes), [this](int device) { UpdateDeviceMemory(device); });
}

void PolicyService::SweepIdleEpisodes() {
  if (state() == ServingState::kLoading) return;
  std::vector<std::shared_ptr<StoredEpisode>> evicted = store_->EvictIdle();
  if (evicted.empty()) return;
  BLURR_LOG(INFO) << "evicted " << evicted.size() << " idle episode(s)";
  metrics_->SetEpisodes(store_->DeviceStats());
  ReleaseEpisodes(std::move(evicted));
}

void PolicyService::StartAct(Rpc rpc, const v1::ActRequest& request, v1::ActResponse* response, absl::Time received,
                             absl::Time deadline, CancelFlag cancelled, std::function<void(const absl::Status&)> done) {
  std::optional<ActJob> job =
      PrepareAct(rpc, request, response, received, deadline, std::move(cancelled), std::move(done));
  if (!job) return;
  std::vector<ActJob> one;
  one.push_back(*std::move(job));
  QueueActs(std::move(one));
}

void PolicyService::QueueActs(std::vector<ActJob> jobs) {
  // A refusal hands every job (and its `done`) back, to be answered here.
  if (jobs.empty()) return;
  if (const absl::Status s = devices_->SubmitActs(jobs); !s.ok()) {
    for (ActJob& job : jobs) job.done(ActJobResult{s, 0, 0});
  }
}

std::optional<ActJob> PolicyService::PrepareAct(Rpc rpc, const v1::ActRequest& request, v1::ActResponse* response,
                                                absl::Time received, absl::Time deadline, CancelFlag cancelled,
                                                std::function<void(const absl::Status&)> done) {
  auto finish = std::make_shared<std::function<void(const absl::Status&)>>(std::move(done));
  auto refuse = [&](const absl::Status& status) -> std::optional<ActJob> {
    metrics_->RecordRequest(rpc, ToGrpcCode(status.code()));
    (*finish)(status);
    return std::nullopt;
  };
  if (const ServingState s = state(); s != ServingState::kServing) return refuse(NotServing(s));
  if (absl::Status s = EpisodeStore::ValidateId(request.episode_id()); !s.ok()) return refuse(s);
  if (absl::Status s = ValidateObservation(request.observation(), spec_); !s.ok()) return refuse(s);
  absl::StatusOr<std::shared_ptr<StoredEpisode>> episode = store_->Find(request.episode_id());
  if (!episode.ok()) return refuse(episode.status());

  StoredEpisode* stored = episode->get();
  const int device = stored->device;
  ActJob job;
  job.episode = EpisodeLease(*std::move(episode));
  job.observation = ToEngineObservation(request.observation());
  job.batch_key = stored->signature;
  job.deadline = deadline;
  job.cancelled = std::move(cancelled);
  job.done = [this, rpc, &request, response, received, stored, device, finish,
              preset = PresetLabel(stored->options)](ActJobResult result) {
    if (result.output.ok()) {
      store_->Touch(*stored);
      const ActOutput& out = *result.output;
      response->set_episode_id(request.episode_id());
      response->set_horizon(out.horizon);
      response->set_action_dim(out.action_dim);
      response->mutable_actions()->Assign(out.actions.begin(), out.actions.end());
      response->set_first_step_index(out.step_index);
      response->set_capture_timestamp_ns(request.capture_timestamp_ns());
      const double total_s = absl::ToDoubleSeconds(absl::Now() - received);
      v1::ActTiming* t = response->mutable_timing();
      t->set_queue_s(result.queue_s);
      t->set_preprocess_s(out.timings.preprocess);
      t->set_vision_s(out.timings.vision);
      t->set_prefix_s(out.timings.prefix);
      t->set_denoise_s(out.timings.denoise);
      t->set_postprocess_s(out.timings.postprocess);
      t->set_total_s(total_s);
      t->set_engine_s(out.timings.total);
      t->set_gflop(out.flops.total() / 1e9);
      t->set_batch_size(result.batch_size);
      metrics_->RecordAct(device, preset, total_s, result.queue_s, out.timings, out.flops.total(), out.pass_flops,
                          out.graph_use);
    }
    metrics_->RecordRequest(rpc, ToGrpcCode(result.output.status().code()));
    (*finish)(result.output.status());
  };
  return job;
}

grpc::ServerUnaryReactor* PolicyService::StartEpisode(grpc::CallbackServerContext* context,
                                                      const v1::StartEpisodeRequest* request,
                                                      v1::StartEpisodeResponse* response) {
  auto* call = new UnaryCall(this, Rpc::kStartEpisode);
  absl::Status s = CheckCall(*context);
  if (s.ok()) s = ValidateInstruction(request->instruction());
  if (s.ok() && !request->episode_id().empty()) s = EpisodeStore::ValidateId(request->episode_id());
  absl::StatusOr<InferenceOptions> options = absl::UnknownError("unset");
  if (s.ok()) {
    options = InferenceOptionsFromProto(request->options(), options_.default_preset);
    s = options.status();
  }
  if (!s.ok()) {
    call->Reply(s);
    return call;
  }
  const std::string id = request->episode_id().empty() ? store_->GenerateId() : request->episode_id();
  const uint64_t seed = request->has_noise_seed() ? request->noise_seed() : RandomSeed();
  const std::string preset = request->options().preset().empty() ? options_.default_preset : request->options().preset();
  // The StartEpisode on the device it is placed on, run by that device's worker.
  auto start = [this, call, request, response, id, seed, preset, requested = *options](int device,
                                                                                   absl::Status admission) {
    if (!admission.ok()) return call->Reply(admission);
    Engine& engine = *devices_->member(device).engine;
    absl::StatusOr<std::unique_ptr<Episode>> episode = engine.StartEpisode(request->instruction(), requested, seed);
    if (!episode.ok()) return call->Reply(episode.status());
    const Pi0Config& c = engine.config();
    const Episode& e = **episode;
    const size_t bytes =
        EpisodeFootprintBytes(e, static_cast<size_t>(c.action_horizon) * engine.robot_action_dim());
    response->set_episode_id(id);
    response->set_image_width(c.vision.image_size);
    response->set_image_height(c.vision.image_size);
    response->set_resize_method(kResizeMethod);
    for (const std::string& cam : c.camera_names) response->add_cameras(cam);
    response->set_state_dim(engine.robot_state_dim());
    response->set_action_dim(engine.robot_action_dim());
    response->set_horizon(c.action_horizon);
    response->set_model_action_dim(c.action_dim);
    *response->mutable_resolved_options() = InferenceOptionsToProto(e.model.options, preset);
    response->mutable_model()->set_name(c.name);
    response->mutable_model()->set_identity(engine.model_identity());
    response->mutable_model()->set_family("pi0");
    response->set_noise_seed(seed);
    response->set_instruction_tokens(e.prompt.num_valid);
    response->set_instruction_truncated(e.prompt.truncated);
    response->set_device(devices_->member(device).name);
    absl::StatusOr<EpisodeStore::InsertResult> inserted = store_->Insert(id, *std::move(episode), bytes, device);
    metrics_->SetEpisodes(store_->DeviceStats());
    if (!inserted.ok()) {
      UpdateDeviceMemory(device);
      return call->Reply(inserted.status());
    }
    response->set_replaced(inserted->replaced);
    // The replaced and evicted episodes of this device are freed here, on its worker; those of
    // other devices (evicted to keep the server's episode count) on theirs.
    std::vector<std::shared_ptr<StoredEpisode>> elsewhere;
    for (std::shared_ptr<StoredEpisode>& removed : inserted->removed) {
      if (removed->device != device) elsewhere.push_back(std::move(removed));
    }
    inserted->removed.clear();
    ReleaseEpisodes(std::move(elsewhere));
    UpdateDeviceMemory(device);
    call->Reply(absl::OkStatus());
  };
  // Placed and queued in one step, so concurrent StartEpisodes see each other's tasks as load.
  auto make_task = [&](int device) {
    EngineTask task;
    task.deadline = CallDeadline(*context);
    task.cancelled = call->cancelled();
    task.run = [start, device](absl::Status admission) { start(device, std::move(admission)); };
    return task;
  };
  if (absl::StatusOr<int> placed = devices_->PlaceAndSubmit(id, make_task); !placed.ok()) call->Reply(placed.status());
  return call;
}

grpc::ServerUnaryReactor* PolicyService::Act(grpc::CallbackServerContext* context, const v1::ActRequest* request,
                                             v1::ActResponse* response) {
  auto* call = new UnaryCall(this, Rpc::kAct);
  if (absl::Status s = CheckCall(*context); !s.ok()) {
    call->Reply(s);
    return call;
  }
  StartAct(Rpc::kAct, *request, response, call->received(), CallDeadline(*context), call->cancelled(),
           [call](const absl::Status& status) { call->Reply(status, UnaryCall::Count::kNo); });
  return call;
}

grpc::ServerUnaryReactor* PolicyService::BatchAct(grpc::CallbackServerContext* context,
                                                  const v1::BatchActRequest* request,
                                                  v1::BatchActResponse* response) {
  auto* call = new UnaryCall(this, Rpc::kBatchAct);
  absl::Status s = CheckCall(*context);
  if (s.ok() && request->requests_size() > options_.max_batch_act_items) {
    s = absl::InvalidArgumentError(absl::StrCat("BatchAct has ", request->requests_size(),
                                                " requests; send at most ", options_.max_batch_act_items,
                                                " per call (split the batch)"));
  }
  if (!s.ok()) {
    call->Reply(s);
    return call;
  }
  const int n = request->requests_size();
  response->mutable_items()->Reserve(n);
  for (int i = 0; i < n; ++i) response->add_items();
  // One count per item plus one for this loop, so the call cannot finish before every item started.
  auto remaining = std::make_shared<std::atomic<int>>(n + 1);
  const absl::Time received = call->received();
  const absl::Time deadline = CallDeadline(*context);
  // Every item is checked first (a bad one is answered alone); the valid ones are then queued
  // together, side by side on each device (they batch together), and the queue limits admit or
  // refuse the lock-step step whole, on every device at once, instead of cutting it at max_queue.
  std::vector<ActJob> jobs;
  jobs.reserve(n);
  for (int i = 0; i < n; ++i) {
    v1::BatchActItem* item = response->mutable_items(i);
    auto item_done = [call, item, remaining](const absl::Status& status) {
      if (!status.ok()) {
        const grpc::Status g = ToGrpcStatus(status);
        item->set_code(g.error_code());
        item->set_message(g.error_message());
        item->clear_response();
      }
      if (remaining->fetch_sub(1) == 1) call->Reply(absl::OkStatus());
    };
    std::optional<ActJob> job = PrepareAct(Rpc::kBatchAct, request->requests(i), item->mutable_response(), received,
                                           deadline, call->cancelled(), std::move(item_done));
    if (job) jobs.push_back(*std::move(job));
  }
  QueueActs(std::move(jobs));
  if (remaining->fetch_sub(1) == 1) call->Reply(absl::OkStatus());
  return call;
}

grpc::ServerBidiReactor<v1::ActRequest, v1::StreamActResponse>* PolicyService::StreamAct(
    grpc::CallbackServerContext* context) {
  return new StreamCall(this, context);
}

grpc::ServerUnaryReactor* PolicyService::EndEpisode(grpc::CallbackServerContext* context,
                                                    const v1::EndEpisodeRequest* request,
                                                    v1::EndEpisodeResponse* response) {
  auto* call = new UnaryCall(this, Rpc::kEndEpisode);
  absl::Status s = CheckCall(*context);
  if (s.ok()) s = EpisodeStore::ValidateId(request->episode_id());
  // Acts already queued for the episode run first; its count and its memory are read and freed on
  // its device's worker, after them.
  if (s.ok()) {
    s = devices_->End(request->episode_id(), [this, call, response](std::shared_ptr<StoredEpisode> ep) {
      const int device = ep->device;
      {
        absl::MutexLock lock(&ep->mu);
        response->set_acts(ep->episode->acts);
      }
      ep.reset();
      UpdateDeviceMemory(device);
      call->Reply(absl::OkStatus());
    });
  }
  if (!s.ok()) {
    call->Reply(s);
    return call;
  }
  metrics_->SetEpisodes(store_->DeviceStats());
  return call;
}

grpc::ServerUnaryReactor* PolicyService::GetServerInfo(grpc::CallbackServerContext* context,
                                                       const v1::GetServerInfoRequest* /*request*/,
                                                       v1::GetServerInfoResponse* response) {
  auto* call = new UnaryCall(this, Rpc::kGetServerInfo);
  absl::Status s = CheckCall(*context);
  if (s.ok()) FillServerInfo(response);
  call->Reply(s);
  return call;
}

void PolicyService::FillServerInfo(v1::GetServerInfoResponse* response) const {
  const Pi0Config& c = engine().config();
  response->set_version(options_.version);
  response->mutable_model()->set_name(c.name);
  response->mutable_model()->set_identity(engine().model_identity());
  response->mutable_model()->set_family("pi0");
  absl::StatusOr<InferenceOptions> resolved = engine().ResolveOptions(default_options_);
  *response->mutable_default_options() =
      InferenceOptionsToProto(resolved.ok() ? *resolved : default_options_, options_.default_preset);
  for (const std::string& cam : c.camera_names) response->add_cameras(cam);
  response->set_image_width(c.vision.image_size);
  response->set_image_height(c.vision.image_size);
  response->set_state_dim(engine().robot_state_dim());
  response->set_action_dim(engine().robot_action_dim());
  response->set_horizon(c.action_horizon);
  response->set_model_action_dim(c.action_dim);
  const EpisodeStoreOptions& so = store_->options();
  response->set_max_episodes(so.max_episodes);
  response->set_episode_cache_limit_bytes(static_cast<int64_t>(so.cache_limit_bytes) * devices_->size());
  response->set_episode_ttl_s(so.idle_ttl == absl::InfiniteDuration() ? 0.0 : absl::ToDoubleSeconds(so.idle_ttl));
  response->set_max_queue(devices_->member(0).scheduler->options().max_queue);
  response->set_max_batch(devices_->member(0).scheduler->options().max_batch);
  response->set_max_batch_act_items(options_.max_batch_act_items);
  response->set_max_receive_bytes(options_.max_receive_bytes);
  const EpisodeStoreStats stats = store_->stats();
  response->set_episodes_active(stats.episodes);
  response->set_episode_cache_bytes(static_cast<int64_t>(stats.cache_bytes));
  response->set_serving_status(state() == ServingState::kServing ? "SERVING" : "NOT_SERVING");

  // One device: its backend's name, as before there were several. Several: each backend's name
  // (a GPU's starts with its device name), or the device name where it does not ("cpu").
  const std::vector<EpisodeStoreStats> pools = store_->DeviceStats();
  std::vector<std::string> described;
  for (int d = 0; d < devices_->size(); ++d) {
    const DeviceSet::Member& m = devices_->member(d);
    const std::string backend = m.engine->backend().Name();
    described.push_back(devices_->size() == 1 || absl::StartsWith(backend, m.name) ? backend : m.name);
    const SchedulerLoad load = m.scheduler->load();
    const BackendMemoryStats memory = m.engine->MemoryStats();
    v1::DeviceInfo* info = response->add_devices();
    info->set_name(m.name);
    info->set_backend(backend);
    info->set_episodes_active(pools[d].episodes);
    info->set_episode_cache_bytes(static_cast<int64_t>(pools[d].cache_bytes));
    info->set_episode_cache_limit_bytes(static_cast<int64_t>(so.cache_limit_bytes));
    info->set_queue_depth(load.queued);
    info->set_running(load.running);
    info->set_memory_used_bytes(static_cast<int64_t>(memory.current_bytes));
    info->set_memory_peak_bytes(static_cast<int64_t>(memory.peak_bytes));
  }
  response->set_device(absl::StrJoin(described, ", "));
}

}  // namespace blurr
