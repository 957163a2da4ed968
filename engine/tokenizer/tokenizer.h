// Tokenizer: SentencePiece text <-> ids, and the pi0 prompt format (spec section 5.1).
//
// Real pi0 checkpoints use PaliGemma's SentencePiece model (257,152 pieces; pad 0, eos 1, bos 2,
// "\n" = 108). Tests and demos use BLURR's own 1,024-piece model, built into the library
// (bundled_model.h), which keeps the same special ids and has "\n" as one piece too.
//
//   BLURR_ASSIGN_OR_RETURN(auto tokenizer, Tokenizer::FromBundledModel());
//   BLURR_ASSIGN_OR_RETURN(TokenizedPrompt prompt,
//                          TokenizePi0Prompt(*tokenizer, "put the spoon on the towel", 48));
//
// A Tokenizer is immutable once built; its const methods may be called from many threads.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace blurr {

namespace tokenizer_internal {
class SentencePieceShim;
}  // namespace tokenizer_internal

class Tokenizer {
 public:
  // Loads a serialized SentencePiece ModelProto (a .model file).
  static absl::StatusOr<std::unique_ptr<Tokenizer>> FromFile(absl::string_view path);
  static absl::StatusOr<std::unique_ptr<Tokenizer>> FromSerializedModel(absl::string_view bytes);
  // BLURR's own robot-instruction model, embedded in the library.
  static absl::StatusOr<std::unique_ptr<Tokenizer>> FromBundledModel();

  ~Tokenizer();
  Tokenizer(const Tokenizer&) = delete;
  Tokenizer& operator=(const Tokenizer&) = delete;

  // Encodes UTF-8 text into piece ids, without BOS or EOS. Invalid UTF-8 and NUL bytes are
  // InvalidArgument (SentencePiece would otherwise silently turn bad bytes into U+FFFD).
  absl::StatusOr<std::vector<int32_t>> Encode(absl::string_view text) const;
  // Decodes ids back into text; BOS/EOS/PAD decode to nothing. An id outside [0, vocab_size())
  // is InvalidArgument.
  absl::StatusOr<std::string> Decode(const std::vector<int32_t>& ids) const;
  // The piece of one id (e.g. "▁the", "<s>"); InvalidArgument outside [0, vocab_size()).
  absl::StatusOr<std::string> IdToPiece(int32_t id) const;

  int vocab_size() const { return vocab_size_; }
  // -1 when the model has no such piece.
  int32_t bos_id() const { return bos_id_; }
  int32_t eos_id() const { return eos_id_; }
  int32_t pad_id() const { return pad_id_; }
  int32_t unk_id() const { return unk_id_; }

 private:
  explicit Tokenizer(std::unique_ptr<tokenizer_internal::SentencePieceShim> spm);

  std::unique_ptr<tokenizer_internal::SentencePieceShim> spm_;
  int vocab_size_ = 0;
  int32_t bos_id_ = -1;
  int32_t eos_id_ = -1;
  int32_t pad_id_ = -1;
  int32_t unk_id_ = -1;
};

// The pi0 prompt, ready for the prefix: exactly max_len ids and mask entries.
struct TokenizedPrompt {
  std::vector<int32_t> ids;   // (max_len) [BOS, text..., "\n", 0, 0, ...]
  std::vector<uint8_t> mask;  // (max_len) 1 on real tokens, 0 on padding
  int num_valid = 0;          // number of mask-1 entries (a prefix of the sequence)
  bool truncated = false;     // the prompt had more than max_len tokens and was cut
};

// openpi's cleaning: Python str.strip() (Unicode whitespace at both ends), then every "_" and
// every "\n" becomes " ". No lower-casing. Expects valid UTF-8 (TokenizePi0Prompt checks).
std::string CleanPi0Prompt(absl::string_view text);

// openpi PaligemmaTokenizer.tokenize for pi0 (no state in the prompt):
//   tokens = [BOS] + Encode(CleanPi0Prompt(prompt)) + Encode("\n")   (the "\n" encoded on its own)
// then padded with id 0 / mask 0 up to max_len, or cut to max_len (truncated = true, mask all 1;
// the caller decides whether to warn: openpi logs a warning). Errors (InvalidArgument): prompt not
// valid UTF-8 or containing a NUL byte, prompt empty after cleaning ("instruction is empty"),
// max_len outside [1, 65536]. FailedPrecondition when the model has no BOS piece.
absl::StatusOr<TokenizedPrompt> TokenizePi0Prompt(const Tokenizer& tokenizer,
                                                  absl::string_view prompt, int max_len);

// Largest max_len TokenizePi0Prompt accepts (pi0 uses 48).
inline constexpr int kPi0PromptMaxLenLimit = 65536;

}  // namespace blurr
