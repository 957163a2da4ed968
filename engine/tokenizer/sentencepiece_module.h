// The C-style interface of libblurr_sentencepiece.so, the only binary linked to libsentencepiece.
//
// Why a separate module: Debian's libsentencepiece.so.0 (0.1.97) carries its own protobuf-lite
// 3.14 and exports all of its symbols. A process that also loads the system libprotobuf.so.32
// (every gRPC binary: blurr-server) gets one of the two copies' functions interposed on the other
// and crashes while registering descriptors at startup. The module is therefore opened with
// RTLD_LOCAL | RTLD_DEEPBIND (sentencepiece_shim.cc): sentencepiece resolves protobuf symbols to its
// own copy and its symbols never reach the global scope where libprotobuf looks. Only std types
// cross this boundary (one libstdc++ serves both sides).
#pragma once

#include <cstddef>
#include <string>
#include <vector>

namespace blurr::tokenizer_internal {

constexpr int kSentencePieceModuleAbi = 1;
constexpr char kSentencePieceModuleEntry[] = "blurr_sentencepiece_module";

// Codes use the absl::StatusCode numbering (as sentencepiece's own status does); 0 is OK.
struct SentencePieceModuleApi {
  int abi;
  void* (*create)();
  void (*destroy)(void* processor);
  int (*load_from_serialized_proto)(void* processor, const char* data, size_t size, std::string* message);
  int (*encode)(const void* processor, const char* data, size_t size, std::vector<int>* ids, std::string* message);
  int (*decode)(const void* processor, const std::vector<int>* ids, std::string* text, std::string* message);
  int (*piece_size)(const void* processor);
  int (*piece_to_id)(const void* processor, const std::string* piece);
  void (*id_to_piece)(const void* processor, int id, std::string* piece);
  int (*bos_id)(const void* processor);
  int (*eos_id)(const void* processor);
  int (*pad_id)(const void* processor);
  int (*unk_id)(const void* processor);
};

}  // namespace blurr::tokenizer_internal

// Exported by the module.
extern "C" const blurr::tokenizer_internal::SentencePieceModuleApi* blurr_sentencepiece_module();
