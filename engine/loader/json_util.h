// JSON helpers shared by the loader's readers and writers (internal to engine/loader).
#pragma once

#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "nlohmann/json.hpp"

namespace blurr::loader_internal {

// The double to store in JSON for `value` so that the text is short ("1e-06", not
// "9.9999999747524271e-07") and still reads back as exactly `value` through JsonFloat.
double JsonDoubleForFloat(float value);

// A JSON number as float; InvalidArgument naming `what` otherwise (and for non-finite values).
absl::StatusOr<float> JsonFloat(const nlohmann::json& value, absl::string_view what);
// A JSON integer in [min, max]; InvalidArgument naming `what` otherwise.
absl::StatusOr<int64_t> JsonInt(const nlohmann::json& value, absl::string_view what, int64_t min, int64_t max);

// Reads a whole file; NotFound when it does not exist.
absl::StatusOr<std::string> ReadFileToString(const std::string& path);
// Writes `contents` to `<path>.tmp` and renames it into place.
absl::Status WriteStringToFile(const std::string& path, absl::string_view contents);

}  // namespace blurr::loader_internal
