// The one place where engine statuses become RPC statuses (design.md section 7).
#pragma once

#include <grpcpp/support/status.h>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"

namespace blurr {

// Canonical codes map one to one. Messages of codes a client can act on pass through (they say what
// to fix); INTERNAL, UNKNOWN and DATA_LOSS carry internals, so the client gets a generic message
// and the details go to the server log.
grpc::Status ToGrpcStatus(const absl::Status& status);
// The code alone (for metrics), without touching the message.
grpc::StatusCode ToGrpcCode(absl::StatusCode code);

// "OK", "INVALID_ARGUMENT", ... (the `code` label of blurr_requests_total).
absl::string_view GrpcCodeName(grpc::StatusCode code);
constexpr int kNumGrpcCodes = 17;  // OK .. UNAUTHENTICATED

}  // namespace blurr
