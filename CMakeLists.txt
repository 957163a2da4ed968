cmake_minimum_required(VERSION 3.25)
project(blurr_serve LANGUAGES C CXX VERSION 0.1.0)

# BLURR serve: a GPU policy-inference service for VLA robot policies (pi0 first).
# See README.md; the product design lives in ../shared/docs/design.md.

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()

set(BLURR_ENABLE_CUDA AUTO CACHE STRING "Build the CUDA backend: AUTO (when nvcc is found), ON or OFF")
set_property(CACHE BLURR_ENABLE_CUDA PROPERTY STRINGS AUTO ON OFF)
option(BLURR_WERROR "Treat compiler warnings as errors" OFF)
option(BLURR_BUILD_TESTS "Build the test suite" ON)

list(APPEND CMAKE_MODULE_PATH ${CMAKE_CURRENT_SOURCE_DIR}/cmake)
include(BlurrWarnings)
include(BlurrCuda)

find_package(PkgConfig REQUIRED)
find_package(absl REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(OpenBLAS QUIET)
pkg_check_modules(SENTENCEPIECE REQUIRED IMPORTED_TARGET sentencepiece)
pkg_check_modules(OPENBLAS_PC REQUIRED IMPORTED_TARGET openblas)
pkg_check_modules(LIBPNG REQUIRED IMPORTED_TARGET libpng)
find_package(Threads REQUIRED)
find_package(GTest REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_package(prometheus-cpp CONFIG REQUIRED)
include(BlurrProto)

enable_testing()

add_subdirectory(proto)
add_subdirectory(engine)
add_subdirectory(tools)
add_subdirectory(benchmarks)
add_subdirectory(server)
add_subdirectory(client/cpp)
if(BLURR_BUILD_TESTS)
  add_subdirectory(tests)
endif()

message(STATUS "BLURR: CUDA backend ${BLURR_CUDA_STATUS}")
