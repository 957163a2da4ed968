# Command-line tools. Each snippet defines one tool or library.
include(${CMAKE_CURRENT_SOURCE_DIR}/image_io.cmake OPTIONAL)
include(${CMAKE_CURRENT_SOURCE_DIR}/make_checkpoint.cmake OPTIONAL)
include(${CMAKE_CURRENT_SOURCE_DIR}/inference_option_flags.cmake OPTIONAL)
include(${CMAKE_CURRENT_SOURCE_DIR}/act.cmake OPTIONAL)
include(${CMAKE_CURRENT_SOURCE_DIR}/dump.cmake OPTIONAL)
