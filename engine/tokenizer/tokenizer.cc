#include "engine/tokenizer/tokenizer.h"

#include <fstream>
#include <iterator>
#include <utility>

#include "absl/strings/str_cat.h"
#include "engine/core/status.h"
#include "engine/tokenizer/bundled_model.h"
#include "engine/tokenizer/sentencepiece_shim.h"

namespace blurr {
namespace {

using tokenizer_internal::SentencePieceShim;
using tokenizer_internal::ShimStatus;

absl::Status ToAbsl(const ShimStatus& status, absl::string_view context) {
  if (status.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.code),
                      absl::StrCat(context, ": ", status.message));
}

// Decodes one UTF-8 code point at text[pos]. Returns its length in bytes (1-4) and sets *cp, or
// 0 when the bytes there are not well-formed UTF-8 (overlong forms, surrogates and code points
// above U+10FFFF are all rejected, as Python's strict decoder does).
size_t DecodeUtf8(absl::string_view text, size_t pos, char32_t* cp) {
  const auto byte = [&](size_t i) { return static_cast<unsigned char>(text[i]); };
  const unsigned char b0 = byte(pos);
  const size_t left = text.size() - pos;
  const auto cont = [&](size_t i) { return (byte(pos + i) & 0xC0) == 0x80; };
  if (b0 < 0x80) {
    *cp = b0;
    return 1;
  }
  if (b0 >= 0xC2 && b0 <= 0xDF) {
    if (left < 2 || !cont(1)) return 0;
    *cp = (char32_t{b0} & 0x1F) << 6 | (byte(pos + 1) & 0x3F);
    return 2;
  }
  if (b0 >= 0xE0 && b0 <= 0xEF) {
    if (left < 3 || !cont(1) || !cont(2)) return 0;
    const char32_t c = (char32_t{b0} & 0x0F) << 12 | (char32_t{byte(pos + 1)} & 0x3F) << 6 |
                       (byte(pos + 2) & 0x3F);
    if (c < 0x800 || (c >= 0xD800 && c <= 0xDFFF)) return 0;
    *cp = c;
    return 3;
  }
  if (b0 >= 0xF0 && b0 <= 0xF4) {
    if (left < 4 || !cont(1) || !cont(2) || !cont(3)) return 0;
    const char32_t c = (char32_t{b0} & 0x07) << 18 | (char32_t{byte(pos + 1)} & 0x3F) << 12 |
                       (char32_t{byte(pos + 2)} & 0x3F) << 6 | (byte(pos + 3) & 0x3F);
    if (c < 0x10000 || c > 0x10FFFF) return 0;
    *cp = c;
    return 4;
  }
  return 0;
}

// OK when `text` is well-formed UTF-8 without NUL bytes; `what` names it in the error.
absl::Status CheckText(absl::string_view text, absl::string_view what) {
  size_t pos = 0;
  while (pos < text.size()) {
    char32_t cp = 0;
    const size_t n = DecodeUtf8(text, pos, &cp);
    if (n == 0) {
      return absl::InvalidArgumentError(
          absl::StrCat(what, " is not valid UTF-8 (bad byte at offset ", pos, ")"));
    }
    if (cp == 0) {
      return absl::InvalidArgumentError(absl::StrCat(what, " contains a NUL byte at offset ", pos));
    }
    pos += n;
  }
  return absl::OkStatus();
}

// Python's str.isspace(): bidirectional class WS, B or S, or general category Zs.
bool IsPythonSpace(char32_t c) {
  return (c >= 0x09 && c <= 0x0D) || (c >= 0x1C && c <= 0x20) || c == 0x85 || c == 0xA0 ||
         c == 0x1680 || (c >= 0x2000 && c <= 0x200A) || c == 0x2028 || c == 0x2029 || c == 0x202F ||
         c == 0x205F || c == 0x3000;
}

}  // namespace

Tokenizer::Tokenizer(std::unique_ptr<SentencePieceShim> spm) : spm_(std::move(spm)) {
  vocab_size_ = spm_->PieceSize();
  bos_id_ = spm_->bos_id();
  eos_id_ = spm_->eos_id();
  pad_id_ = spm_->pad_id();
  unk_id_ = spm_->unk_id();
}

Tokenizer::~Tokenizer() = default;

absl::StatusOr<std::unique_ptr<Tokenizer>> Tokenizer::FromFile(absl::string_view path) {
  const std::string path_str(path);
  std::ifstream in(path_str, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("tokenizer model not found: ", path));
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) return absl::DataLossError(absl::StrCat("failed reading tokenizer model ", path));
  auto tokenizer = FromSerializedModel(bytes);
  if (!tokenizer.ok()) {
    return absl::Status(tokenizer.status().code(),
                        absl::StrCat(path, ": ", tokenizer.status().message()));
  }
  return tokenizer;
}

absl::StatusOr<std::unique_ptr<Tokenizer>> Tokenizer::FromSerializedModel(absl::string_view bytes) {
  if (bytes.empty()) return absl::InvalidArgumentError("tokenizer model is empty");
  auto spm = std::make_unique<SentencePieceShim>();
  const ShimStatus status = spm->LoadFromSerializedProto(bytes.data(), bytes.size());
  if (!status.ok()) {
    // sentencepiece reports a proto that does not parse as INTERNAL; it is bad input to us.
    return absl::InvalidArgumentError(
        absl::StrCat("not a valid SentencePiece model: ", status.message));
  }
  if (spm->PieceSize() <= 0) return absl::InvalidArgumentError("tokenizer model has no pieces");
  return std::unique_ptr<Tokenizer>(new Tokenizer(std::move(spm)));
}

absl::StatusOr<std::unique_ptr<Tokenizer>> Tokenizer::FromBundledModel() {
  return FromSerializedModel(BundledTokenizerModel());
}

absl::StatusOr<std::vector<int32_t>> Tokenizer::Encode(absl::string_view text) const {
  BLURR_RETURN_IF_ERROR(CheckText(text, "text"));
  std::vector<int> ids;
  BLURR_RETURN_IF_ERROR(ToAbsl(spm_->Encode(text.data(), text.size(), &ids), "encode"));
  return std::vector<int32_t>(ids.begin(), ids.end());
}

absl::StatusOr<std::string> Tokenizer::Decode(const std::vector<int32_t>& ids) const {
  std::vector<int> spm_ids;
  spm_ids.reserve(ids.size());
  for (size_t i = 0; i < ids.size(); ++i) {
    if (ids[i] < 0 || ids[i] >= vocab_size_) {
      return absl::InvalidArgumentError(absl::StrCat("token id ", ids[i], " at position ", i,
                                                     " is outside the vocabulary [0, ", vocab_size_,
                                                     ")"));
    }
    spm_ids.push_back(ids[i]);
  }
  std::string text;
  BLURR_RETURN_IF_ERROR(ToAbsl(spm_->Decode(spm_ids, &text), "decode"));
  return text;
}

absl::StatusOr<std::string> Tokenizer::IdToPiece(int32_t id) const {
  if (id < 0 || id >= vocab_size_) {
    return absl::InvalidArgumentError(
        absl::StrCat("token id ", id, " is outside the vocabulary [0, ", vocab_size_, ")"));
  }
  return spm_->IdToPiece(id);
}

std::string CleanPi0Prompt(absl::string_view text) {
  // strip(): find the first and one-past-last code points that are not whitespace. Bytes that
  // are not valid UTF-8 count as non-whitespace, so this never fails.
  size_t begin = text.size();
  size_t end = 0;
  size_t pos = 0;
  while (pos < text.size()) {
    char32_t cp = 0;
    size_t n = DecodeUtf8(text, pos, &cp);
    const bool space = n != 0 && IsPythonSpace(cp);
    if (n == 0) n = 1;
    if (!space) {
      if (begin == text.size()) begin = pos;
      end = pos + n;
    }
    pos += n;
  }
  std::string out;
  if (begin >= end) return out;
  out.reserve(end - begin);
  for (size_t i = begin; i < end; ++i) {
    const char c = text[i];
    out.push_back(c == '_' || c == '\n' ? ' ' : c);
  }
  return out;
}

absl::StatusOr<TokenizedPrompt> TokenizePi0Prompt(const Tokenizer& tokenizer,
                                                  absl::string_view prompt, int max_len) {
  if (max_len < 1 || max_len > kPi0PromptMaxLenLimit) {
    return absl::InvalidArgumentError(
        absl::StrCat("prompt max_len must be in [1, ", kPi0PromptMaxLenLimit, "], got ", max_len));
  }
  BLURR_RETURN_IF_ERROR(CheckText(prompt, "instruction"));
  if (tokenizer.bos_id() < 0) {
    return absl::FailedPreconditionError("tokenizer model has no BOS piece");
  }
  const std::string cleaned = CleanPi0Prompt(prompt);
  if (cleaned.empty()) return absl::InvalidArgumentError("instruction is empty");

  BLURR_ASSIGN_OR_RETURN(std::vector<int32_t> text_ids, tokenizer.Encode(cleaned));
  // The "\n" that starts the answer is encoded on its own, as openpi does.
  BLURR_ASSIGN_OR_RETURN(std::vector<int32_t> newline_ids, tokenizer.Encode("\n"));

  std::vector<int32_t> tokens;
  tokens.reserve(1 + text_ids.size() + newline_ids.size());
  tokens.push_back(tokenizer.bos_id());
  tokens.insert(tokens.end(), text_ids.begin(), text_ids.end());
  tokens.insert(tokens.end(), newline_ids.begin(), newline_ids.end());

  TokenizedPrompt out;
  out.truncated = tokens.size() > static_cast<size_t>(max_len);
  out.num_valid = out.truncated ? max_len : static_cast<int>(tokens.size());
  // openpi pads with the literal id 0 (PaliGemma's <pad>), whatever the model's pad piece.
  out.ids.assign(static_cast<size_t>(max_len), 0);
  out.mask.assign(static_cast<size_t>(max_len), 0);
  for (int i = 0; i < out.num_valid; ++i) {
    out.ids[i] = tokens[i];
    out.mask[i] = 1;
  }
  return out;
}

}  // namespace blurr
