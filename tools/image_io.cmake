# blurr_image_io: PNG / PPM reading and writing for the tools (included from tools/CMakeLists.txt).
add_library(blurr_image_io ${CMAKE_CURRENT_LIST_DIR}/image_io.cc)
target_link_libraries(blurr_image_io PUBLIC blurr_core absl::status absl::statusor absl::strings
                                     PRIVATE PkgConfig::LIBPNG)
blurr_target_warnings(blurr_image_io)
