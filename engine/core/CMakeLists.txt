add_library(blurr_core
  dtype.cc
  logging.cc
  module_path.cc
  random.cc
  tensor.cc
)
target_include_directories(blurr_core PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_core PUBLIC absl::status absl::statusor absl::strings absl::inlined_vector)
# PIC: also linked into the CUDA backend module (engine/backend/cuda/CMakeLists.txt).
set_target_properties(blurr_core PROPERTIES POSITION_INDEPENDENT_CODE ON)
blurr_target_warnings(blurr_core)
