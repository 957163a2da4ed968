// Minimal logging and invariant checks (Abseil 20220623 has no absl::log).
//
//   BLURR_LOG(INFO) << "loaded " << n << " tensors";     levels: INFO, WARNING, ERROR
//   BLURR_CHECK(cond) << "context";                      aborts: only for broken internal invariants,
//                                                         never for conditions caused by input.
// Lines go to stderr as "I1213 09:41:02.123 file.cc:42] message". SetMinLogLevel filters.
#pragma once

#include <sstream>
#include "absl/strings/string_view.h"

namespace blurr {

enum class LogLevel : int { kInfo = 0, kWarning = 1, kError = 2, kFatal = 3 };

void SetMinLogLevel(LogLevel level);
LogLevel MinLogLevel();

namespace logging_internal {

class LogMessage {
 public:
  LogMessage(LogLevel level, const char* file, int line);
  ~LogMessage();
  LogMessage(const LogMessage&) = delete;
  LogMessage& operator=(const LogMessage&) = delete;
  std::ostream& stream() { return stream_; }

 private:
  LogLevel level_;
  std::ostringstream stream_;
};

// Swallows the stream expression when a log statement is filtered out.
struct Voidify {
  void operator&(std::ostream&) {}
};

}  // namespace logging_internal
}  // namespace blurr

#define BLURR_LOG_LEVEL_INFO ::blurr::LogLevel::kInfo
#define BLURR_LOG_LEVEL_WARNING ::blurr::LogLevel::kWarning
#define BLURR_LOG_LEVEL_ERROR ::blurr::LogLevel::kError

#define BLURR_LOG(level)                                                        \
  (BLURR_LOG_LEVEL_##level < ::blurr::MinLogLevel())                            \
      ? (void)0                                                                 \
      : ::blurr::logging_internal::Voidify() &                                  \
            ::blurr::logging_internal::LogMessage(BLURR_LOG_LEVEL_##level, __FILE__, __LINE__).stream()

#define BLURR_CHECK(cond)                                                                  \
  (cond) ? (void)0                                                                         \
         : ::blurr::logging_internal::Voidify() &                                          \
               ::blurr::logging_internal::LogMessage(::blurr::LogLevel::kFatal, __FILE__, __LINE__) \
                       .stream()                                                           \
                   << "check failed: " #cond " "
