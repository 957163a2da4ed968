// Helpers shared by the engine/loader tests.
#pragma once

#include <stdlib.h>

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <string>
#include <system_error>
#include <utility>
#include <vector>

#include "absl/strings/string_view.h"
#include "gtest/gtest.h"

namespace blurr::loader_test {

// Directories made by MakeTempDir, removed when the test process exits.
class TempDirRegistry {
 public:
  static TempDirRegistry& Get() {
    static TempDirRegistry registry;
    return registry;
  }
  void Add(std::string dir) { dirs_.push_back(std::move(dir)); }
  ~TempDirRegistry() {
    for (const std::string& d : dirs_) {
      std::error_code ec;
      std::filesystem::remove_all(d, ec);
    }
  }

 private:
  std::vector<std::string> dirs_;
};

// A fresh directory under the test temp dir (removed at exit).
inline std::string MakeTempDir() {
  std::string pattern = testing::TempDir();
  if (pattern.empty() || pattern.back() != '/') pattern += '/';
  pattern += "blurr_loader_XXXXXX";
  char* dir = ::mkdtemp(pattern.data());
  EXPECT_NE(dir, nullptr) << "mkdtemp failed for " << pattern;
  TempDirRegistry::Get().Add(pattern);
  return pattern;
}

inline void WriteFile(const std::string& path, absl::string_view bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(out.good()) << path;
}

// A raw safetensors file: the 8-byte little-endian length `header_length` (default: the header's
// size), the header text, then `data`.
inline std::string RawSafetensors(absl::string_view header, absl::string_view data, int64_t header_length = -1) {
  const uint64_t n = header_length < 0 ? header.size() : static_cast<uint64_t>(header_length);
  std::string out;
  for (int i = 0; i < 8; ++i) out.push_back(static_cast<char>(n >> (8 * i)));
  out.append(header.data(), header.size());
  out.append(data.data(), data.size());
  return out;
}

}  // namespace blurr::loader_test
