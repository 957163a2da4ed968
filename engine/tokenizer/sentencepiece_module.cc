// libblurr_sentencepiece.so: the only translation unit that includes <sentencepiece_processor.h>
// (see sentencepiece_module.h for why it is a module, and sentencepiece_shim.h for why no Abseil
// header may appear here).
#include "engine/tokenizer/sentencepiece_module.h"

#include <sentencepiece_processor.h>

namespace blurr::tokenizer_internal {
namespace {

using sentencepiece::SentencePieceProcessor;

const SentencePieceProcessor* P(const void* p) { return static_cast<const SentencePieceProcessor*>(p); }
SentencePieceProcessor* P(void* p) { return static_cast<SentencePieceProcessor*>(p); }

int Report(const sentencepiece::util::Status& status, std::string* message) {
  if (!status.ok()) *message = status.message();
  return static_cast<int>(status.code());
}

const SentencePieceModuleApi kApi = {
    kSentencePieceModuleAbi,
    []() -> void* { return new SentencePieceProcessor(); },
    [](void* p) { delete P(p); },
    [](void* p, const char* data, size_t size, std::string* message) {
      return Report(P(p)->LoadFromSerializedProto(std::string_view(data, size)), message);
    },
    [](const void* p, const char* data, size_t size, std::vector<int>* ids, std::string* message) {
      return Report(P(p)->Encode(std::string_view(data, size), ids), message);
    },
    [](const void* p, const std::vector<int>* ids, std::string* text, std::string* message) {
      return Report(P(p)->Decode(*ids, text), message);
    },
    [](const void* p) { return P(p)->GetPieceSize(); },
    [](const void* p, const std::string* piece) { return P(p)->PieceToId(*piece); },
    [](const void* p, int id, std::string* piece) { *piece = P(p)->IdToPiece(id); },
    [](const void* p) { return P(p)->bos_id(); },
    [](const void* p) { return P(p)->eos_id(); },
    [](const void* p) { return P(p)->pad_id(); },
    [](const void* p) { return P(p)->unk_id(); },
};

}  // namespace
}  // namespace blurr::tokenizer_internal

extern "C" __attribute__((visibility("default"))) const blurr::tokenizer_internal::SentencePieceModuleApi*
blurr_sentencepiece_module() {
  return &blurr::tokenizer_internal::kApi;
}
