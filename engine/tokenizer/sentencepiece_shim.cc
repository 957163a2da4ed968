// SentencePieceShim over libblurr_sentencepiece.so (sentencepiece_module.h says why sentencepiece
// lives in a module of its own). The module is found, in order, at $BLURR_SENTENCEPIECE_MODULE,
// next to the running executable, in ../lib (and ../lib/blurr) beside it, and at its build-tree
// path.
#include "engine/tokenizer/sentencepiece_shim.h"

#include <dlfcn.h>
#include <unistd.h>

#include <climits>
#include <cstdlib>

#include "engine/core/module_path.h"
#include "engine/tokenizer/sentencepiece_module.h"

#ifndef BLURR_SENTENCEPIECE_MODULE_NAME
#define BLURR_SENTENCEPIECE_MODULE_NAME "libblurr_sentencepiece.so"
#endif

namespace blurr::tokenizer_internal {
namespace {

#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
// Sanitizer runtimes refuse RTLD_DEEPBIND. Without it the module still loads in binaries that do
// not also load libprotobuf (the engine's tests and tools); a sanitized blurr-server cannot run.
constexpr int kDeepBind = 0;
#else
constexpr int kDeepBind = RTLD_DEEPBIND;
#endif

constexpr int kInternal = 13;     // absl::StatusCode::kInternal
constexpr int kUnavailable = 14;  // absl::StatusCode::kUnavailable

struct Module {
  const SentencePieceModuleApi* api = nullptr;
  std::string error;  // why it could not be loaded
};

const Module& LoadModule() {
  static const Module* module = [] {
    auto* m = new Module();
#ifdef BLURR_SENTENCEPIECE_MODULE_PATH
    const char* build_tree_path = BLURR_SENTENCEPIECE_MODULE_PATH;
#else
    const char* build_tree_path = nullptr;
#endif
    const std::vector<std::string> candidates =
        ModuleSearchPaths("BLURR_SENTENCEPIECE_MODULE", BLURR_SENTENCEPIECE_MODULE_NAME, build_tree_path);
    for (const std::string& path : candidates) {
      if (access(path.c_str(), R_OK) != 0) continue;
      void* handle = dlopen(path.c_str(), RTLD_NOW | RTLD_LOCAL | kDeepBind);
      if (handle == nullptr) {
        const char* why = dlerror();
        m->error = "cannot load " + path + ": " + (why != nullptr ? why : "unknown error");
        continue;
      }
      using Entry = const SentencePieceModuleApi* (*)();
      auto entry = reinterpret_cast<Entry>(dlsym(handle, kSentencePieceModuleEntry));
      const SentencePieceModuleApi* api = entry != nullptr ? entry() : nullptr;
      if (api == nullptr || api->abi != kSentencePieceModuleAbi) {
        m->error = path + " is not a matching " BLURR_SENTENCEPIECE_MODULE_NAME " (rebuild it with this binary)";
        continue;
      }
      m->api = api;
      m->error.clear();
      return m;
    }
    if (m->error.empty()) {
      std::string tried;
      for (const std::string& path : candidates) tried += (tried.empty() ? "" : ", ") + path;
      m->error = "the tokenizer module " BLURR_SENTENCEPIECE_MODULE_NAME " was not found (tried " + tried +
                 "; set BLURR_SENTENCEPIECE_MODULE to its path)";
    }
    return m;
  }();
  return *module;
}

ShimStatus Make(int code, std::string message) {
  ShimStatus s;
  s.code = code;
  if (code != 0) s.message = std::move(message);
  return s;
}

}  // namespace

SentencePieceShim::SentencePieceShim() : api_(LoadModule().api) {
  if (api_ != nullptr) processor_ = api_->create();
}

SentencePieceShim::~SentencePieceShim() {
  if (api_ != nullptr && processor_ != nullptr) api_->destroy(processor_);
}

ShimStatus SentencePieceShim::LoadFromSerializedProto(const char* data, size_t size) {
  if (api_ == nullptr) return Make(kUnavailable, LoadModule().error);
  std::string message;
  const int code = api_->load_from_serialized_proto(processor_, data, size, &message);
  return Make(code, std::move(message));
}

ShimStatus SentencePieceShim::Encode(const char* data, size_t size, std::vector<int>* ids) const {
  if (api_ == nullptr) return Make(kInternal, LoadModule().error);
  std::string message;
  const int code = api_->encode(processor_, data, size, ids, &message);
  return Make(code, std::move(message));
}

ShimStatus SentencePieceShim::Decode(const std::vector<int>& ids, std::string* text) const {
  if (api_ == nullptr) return Make(kInternal, LoadModule().error);
  std::string message;
  const int code = api_->decode(processor_, &ids, text, &message);
  return Make(code, std::move(message));
}

int SentencePieceShim::PieceSize() const { return api_ != nullptr ? api_->piece_size(processor_) : 0; }
int SentencePieceShim::PieceToId(const std::string& piece) const {
  return api_ != nullptr ? api_->piece_to_id(processor_, &piece) : 0;
}
std::string SentencePieceShim::IdToPiece(int id) const {
  std::string piece;
  if (api_ != nullptr) api_->id_to_piece(processor_, id, &piece);
  return piece;
}
int SentencePieceShim::bos_id() const { return api_ != nullptr ? api_->bos_id(processor_) : -1; }
int SentencePieceShim::eos_id() const { return api_ != nullptr ? api_->eos_id(processor_) : -1; }
int SentencePieceShim::pad_id() const { return api_ != nullptr ? api_->pad_id(processor_) : -1; }
int SentencePieceShim::unk_id() const { return api_ != nullptr ? api_->unk_id(processor_) : -1; }

}  // namespace blurr::tokenizer_internal
