# blurr_cli: flag parsing shared by the tools and the server (exit code 2 on bad arguments).
add_library(blurr_cli ${CMAKE_CURRENT_LIST_DIR}/cli_flags.cc)
target_include_directories(blurr_cli PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_cli PUBLIC absl::flags absl::flags_reflection absl::strings)
blurr_target_warnings(blurr_cli)

add_executable(blurr-act ${CMAKE_CURRENT_LIST_DIR}/blurr_act.cc)
target_link_libraries(blurr-act PRIVATE blurr_runtime blurr_image_io blurr_cli blurr_inference_option_flags absl::flags nlohmann_json::nlohmann_json)
blurr_target_warnings(blurr-act)
