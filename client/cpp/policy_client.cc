#include "client/cpp/policy_client.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <optional>
#include <sstream>
#include <utility>

#include "absl/random/random.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/time/clock.h"
#include "grpc/grpc.h"
#include "grpcpp/create_channel.h"
#include "grpcpp/security/credentials.h"
#include "grpcpp/support/channel_arguments.h"

namespace blurr {
namespace {

// The one place a grpc::Status becomes an absl::Status: the canonical codes are numerically equal.
absl::Status FromGrpc(const grpc::Status& status) {
  if (status.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
}

absl::Status FromItem(int code, const std::string& message) {
  if (code == 0) return absl::OkStatus();
  if (code < 0 || code > static_cast<int>(absl::StatusCode::kUnauthenticated)) {
    return absl::UnknownError(absl::StrCat("server sent status code ", code, ": ", message));
  }
  return absl::Status(static_cast<absl::StatusCode>(code), message);
}

absl::StatusOr<std::string> ReadFile(const std::string& path, absl::string_view what) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot read ", what, " '", path, "'"));
  std::ostringstream contents;
  contents << in.rdbuf();
  if (in.bad()) return absl::DataLossError(absl::StrCat("error reading ", what, " '", path, "'"));
  return contents.str();
}

absl::Status ValidateOptions(const PolicyClientOptions& o) {
  if (o.target.empty()) return absl::InvalidArgumentError("the server target is empty (want HOST:PORT)");
  if (o.timeout <= absl::ZeroDuration()) return absl::InvalidArgumentError("the default timeout must be positive");
  if (o.stream_timeout <= absl::ZeroDuration()) {
    return absl::InvalidArgumentError("the stream timeout must be positive");
  }
  const RetryPolicy& r = o.retry;
  if (r.max_attempts < 1 || r.max_attempts > 100) {
    return absl::InvalidArgumentError("retry max_attempts must be in 1..100");
  }
  if (r.initial_backoff < absl::ZeroDuration() || r.max_backoff < r.initial_backoff) {
    return absl::InvalidArgumentError("retry back-off needs 0 <= initial_backoff <= max_backoff");
  }
  if (!(r.backoff_multiplier >= 1.0) || !std::isfinite(r.backoff_multiplier)) {
    return absl::InvalidArgumentError("retry backoff_multiplier must be a finite number >= 1");
  }
  if (!(r.jitter >= 0.0 && r.jitter <= 1.0)) return absl::InvalidArgumentError("retry jitter must be in [0, 1]");
  if (!o.use_tls && (!o.tls_root_ca_file.empty() || !o.tls_client_cert_file.empty() ||
                     !o.tls_client_key_file.empty() || !o.tls_server_name.empty())) {
    return absl::InvalidArgumentError("TLS files or a TLS server name were given without use_tls");
  }
  if (o.tls_client_cert_file.empty() != o.tls_client_key_file.empty()) {
    return absl::InvalidArgumentError("mTLS needs both a client certificate and its key");
  }
  if (o.bearer_token.find_first_of("\r\n") != std::string::npos) {
    return absl::InvalidArgumentError("the bearer token contains a line break");
  }
  if (o.max_receive_message_bytes <= 0) {
    return absl::InvalidArgumentError("max_receive_message_bytes must be positive");
  }
  return absl::OkStatus();
}

}  // namespace

absl::Duration RetryBackoff(const RetryPolicy& policy, int retry, double u) {
  double seconds = absl::ToDoubleSeconds(policy.initial_backoff);
  const double cap = absl::ToDoubleSeconds(policy.max_backoff);
  for (int i = 1; i < retry && seconds < cap; ++i) seconds *= policy.backoff_multiplier;
  seconds = std::min(seconds, cap);
  u = std::clamp(u, 0.0, 1.0);
  return absl::Nanoseconds(std::llround(1e9 * seconds * (1.0 + policy.jitter * (2.0 * u - 1.0))));
}

// ---- PolicyClient --------------------------------------------------------------------------------

absl::StatusOr<std::unique_ptr<PolicyClient>> PolicyClient::Create(const PolicyClientOptions& options) {
  if (absl::Status s = ValidateOptions(options); !s.ok()) return s;
  std::shared_ptr<grpc::ChannelCredentials> credentials;
  if (options.use_tls) {
    grpc::SslCredentialsOptions ssl;
    if (!options.tls_root_ca_file.empty()) {
      auto pem = ReadFile(options.tls_root_ca_file, "TLS root CA file");
      if (!pem.ok()) return pem.status();
      ssl.pem_root_certs = *std::move(pem);
    }
    if (!options.tls_client_cert_file.empty()) {
      auto cert = ReadFile(options.tls_client_cert_file, "TLS client certificate");
      if (!cert.ok()) return cert.status();
      auto key = ReadFile(options.tls_client_key_file, "TLS client key");
      if (!key.ok()) return key.status();
      ssl.pem_cert_chain = *std::move(cert);
      ssl.pem_private_key = *std::move(key);
    }
    credentials = grpc::SslCredentials(ssl);
  } else {
    credentials = grpc::InsecureChannelCredentials();
  }
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(options.max_receive_message_bytes);
  args.SetMaxSendMessageSize(-1);
  // Our own retry loop is the only one: gRPC's retries (a service-config feature) stay off.
  args.SetInt(GRPC_ARG_ENABLE_RETRIES, 0);
  // One connection per client, not shared with other clients to the same target in this process.
  args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  if (!options.tls_server_name.empty()) args.SetSslTargetNameOverride(options.tls_server_name);
  std::shared_ptr<grpc::Channel> channel = grpc::CreateCustomChannel(options.target, credentials, args);
  if (channel == nullptr) return absl::InternalError("could not create a gRPC channel");
  return std::unique_ptr<PolicyClient>(new PolicyClient(options, std::move(channel)));
}

PolicyClient::PolicyClient(PolicyClientOptions options, std::shared_ptr<grpc::Channel> channel)
    : options_(std::move(options)), channel_(std::move(channel)), stub_(v1::PolicyService::NewStub(channel_)) {}

absl::Time PolicyClient::Deadline(const CallOptions& call, absl::Duration fallback) const {
  const absl::Duration timeout = call.timeout > absl::ZeroDuration() ? call.timeout : fallback;
  return absl::Now() + timeout;
}

std::unique_ptr<grpc::ClientContext> PolicyClient::MakeContext(absl::Time deadline,
                                                               absl::string_view episode_id) const {
  auto context = std::make_unique<grpc::ClientContext>();
  context->set_deadline(absl::ToChronoTime(deadline));
  if (!options_.bearer_token.empty()) context->AddMetadata("authorization", "Bearer " + options_.bearer_token);
  if (!episode_id.empty()) context->AddMetadata(kEpisodeIdMetadataKey, std::string(episode_id));
  return context;
}

template <class Response, class Attempt>
absl::StatusOr<Response> PolicyClient::CallWithRetry(const CallOptions& call, absl::string_view episode_id,
                                                     Attempt attempt) {
  const absl::Time deadline = Deadline(call, options_.timeout);
  std::optional<absl::BitGen> rng;  // seeded only when a retry needs jitter
  for (int n = 1;; ++n) {
    std::unique_ptr<grpc::ClientContext> context = MakeContext(deadline, episode_id);
    // gRPC keeps deadlines to the millisecond, so a call sent after its deadline can still come back
    // OK from a fast server; an attempt that is already late is not sent.
    if (absl::Now() >= deadline) {
      return absl::DeadlineExceededError(absl::StrCat("the call's deadline passed before attempt ", n,
                                                      " was sent; give it a longer timeout"));
    }
    Response response;
    grpc::Status status = attempt(context.get(), &response);
    if (status.ok()) return response;
    if (status.error_code() != grpc::StatusCode::UNAVAILABLE || n >= options_.retry.max_attempts) {
      return FromGrpc(status);
    }
    if (!rng.has_value()) rng.emplace();
    const absl::Duration sleep = RetryBackoff(options_.retry, n, absl::Uniform(*rng, 0.0, 1.0));
    if (absl::Now() + sleep >= deadline) return FromGrpc(status);
    absl::SleepFor(sleep);
  }
}

absl::StatusOr<v1::GetServerInfoResponse> PolicyClient::GetServerInfo(const CallOptions& call) {
  const v1::GetServerInfoRequest request;
  return CallWithRetry<v1::GetServerInfoResponse>(
      call, "", [&](grpc::ClientContext* c, v1::GetServerInfoResponse* r) { return stub_->GetServerInfo(c, request, r); });
}

absl::StatusOr<v1::StartEpisodeResponse> PolicyClient::StartEpisode(const v1::StartEpisodeRequest& request,
                                                                    const CallOptions& call) {
  return CallWithRetry<v1::StartEpisodeResponse>(
      call, request.episode_id(),
      [&](grpc::ClientContext* c, v1::StartEpisodeResponse* r) { return stub_->StartEpisode(c, request, r); });
}

absl::StatusOr<v1::ActResponse> PolicyClient::Act(const v1::ActRequest& request, const CallOptions& call) {
  return CallWithRetry<v1::ActResponse>(
      call, request.episode_id(), [&](grpc::ClientContext* c, v1::ActResponse* r) { return stub_->Act(c, request, r); });
}

absl::StatusOr<std::vector<absl::StatusOr<v1::ActResponse>>> PolicyClient::BatchAct(
    const v1::BatchActRequest& request, const CallOptions& call) {
  const absl::Time deadline = Deadline(call, options_.timeout);
  const int n = request.requests_size();
  int limit = n;
  if (n > 1) {
    if (max_batch_act_items_.load() < 0) {
      const absl::Duration left = std::max(deadline - absl::Now(), absl::Nanoseconds(1));
      absl::StatusOr<v1::GetServerInfoResponse> info = GetServerInfo({.timeout = left});
      if (!info.ok()) return info.status();
      max_batch_act_items_.store(info->max_batch_act_items());
    }
    if (const int server = max_batch_act_items_.load(); server > 0) limit = server;
  }
  if (n <= limit) return BatchActCall(request, deadline);
  std::vector<absl::StatusOr<v1::ActResponse>> items;
  items.reserve(n);
  for (int start = 0; start < n; start += limit) {
    v1::BatchActRequest part;
    for (int i = start; i < std::min(n, start + limit); ++i) *part.add_requests() = request.requests(i);
    auto part_items = BatchActCall(part, deadline);
    if (!part_items.ok()) return part_items.status();
    for (auto& item : *part_items) items.push_back(std::move(item));
  }
  return items;
}

absl::StatusOr<std::vector<absl::StatusOr<v1::ActResponse>>> PolicyClient::BatchActCall(
    const v1::BatchActRequest& request, absl::Time deadline) {
  const absl::Duration left = deadline - absl::Now();
  if (left <= absl::ZeroDuration()) {
    return absl::DeadlineExceededError("the BatchAct's deadline passed before all its requests were sent; give it "
                                       "a longer timeout");
  }
  // A batch spans episodes, so it names none for routing.
  auto response = CallWithRetry<v1::BatchActResponse>({.timeout = left}, "",
                                                      [&](grpc::ClientContext* c, v1::BatchActResponse* r) {
                                                        return stub_->BatchAct(c, request, r);
                                                      });
  if (!response.ok()) return response.status();
  if (response->items_size() != request.requests_size()) {
    return absl::InternalError(absl::StrCat("BatchAct sent ", request.requests_size(), " requests but got ",
                                            response->items_size(), " items back"));
  }
  std::vector<absl::StatusOr<v1::ActResponse>> items;
  items.reserve(response->items_size());
  for (v1::BatchActItem& item : *response->mutable_items()) {
    if (absl::Status s = FromItem(item.code(), item.message()); !s.ok()) {
      items.emplace_back(std::move(s));
    } else {
      items.emplace_back(std::move(*item.mutable_response()));
    }
  }
  return items;
}

absl::StatusOr<v1::EndEpisodeResponse> PolicyClient::EndEpisode(absl::string_view episode_id,
                                                                const CallOptions& call) {
  v1::EndEpisodeRequest request;
  request.set_episode_id(std::string(episode_id));
  return CallWithRetry<v1::EndEpisodeResponse>(
      call, episode_id,
      [&](grpc::ClientContext* c, v1::EndEpisodeResponse* r) { return stub_->EndEpisode(c, request, r); });
}

absl::StatusOr<std::unique_ptr<ActStream>> PolicyClient::OpenActStream(absl::string_view episode_id,
                                                                       const CallOptions& call) {
  if (episode_id.empty()) return absl::InvalidArgumentError("a StreamAct stream needs an episode ID");
  std::unique_ptr<grpc::ClientContext> context = MakeContext(Deadline(call, options_.stream_timeout), episode_id);
  auto stream = stub_->StreamAct(context.get());
  if (stream == nullptr) return absl::InternalError("could not open a StreamAct stream");
  return std::unique_ptr<ActStream>(new ActStream(std::string(episode_id), std::move(context), std::move(stream)));
}

// ---- ActStream -----------------------------------------------------------------------------------

ActStream::ActStream(std::string episode_id, std::unique_ptr<grpc::ClientContext> context,
                     std::unique_ptr<grpc::ClientReaderWriter<v1::ActRequest, v1::StreamActResponse>> stream)
    : episode_id_(std::move(episode_id)), context_(std::move(context)), stream_(std::move(stream)) {}

ActStream::~ActStream() {
  if (!finished_) {
    context_->TryCancel();
    stream_->Finish().IgnoreError();
  }
}

absl::StatusOr<v1::ActResponse> ActStream::Act(v1::ActRequest request) {
  if (finished_) {
    return final_status_.ok() ? absl::FailedPreconditionError("the stream is finished") : final_status_;
  }
  if (request.episode_id().empty()) request.set_episode_id(episode_id_);
  v1::StreamActResponse response;
  // A failed Write or Read means the stream is over: its status says why.
  if (!stream_->Write(request) || !stream_->Read(&response)) {
    finished_ = true;
    final_status_ = FromGrpc(stream_->Finish());
    if (final_status_.ok()) final_status_ = absl::UnavailableError("the server closed the StreamAct stream");
    return final_status_;
  }
  if (absl::Status s = FromItem(response.code(), response.message()); !s.ok()) return s;
  return std::move(*response.mutable_response());
}

absl::Status ActStream::Finish() {
  if (finished_) return final_status_;
  finished_ = true;
  stream_->WritesDone();
  v1::StreamActResponse extra;
  while (stream_->Read(&extra)) {
  }
  final_status_ = FromGrpc(stream_->Finish());
  return final_status_;
}

// ---- helpers ---------------------------------------------------------------------------------------

std::string NewEpisodeId() {
  absl::BitGen rng;
  return absl::StrFormat("ep-%016x", absl::Uniform<uint64_t>(rng));
}

void AddRgbImage(absl::string_view camera, int width, int height, absl::Span<const uint8_t> rgb,
                 v1::Observation* observation) {
  v1::Image* image = observation->add_images();
  image->set_camera(std::string(camera));
  image->set_width(width);
  image->set_height(height);
  image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  image->set_data(rgb.data(), rgb.size());
}

std::string StatusCodeName(absl::StatusCode code) { return absl::StatusCodeToString(code); }

}  // namespace blurr
