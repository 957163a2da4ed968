# blurr_tokenizer: SentencePiece tokenizer and the pi0 prompt format, with BLURR's own small
# robot-instruction model embedded (regenerate it with scripts/train-tokenizer).
set(_blurr_tok_model ${CMAKE_CURRENT_SOURCE_DIR}/data/blurr_robot_spm.model)
set(_blurr_tok_embedded ${CMAKE_CURRENT_BINARY_DIR}/bundled_model_data.cc)
add_custom_command(
  OUTPUT ${_blurr_tok_embedded}
  COMMAND ${CMAKE_COMMAND}
          -DINPUT=${_blurr_tok_model}
          -DOUTPUT=${_blurr_tok_embedded}
          -DNAMESPACE=blurr::tokenizer_internal
          -DSYMBOL=kBundledModelData
          -DSIZE_SYMBOL=kBundledModelSize
          -P ${CMAKE_CURRENT_SOURCE_DIR}/embed_file.cmake
  DEPENDS ${_blurr_tok_model} ${CMAKE_CURRENT_SOURCE_DIR}/embed_file.cmake
  COMMENT "Embedding tokenizer model data/blurr_robot_spm.model"
  VERBATIM)

add_library(blurr_tokenizer
  bundled_model.cc
  sentencepiece_shim.cc
  tokenizer.cc
  ${_blurr_tok_embedded}
)
target_link_libraries(blurr_tokenizer
  PUBLIC blurr_core absl::status absl::statusor absl::strings
  PRIVATE ${CMAKE_DL_LIBS})
blurr_target_warnings(blurr_tokenizer)

# libblurr_sentencepiece.so: sentencepiece behind a C-style table, opened by sentencepiece_shim.cc
# with RTLD_LOCAL | RTLD_DEEPBIND so the protobuf-lite copy inside Debian's libsentencepiece never
# meets the system libprotobuf (sentencepiece_module.h). Nothing else may link libsentencepiece.
add_library(blurr_sentencepiece MODULE sentencepiece_module.cc)
target_include_directories(blurr_sentencepiece PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_sentencepiece PRIVATE PkgConfig::SENTENCEPIECE)
set_target_properties(blurr_sentencepiece PROPERTIES CXX_VISIBILITY_PRESET hidden)
blurr_target_warnings(blurr_sentencepiece)
add_dependencies(blurr_tokenizer blurr_sentencepiece)
target_compile_definitions(blurr_tokenizer PRIVATE
  BLURR_SENTENCEPIECE_MODULE_PATH="$<TARGET_FILE:blurr_sentencepiece>")
