// Status helpers. Abseil 20220623 ships no RETURN_IF_ERROR / ASSIGN_OR_RETURN, so they live here.
#pragma once

#include <utility>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

#define BLURR_STATUS_CONCAT_INNER_(a, b) a##b
#define BLURR_STATUS_CONCAT_(a, b) BLURR_STATUS_CONCAT_INNER_(a, b)

// Evaluates `expr` (an absl::Status); returns it from the enclosing function when it is not OK.
#define BLURR_RETURN_IF_ERROR(expr) \
  BLURR_RETURN_IF_ERROR_IMPL_(BLURR_STATUS_CONCAT_(blurr_status_, __COUNTER__), expr)
#define BLURR_RETURN_IF_ERROR_IMPL_(status, expr) \
  do {                                            \
    ::absl::Status status = (expr);               \
    if (!status.ok()) return status;              \
  } while (false)

// BLURR_ASSIGN_OR_RETURN(lhs, expr): evaluates `expr` (an absl::StatusOr<T>); on error returns its
// status, otherwise moves the value into `lhs` (which may be a declaration, e.g. `auto x`).
#define BLURR_ASSIGN_OR_RETURN(lhs, expr) \
  BLURR_ASSIGN_OR_RETURN_IMPL_(BLURR_STATUS_CONCAT_(blurr_statusor_, __COUNTER__), lhs, expr)
#define BLURR_ASSIGN_OR_RETURN_IMPL_(statusor, lhs, expr) \
  auto statusor = (expr);                                 \
  if (!statusor.ok()) return std::move(statusor).status(); \
  lhs = std::move(statusor).value()
