include(GoogleTest)

# blurr_add_test(<name> SOURCES <files...> LIBS <targets...>): one GoogleTest executable,
# registered with ctest test by test. Tests find checked-in data through BLURR_SOURCE_DIR.
function(blurr_add_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main GTest::gmock Threads::Threads)
  target_compile_definitions(${name} PRIVATE BLURR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  blurr_target_warnings(${name})
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600)
endfunction()

add_subdirectory(engine)
add_subdirectory(tools)
add_subdirectory(client)
add_subdirectory(gpu)
add_subdirectory(server)
add_subdirectory(deploy)
