# blurr_inference_option_flags: the inference-option flags (--steps, --precision, ...) applied over
# a preset, shared by blurr-act, blurr-bench and blurr-dump. Included from tools/CMakeLists.txt.
add_library(blurr_inference_option_flags ${CMAKE_CURRENT_LIST_DIR}/inference_option_flags.cc)
target_include_directories(blurr_inference_option_flags PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_inference_option_flags PUBLIC blurr_model absl::status)
blurr_target_warnings(blurr_inference_option_flags)
