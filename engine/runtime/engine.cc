#include "engine/runtime/engine.h"

#include <algorithm>
#include <cmath>
#include <optional>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "engine/core/logging.h"
#include "engine/core/status.h"

namespace blurr {

absl::StatusOr<std::unique_ptr<Engine>> Engine::Create(const EngineOptions& options) {
  BLURR_ASSIGN_OR_RETURN(std::shared_ptr<const ModelSource> source, ModelSource::Load(options));
  return Create(std::move(source), options);
}

absl::StatusOr<std::unique_ptr<Engine>> Engine::Create(std::shared_ptr<const ModelSource> source,
                                                       const EngineDeviceOptions& options) {
  if (source == nullptr) return absl::InvalidArgumentError("Engine::Create: no model source");
  std::unique_ptr<Engine> e(new Engine());
  e->options_ = options;
  e->source_ = std::move(source);
  const HostWeights& weights = e->source_->weights();
  std::vector<Precision> precisions;
  if (options.device.is_cpu()) {
    precisions.push_back(Precision::kFp32);
  } else if (options.precisions.empty()) {
    precisions.push_back(Precision::kBf16);
  } else {
    precisions.insert(precisions.end(), options.precisions.begin(), options.precisions.end());
  }
  for (Precision precision : precisions) {
    if (e->ReplicaFor(precision) != nullptr) continue;
    auto replica = std::make_unique<Replica>();
    replica->precision = precision;
    const DType dtype = precision == Precision::kFp32 ? DType::kF32 : DType::kBF16;
    BLURR_ASSIGN_OR_RETURN(replica->backend, CreateBackend(options.device, dtype));
    BLURR_ASSIGN_OR_RETURN(replica->model, Pi0Model::Create(e->config(), weights, replica->backend.get()));
    BLURR_LOG(INFO) << "engine ready: " << e->model_identity() << " on " << replica->backend->Name() << " ("
                    << PrecisionName(precision) << "), weights " << replica->model->weight_bytes() / 1e6
                    << " MB, arena " << replica->model->arena_bytes() / 1e6 << " MB";
    e->replicas_.push_back(std::move(replica));
  }
  return e;
}

Engine::Replica* Engine::ReplicaFor(Precision precision) const {
  for (const auto& r : replicas_) {
    if (r->precision == precision) return r.get();
  }
  return nullptr;
}

std::vector<Precision> Engine::loaded_precisions() const {
  std::vector<Precision> out;
  for (const auto& r : replicas_) out.push_back(r->precision);
  return out;
}

BackendMemoryStats Engine::MemoryStats() const {
  BackendMemoryStats total;
  for (const auto& r : replicas_) {
    const BackendMemoryStats s = r->backend->MemoryStats();
    total.current_bytes += s.current_bytes;
    total.peak_bytes += s.peak_bytes;
  }
  return total;
}

absl::StatusOr<InferenceOptions> Engine::ResolveOptions(const InferenceOptions& requested) const {
  BLURR_RETURN_IF_ERROR(requested.Validate());
  InferenceOptions resolved = requested;
  if (options_.device.is_cpu()) {
    resolved.precision = Precision::kFp32;
    resolved.graphs = CudaGraphs::kOff;
    resolved.attention = AttentionImpl::kNaive;
    return resolved;
  }
  if (ReplicaFor(resolved.precision) == nullptr) {
    std::vector<std::string> loaded;
    for (Precision p : loaded_precisions()) loaded.emplace_back(PrecisionName(p));
    return absl::FailedPreconditionError(absl::StrCat("precision ", PrecisionName(resolved.precision),
                                                      " is not loaded on this server (loaded: ",
                                                      absl::StrJoin(loaded, ", "), ")"));
  }
  if (resolved.graphs == CudaGraphs::kOn && !ReplicaFor(resolved.precision)->backend->SupportsGraphs()) {
    resolved.graphs = CudaGraphs::kOff;
  }
  return resolved;
}

absl::StatusOr<std::unique_ptr<Episode>> Engine::StartEpisode(absl::string_view instruction,
                                                              const InferenceOptions& options, uint64_t noise_seed,
                                                              const ExactShortcuts& shortcuts) {
  BLURR_ASSIGN_OR_RETURN(InferenceOptions resolved, ResolveOptions(options));
  auto ep = std::make_unique<Episode>();
  ep->instruction = std::string(instruction);
  BLURR_ASSIGN_OR_RETURN(ep->prompt, TokenizePi0Prompt(tokenizer(), instruction, config().max_token_len));
  if (ep->prompt.truncated) {
    BLURR_LOG(WARNING) << "instruction longer than " << config().max_token_len << " tokens was truncated";
  }
  {
    Replica* r = ReplicaFor(resolved.precision);
    absl::MutexLock lock(&r->mu);
    BLURR_ASSIGN_OR_RETURN(ep->model, r->model->PrepareEpisode(ep->prompt.ids, ep->prompt.mask, resolved, shortcuts));
  }
  ep->noise_seed = noise_seed;
  ep->rng = Rng(noise_seed);
  return ep;
}

absl::StatusOr<Engine::PreparedAct> Engine::PrepareAct(Episode& episode, const Observation& observation) const {
  const Pi0Config& c = config();
  PreparedAct prepared;
  std::vector<CameraInput>& cameras = prepared.cameras;
  cameras.resize(c.max_cameras());
  for (const NamedImage& image : observation.images) {
    int slot = -1;
    for (int i = 0; i < c.max_cameras(); ++i) {
      if (c.camera_names[i] == image.camera) slot = i;
    }
    if (slot < 0) {
      return absl::InvalidArgumentError(absl::StrCat("unknown camera '", image.camera, "' (this model has ",
                                                     absl::StrJoin(c.camera_names, ", "), ")"));
    }
    if (cameras[slot].rgb != nullptr) {
      return absl::InvalidArgumentError(absl::StrCat("camera '", image.camera, "' given twice"));
    }
    if (image.width <= 0 || image.height <= 0 || image.rgb == nullptr) {
      return absl::InvalidArgumentError(
          absl::StrCat("camera '", image.camera, "': image is empty (", image.width, "x", image.height, ")"));
    }
    cameras[slot] = CameraInput{image.rgb, image.width, image.height, true};
  }
  if (static_cast<int>(observation.state.size()) != robot_state_dim()) {
    return absl::InvalidArgumentError(absl::StrCat("state must have ", robot_state_dim(), " values, got ",
                                                   observation.state.size()));
  }
  for (size_t i = 0; i < observation.state.size(); ++i) {
    if (!std::isfinite(observation.state[i])) {
      return absl::InvalidArgumentError(absl::StrCat("state[", i, "] is not finite"));
    }
  }
  BLURR_ASSIGN_OR_RETURN(prepared.state, NormalizeState(norm_stats(), observation.state, c.action_dim));
  const size_t noise_size = static_cast<size_t>(c.action_horizon) * c.action_dim;
  if (observation.noise.has_value()) {
    if (observation.noise->size() != noise_size) {
      return absl::InvalidArgumentError(absl::StrCat("noise must have ", noise_size, " values (", c.action_horizon,
                                                     " x ", c.action_dim, "), got ", observation.noise->size()));
    }
    for (size_t i = 0; i < noise_size; ++i) {
      if (!std::isfinite((*observation.noise)[i])) {
        return absl::InvalidArgumentError(absl::StrCat("noise[", i, "] is not finite"));
      }
    }
    prepared.noise = *observation.noise;
  } else {
    prepared.noise.resize(noise_size);
    episode.rng.FillNormal(prepared.noise.data(), prepared.noise.size(), 1.0f);
  }
  if (ReplicaFor(episode.model.options.precision) == nullptr) {
    return absl::FailedPreconditionError("the episode's precision is not loaded on this engine");
  }
  return prepared;
}

absl::StatusOr<ActOutput> Engine::FinishAct(Episode& episode, const ActResult& result) const {
  const Pi0Config& c = config();
  ActOutput out;
  BLURR_ASSIGN_OR_RETURN(out.actions,
                         UnnormalizeActions(norm_stats(), result.actions, c.action_dim, robot_action_dim()));
  out.horizon = c.action_horizon;
  out.action_dim = robot_action_dim();
  out.step_index = episode.acts++;
  out.timings = result.timings;
  out.flops = result.flops;
  out.work = result.work;
  out.pass_flops = result.pass_flops;
  out.graph_use = result.graph_use;
  episode.last_chunk = out.actions;
  return out;
}

absl::StatusOr<ActOutput> Engine::Act(Episode& episode, const Observation& observation) {
  BLURR_ASSIGN_OR_RETURN(const PreparedAct prepared, PrepareAct(episode, observation));
  ActResult result;
  {
    Replica* r = ReplicaFor(episode.model.options.precision);
    absl::MutexLock lock(&r->mu);
    BLURR_ASSIGN_OR_RETURN(result, r->model->Act(episode.model, prepared.request()));
  }
  return FinishAct(episode, result);
}

absl::Status Engine::ReserveBatch(int max_batch) {
  for (const auto& r : replicas_) {
    absl::MutexLock lock(&r->mu);
    BLURR_RETURN_IF_ERROR(r->model->ReserveBatch(max_batch));
    BLURR_LOG(INFO) << "engine on " << r->backend->Name() << " (" << PrecisionName(r->precision)
                    << "): batches of up to " << max_batch << " Acts, arena " << r->model->arena_bytes() / 1e6 << " MB";
  }
  return absl::OkStatus();
}

int Engine::max_batch() const {
  int n = 1 << 30;
  for (const auto& r : replicas_) n = std::min(n, r->model->batch_capacity());
  return n;
}

std::vector<absl::StatusOr<ActOutput>> Engine::ActBatch(absl::Span<Episode* const> episodes,
                                                        absl::Span<const Observation* const> observations) {
  const size_t n = episodes.size();
  std::vector<absl::StatusOr<ActOutput>> out(n, absl::InternalError("not run"));
  if (observations.size() != n) {
    for (auto& o : out) {
      o = absl::InvalidArgumentError(absl::StrCat("ActBatch: ", n, " episodes but ", observations.size(), " observations"));
    }
    return out;
  }
  // Each entry checked alone: a bad one fails by itself, before anything runs.
  std::vector<std::optional<PreparedAct>> prepared(n);
  for (size_t i = 0; i < n; ++i) {
    absl::StatusOr<PreparedAct> p = PrepareAct(*episodes[i], *observations[i]);
    if (p.ok()) {
      prepared[i] = *std::move(p);
    } else {
      out[i] = p.status();
    }
  }
  // Groups of equal options (one replica, one kind of pass), in order of first appearance; each
  // runs in model passes of at most the arena's capacity.
  std::vector<bool> taken(n, false);
  for (size_t first = 0; first < n; ++first) {
    if (!prepared[first].has_value() || taken[first]) continue;
    const Pi0Episode& lead = episodes[first]->model;
    std::vector<size_t> group;
    for (size_t i = first; i < n; ++i) {
      if (!prepared[i].has_value() || taken[i]) continue;
      const Pi0Episode& m = episodes[i]->model;
      if (m.options == lead.options && m.shortcuts == lead.shortcuts) {
        group.push_back(i);
        taken[i] = true;
      }
    }
    Replica* r = ReplicaFor(lead.options.precision);
    absl::MutexLock lock(&r->mu);
    const size_t capacity = static_cast<size_t>(r->model->batch_capacity());
    for (size_t begin = 0; begin < group.size(); begin += capacity) {
      const size_t end = std::min(group.size(), begin + capacity);
      std::vector<const Pi0Episode*> models;
      std::vector<ActRequest> requests;
      for (size_t j = begin; j < end; ++j) {
        models.push_back(&episodes[group[j]]->model);
        requests.push_back(prepared[group[j]]->request());
      }
      absl::StatusOr<std::vector<ActResult>> results = r->model->ActBatch(models, requests);
      for (size_t j = begin; j < end; ++j) {
        const size_t i = group[j];
        out[i] = results.ok() ? FinishAct(*episodes[i], (*results)[j - begin]) : absl::StatusOr<ActOutput>(results.status());
      }
    }
  }
  return out;
}

}  // namespace blurr
