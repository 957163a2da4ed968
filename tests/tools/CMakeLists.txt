# Tests of the tools' libraries. blurr_image_io comes from tools/image_io.cmake.
if(TARGET blurr_image_io)
  blurr_add_test(image_io_test
    SOURCES image_io_test.cc
    LIBS blurr_image_io blurr_core PkgConfig::LIBPNG)
endif()
