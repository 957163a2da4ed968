#include "engine/core/module_path.h"

#include <unistd.h>

#include <climits>
#include <cstdlib>

namespace blurr {
namespace {

std::string ExecutableDir() {
  char buf[PATH_MAX];
  const ssize_t n = readlink("/proc/self/exe", buf, sizeof(buf) - 1);
  if (n <= 0) return "";
  std::string path(buf, static_cast<size_t>(n));
  const size_t slash = path.rfind('/');
  return slash == std::string::npos ? "" : path.substr(0, slash);
}

}  // namespace

std::vector<std::string> ModuleSearchPaths(const char* env_var, const std::string& file_name,
                                           const char* build_tree_path) {
  std::vector<std::string> paths;
  if (const char* env = std::getenv(env_var); env != nullptr && *env != '\0') {
    paths.emplace_back(env);
    return paths;
  }
  const std::string dir = ExecutableDir();
  if (!dir.empty()) {
    for (const char* sub : {"/", "/../lib/", "/../lib/blurr/"}) paths.push_back(dir + sub + file_name);
  }
  if (build_tree_path != nullptr) paths.emplace_back(build_tree_path);
  return paths;
}

}  // namespace blurr
