# Tests of the tools' libraries. blurr_image_io comes from tools/image_io.cmake.
if(TARGET blurr_image_io)
  blurr_add_test(image_io_test
    SOURCES image_io_test.cc
    LIBS blurr_image_io blurr_core PkgConfig::LIBPNG)
endif()

# The command-line contract of the tools (exit codes, JSON output, real checkpoint round trip).
if(TARGET blurr-act AND TARGET blurr-make-checkpoint)
  add_test(NAME tools_cli_test
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/tools_cli_test.sh $<TARGET_FILE_DIR:blurr-act>)
  set_tests_properties(tools_cli_test PROPERTIES TIMEOUT 300)
endif()
