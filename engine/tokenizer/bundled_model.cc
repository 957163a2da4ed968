#include "engine/tokenizer/bundled_model.h"

#include <cstddef>

namespace blurr {
namespace tokenizer_internal {
// Defined in the source generated from data/blurr_robot_spm.model by embed_file.cmake.
extern const unsigned char kBundledModelData[];
extern const std::size_t kBundledModelSize;
}  // namespace tokenizer_internal

absl::string_view BundledTokenizerModel() {
  return absl::string_view(reinterpret_cast<const char*>(tokenizer_internal::kBundledModelData),
                           tokenizer_internal::kBundledModelSize);
}

// Must match --vocab_size in scripts/train-tokenizer; tokenizer_test checks it against the model.
int BundledTokenizerVocabSize() { return 1024; }

}  // namespace blurr
