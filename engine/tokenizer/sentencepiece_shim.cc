// The only translation unit that includes <sentencepiece_processor.h>; see sentencepiece_shim.h
// for why no Abseil header may appear here.
#include "engine/tokenizer/sentencepiece_shim.h"

#include <sentencepiece_processor.h>

namespace blurr::tokenizer_internal {
namespace {

ShimStatus FromSpm(const sentencepiece::util::Status& status) {
  ShimStatus out;
  out.code = static_cast<int>(status.code());
  if (!status.ok()) out.message = status.message();
  return out;
}

}  // namespace

SentencePieceShim::SentencePieceShim()
    : processor_(std::make_unique<sentencepiece::SentencePieceProcessor>()) {}

SentencePieceShim::~SentencePieceShim() = default;

ShimStatus SentencePieceShim::LoadFromSerializedProto(const char* data, size_t size) {
  return FromSpm(processor_->LoadFromSerializedProto(std::string_view(data, size)));
}

ShimStatus SentencePieceShim::Encode(const char* data, size_t size, std::vector<int>* ids) const {
  return FromSpm(processor_->Encode(std::string_view(data, size), ids));
}

ShimStatus SentencePieceShim::Decode(const std::vector<int>& ids, std::string* text) const {
  return FromSpm(processor_->Decode(ids, text));
}

int SentencePieceShim::PieceSize() const { return processor_->GetPieceSize(); }
int SentencePieceShim::PieceToId(const std::string& piece) const {
  return processor_->PieceToId(piece);
}
std::string SentencePieceShim::IdToPiece(int id) const { return processor_->IdToPiece(id); }
int SentencePieceShim::bos_id() const { return processor_->bos_id(); }
int SentencePieceShim::eos_id() const { return processor_->eos_id(); }
int SentencePieceShim::pad_id() const { return processor_->pad_id(); }
int SentencePieceShim::unk_id() const { return processor_->unk_id(); }

}  // namespace blurr::tokenizer_internal
