// blurr::PolicyClient: the C++ client of blurr.v1.PolicyService (proto/blurr/v1/policy_service.proto).
//
//   auto client = blurr::PolicyClient::Create({.target = "127.0.0.1:50051"});
//   if (!client.ok()) ...
//   v1::StartEpisodeRequest start;
//   start.set_episode_id(blurr::NewEpisodeId());
//   start.set_instruction("put the spoon on the towel");
//   auto episode = (*client)->StartEpisode(start);           // the geometry the server expects
//   v1::ActRequest act;
//   act.set_episode_id(episode->episode_id());
//   blurr::AddRgbImage(episode->cameras(0), width, height, pixels, act.mutable_observation());
//   auto chunk = (*client)->Act(act);                        // chunk->actions(): horizon × action_dim
//
// Contract:
//   * Every call carries a deadline: CallOptions::timeout, else PolicyClientOptions::timeout. The
//     deadline bounds the whole call, retries and back-off sleeps included.
//   * UNAVAILABLE (server loading, warming or draining; no connection yet) is retried with
//     exponential back-off and jitter, at most RetryPolicy::max_attempts attempts in all, and never
//     past the deadline. No other code is retried. An Act retried after a connection broke
//     mid-call may have run on the server (its episode step counter then advanced once more).
//   * Episode calls (StartEpisode with a client-chosen ID, Act, EndEpisode, StreamAct) send the
//     `x-episode-id` metadata so a gRPC-aware proxy can route an episode to one replica. Behind such
//     a proxy, choose episode IDs on the client (NewEpisodeId), since a server-generated ID is only
//     known after the first call was routed.
//   * Errors come back as absl::Status with the server's canonical code and message (client-side
//     failures, e.g. a deadline that passed on the client, carry gRPC's code and text). Nothing here
//     throws or aborts on anything the server or the caller sends.
//   * A PolicyClient is thread-safe: any number of threads may call it at once. Each client owns its
//     own connection (a local subchannel pool), so two clients in one process model two robots.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/time/time.h"
#include "absl/types/span.h"
#include "blurr/v1/policy_service.grpc.pb.h"
#include "grpcpp/channel.h"
#include "grpcpp/client_context.h"
#include "grpcpp/support/sync_stream.h"

namespace blurr {

// The request metadata key that carries the episode ID (proxies hash on it).
inline constexpr char kEpisodeIdMetadataKey[] = "x-episode-id";

struct RetryPolicy {
  int max_attempts = 4;                                  // attempts in all, the first included (1 = no retry)
  absl::Duration initial_backoff = absl::Milliseconds(50);
  absl::Duration max_backoff = absl::Seconds(2);
  double backoff_multiplier = 2.0;
  double jitter = 0.2;  // each sleep is drawn uniformly from backoff × [1 − jitter, 1 + jitter]
};

// The sleep before retry number `retry` (1 = the first retry): initial_backoff × multiplier^(retry−1),
// capped at max_backoff, then scaled by 1 + jitter × (2u − 1) for u in [0, 1).
absl::Duration RetryBackoff(const RetryPolicy& policy, int retry, double u);

struct PolicyClientOptions {
  std::string target = "127.0.0.1:50051";  // HOST:PORT (any gRPC target string)
  absl::Duration timeout = absl::Seconds(10);  // default deadline of unary calls
  absl::Duration stream_timeout = absl::Hours(1);  // deadline of a whole StreamAct stream
  RetryPolicy retry;

  // TLS. With use_tls and no root CA file, the system's roots are used. A client certificate and
  // key (both PEM files) turn it into mTLS. tls_server_name overrides the name checked against the
  // server's certificate (e.g. when connecting by IP address).
  bool use_tls = false;
  std::string tls_root_ca_file;
  std::string tls_client_cert_file;
  std::string tls_client_key_file;
  std::string tls_server_name;

  // Sent as `authorization: Bearer <token>` on every call when not empty.
  std::string bearer_token;

  int max_receive_message_bytes = 64 << 20;
};

// Per-call settings; a zero timeout means the client's default.
struct CallOptions {
  absl::Duration timeout = absl::ZeroDuration();
};

// One StreamAct stream bound to one episode: each Act writes one request and reads its response
// (the server answers in order). Errors of one request come back from its Act; the stream stays
// open. A stream is used by one thread at a time. Not retried: a broken stream returns its status
// from every later Act and from Finish.
class ActStream {
 public:
  ~ActStream();  // finishes the stream (cancels it if Finish was not called)
  ActStream(const ActStream&) = delete;
  ActStream& operator=(const ActStream&) = delete;

  // The request's episode_id is set to the stream's episode when empty.
  absl::StatusOr<v1::ActResponse> Act(v1::ActRequest request);
  // Half-closes the stream and returns its final status.
  absl::Status Finish();

 private:
  friend class PolicyClient;
  ActStream(std::string episode_id, std::unique_ptr<grpc::ClientContext> context,
            std::unique_ptr<grpc::ClientReaderWriter<v1::ActRequest, v1::StreamActResponse>> stream);

  std::string episode_id_;
  std::unique_ptr<grpc::ClientContext> context_;
  std::unique_ptr<grpc::ClientReaderWriter<v1::ActRequest, v1::StreamActResponse>> stream_;
  bool finished_ = false;
  absl::Status final_status_;
};

class PolicyClient {
 public:
  // Fails on bad options or unreadable TLS files; does not connect (the first call does).
  static absl::StatusOr<std::unique_ptr<PolicyClient>> Create(const PolicyClientOptions& options);

  const PolicyClientOptions& options() const { return options_; }

  absl::StatusOr<v1::GetServerInfoResponse> GetServerInfo(const CallOptions& call = {});
  absl::StatusOr<v1::StartEpisodeResponse> StartEpisode(const v1::StartEpisodeRequest& request,
                                                        const CallOptions& call = {});
  absl::StatusOr<v1::ActResponse> Act(const v1::ActRequest& request, const CallOptions& call = {});
  // The call's status, then one status-or-response per request, in order. More requests than the
  // server takes in one call (GetServerInfo's max_batch_act_items, read once and kept; 0 from an
  // older server: no limit) go as several calls, one after another, under the one deadline; an
  // error of any of them is the whole call's.
  absl::StatusOr<std::vector<absl::StatusOr<v1::ActResponse>>> BatchAct(const v1::BatchActRequest& request,
                                                                         const CallOptions& call = {});
  absl::StatusOr<v1::EndEpisodeResponse> EndEpisode(absl::string_view episode_id, const CallOptions& call = {});
  // Opens a stream for `episode_id` (CallOptions::timeout, else stream_timeout, bounds the stream).
  absl::StatusOr<std::unique_ptr<ActStream>> OpenActStream(absl::string_view episode_id,
                                                           const CallOptions& call = {});

 private:
  PolicyClient(PolicyClientOptions options, std::shared_ptr<grpc::Channel> channel);

  // A context with the deadline, the bearer token and (if not empty) the episode ID.
  std::unique_ptr<grpc::ClientContext> MakeContext(absl::Time deadline, absl::string_view episode_id) const;
  absl::Time Deadline(const CallOptions& call, absl::Duration fallback) const;
  // Runs `attempt` (one RPC on a fresh context) with the retry policy.
  template <class Response, class Attempt>
  absl::StatusOr<Response> CallWithRetry(const CallOptions& call, absl::string_view episode_id, Attempt attempt);

  // One BatchAct call (no split) under `deadline`.
  absl::StatusOr<std::vector<absl::StatusOr<v1::ActResponse>>> BatchActCall(const v1::BatchActRequest& request,
                                                                             absl::Time deadline);

  PolicyClientOptions options_;
  std::atomic<int> max_batch_act_items_{-1};  // the server's, once read (-1: not yet)
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::PolicyService::Stub> stub_;
};

// A fresh random episode ID ("ep-" + 16 hex digits).
std::string NewEpisodeId();

// Appends a RAW_RGB8 image (height × width × 3 bytes, row-major) to `observation`. The pixel count is
// not checked here: the server answers INVALID_ARGUMENT when it disagrees with the sizes.
void AddRgbImage(absl::string_view camera, int width, int height, absl::Span<const uint8_t> rgb,
                 v1::Observation* observation);

// The canonical name of a status code ("UNAVAILABLE"), for reports.
std::string StatusCodeName(absl::StatusCode code);

}  // namespace blurr
