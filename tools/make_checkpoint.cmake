# blurr-make-checkpoint: writes a synthetic pi0 checkpoint (engine/loader/checkpoint_writer.h).
# Included from tools/CMakeLists.txt.
add_executable(blurr-make-checkpoint ${CMAKE_CURRENT_LIST_DIR}/blurr_make_checkpoint.cc)
target_link_libraries(blurr-make-checkpoint PRIVATE blurr_loader absl::flags absl::flags_parse absl::flags_reflection)
if(TARGET blurr_tokenizer AND EXISTS ${PROJECT_SOURCE_DIR}/engine/tokenizer/bundled_model.h)
  target_link_libraries(blurr-make-checkpoint PRIVATE blurr_tokenizer)
  target_compile_definitions(blurr-make-checkpoint PRIVATE BLURR_HAVE_BUNDLED_TOKENIZER=1)
endif()
blurr_target_warnings(blurr-make-checkpoint)
