// Where BLURR looks for the shared modules it opens at run time (libblurr_sentencepiece.so,
// libblurr_cuda_backend.so). Std types only: the tokenizer shim includes it without Abseil.
#pragma once

#include <string>
#include <vector>

namespace blurr {

// The paths to try for module `file_name`, in order: $`env_var` alone when it is set and non-empty;
// otherwise next to the running executable, in ../lib and ../lib/blurr beside it, then
// `build_tree_path` (the module's path in the build tree; may be null).
std::vector<std::string> ModuleSearchPaths(const char* env_var, const std::string& file_name,
                                           const char* build_tree_path);

}  // namespace blurr
