// BLURR's own SentencePiece model (engine/tokenizer/data/blurr_robot_spm.model, trained by
// scripts/train-tokenizer on a generated robot-instruction corpus), compiled into the library so
// binaries and tests need no data files. Same special ids as PaliGemma: pad 0, eos 1, bos 2,
// unk 3; "\n" is a single piece (id 4 here, 108 in PaliGemma).
#pragma once

#include "absl/strings/string_view.h"

namespace blurr {

// The serialized ModelProto; the bytes live for the whole program.
absl::string_view BundledTokenizerModel();

// Number of pieces in the bundled model (the trainer's --vocab_size).
int BundledTokenizerVocabSize();

}  // namespace blurr
