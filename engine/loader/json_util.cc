#include "engine/loader/json_util.h"

#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "absl/strings/str_cat.h"

namespace blurr::loader_internal {

double JsonDoubleForFloat(float value) {
  if (!std::isfinite(value)) return static_cast<double>(value);
  char buf[64];
  const auto result = std::to_chars(buf, buf + sizeof(buf) - 1, value);  // shortest round trip
  *result.ptr = '\0';
  const double shortest = std::strtod(buf, nullptr);
  // Reading goes decimal -> double -> float; keep the short form only when that lands on `value`.
  return static_cast<float>(shortest) == value ? shortest : static_cast<double>(value);
}

absl::StatusOr<float> JsonFloat(const nlohmann::json& value, absl::string_view what) {
  if (!value.is_number()) return absl::InvalidArgumentError(absl::StrCat(what, ": expected a number, got ", value.dump()));
  const float f = static_cast<float>(value.get<double>());
  if (!std::isfinite(f)) return absl::InvalidArgumentError(absl::StrCat(what, ": ", value.dump(), " is not a finite float"));
  return f;
}

absl::StatusOr<int64_t> JsonInt(const nlohmann::json& value, absl::string_view what, int64_t min, int64_t max) {
  if (value.is_number_unsigned()) {
    const uint64_t u = value.get<uint64_t>();
    if (u <= static_cast<uint64_t>(max) && static_cast<int64_t>(u) >= min) return static_cast<int64_t>(u);
  } else if (value.is_number_integer()) {
    const int64_t i = value.get<int64_t>();
    if (i >= min && i <= max) return i;
  } else {
    return absl::InvalidArgumentError(absl::StrCat(what, ": expected an integer, got ", value.dump()));
  }
  return absl::InvalidArgumentError(absl::StrCat(what, ": ", value.dump(), " is outside [", min, ", ", max, "]"));
}

absl::StatusOr<std::string> ReadFileToString(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::exists(path, ec)) return absl::NotFoundError(absl::StrCat(path, ": no such file"));
  if (std::filesystem::is_directory(path, ec)) {
    return absl::FailedPreconditionError(absl::StrCat(path, ": is a directory, expected a file"));
  }
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::FailedPreconditionError(absl::StrCat(path, ": cannot open: ", std::strerror(errno)));
  std::stringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) return absl::DataLossError(absl::StrCat(path, ": read failed"));
  return buffer.str();
}

absl::Status WriteStringToFile(const std::string& path, absl::string_view contents) {
  const std::string tmp = path + ".tmp";
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  if (f == nullptr) return absl::FailedPreconditionError(absl::StrCat(tmp, ": cannot create: ", std::strerror(errno)));
  bool ok = std::fwrite(contents.data(), 1, contents.size(), f) == contents.size();
  ok = (std::fclose(f) == 0) && ok;
  if (!ok) {
    std::remove(tmp.c_str());
    return absl::DataLossError(absl::StrCat(tmp, ": write failed"));
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    std::remove(tmp.c_str());
    return absl::FailedPreconditionError(absl::StrCat("cannot rename ", tmp, " to ", path, ": ", std::strerror(errno)));
  }
  return absl::OkStatus();
}

}  // namespace blurr::loader_internal
