# blurr-dump: runs pi0 on fixed inputs and writes the intermediates an independent reference checks
# (tests/gpu/hf_reference_check.py). Included from tools/CMakeLists.txt.
add_executable(blurr-dump ${CMAKE_CURRENT_LIST_DIR}/blurr_dump.cc)
target_link_libraries(blurr-dump PRIVATE blurr_runtime blurr_model blurr_loader blurr_tokenizer blurr_backend_factory
                                         blurr_image_io blurr_cli blurr_inference_option_flags absl::flags absl::strings)
blurr_target_warnings(blurr-dump)
