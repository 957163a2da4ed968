// A thin wall around sentencepiece::SentencePieceProcessor, private to engine/tokenizer.
//
// Why it exists: <sentencepiece_processor.h> (0.1.97) declares `namespace absl { using
// std::string_view; }`, which collides with Abseil's own absl::string_view (Debian builds Abseil
// with ABSL_OPTION_USE_STD_STRING_VIEW=0, so it is a class). No translation unit can include both,
// so sentencepiece is confined to sentencepiece_module.cc, and this header speaks only std types.
// That file is built as a module of its own, libblurr_sentencepiece.so, loaded at run time
// (sentencepiece_module.h says why); a missing module fails LoadFromSerializedProto with a message.
#pragma once

#include <cstddef>
#include <memory>
#include <string>
#include <vector>

namespace blurr::tokenizer_internal {

struct SentencePieceModuleApi;

// Mirrors sentencepiece::util::Status: `code` uses the absl::StatusCode numbering (as
// sentencepiece's does); 0 means OK.
struct ShimStatus {
  int code = 0;
  std::string message;
  bool ok() const { return code == 0; }
};

class SentencePieceShim {
 public:
  SentencePieceShim();
  ~SentencePieceShim();
  SentencePieceShim(const SentencePieceShim&) = delete;
  SentencePieceShim& operator=(const SentencePieceShim&) = delete;

  // Parses a serialized ModelProto.
  ShimStatus LoadFromSerializedProto(const char* data, size_t size);

  // Encodes `size` bytes of UTF-8 (no BOS/EOS) into piece ids.
  ShimStatus Encode(const char* data, size_t size, std::vector<int>* ids) const;
  // Decodes ids (each in [0, PieceSize())) back into text; control pieces decode to nothing.
  ShimStatus Decode(const std::vector<int>& ids, std::string* text) const;

  int PieceSize() const;
  // The id of `piece`, or the unknown id when the vocabulary does not have it.
  int PieceToId(const std::string& piece) const;
  std::string IdToPiece(int id) const;
  int bos_id() const;
  int eos_id() const;
  int pad_id() const;
  int unk_id() const;

 private:
  const SentencePieceModuleApi* api_ = nullptr;  // null when the module could not be loaded
  void* processor_ = nullptr;                    // a sentencepiece::SentencePieceProcessor
};

}  // namespace blurr::tokenizer_internal
