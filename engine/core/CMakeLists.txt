add_library(blurr_core
  dtype.cc
  logging.cc
  random.cc
  tensor.cc
)
target_include_directories(blurr_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_core PUBLIC absl::status absl::statusor absl::strings absl::inlined_vector)
blurr_target_warnings(blurr_core)
