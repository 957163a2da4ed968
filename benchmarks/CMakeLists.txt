# Benchmarks: blurr-bench (engine Act latency per option set, and the BLURR ablation table).
# A benchmark measures; the one test here only checks that blurr-bench builds, runs and prints JSON.
add_library(blurr_bench_timer act_timer.cc)
target_include_directories(blurr_bench_timer PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_bench_timer PUBLIC blurr_core absl::status absl::statusor absl::strings)
# CUDA-event timing when the CUDA runtime is there (host code only: no nvcc needed for this file).
if(TARGET CUDA::cudart)
  target_link_libraries(blurr_bench_timer PRIVATE CUDA::cudart)
  target_compile_definitions(blurr_bench_timer PRIVATE BLURR_BENCH_HAVE_CUDART=1)
endif()
blurr_target_warnings(blurr_bench_timer)

add_executable(blurr-bench blurr_bench.cc)
target_link_libraries(blurr-bench PRIVATE blurr_bench_timer blurr_runtime blurr_model blurr_loader blurr_tokenizer
                                          blurr_backend_factory blurr_image_io blurr_cli blurr_inference_option_flags absl::flags
                                          absl::str_format absl::strings nlohmann_json::nlohmann_json)
blurr_target_warnings(blurr-bench)

if(BLURR_BUILD_TESTS)
  # CI smoke: a few CPU Acts of pi0-tiny, preset rows and the ablation, whose JSON must parse.
  add_test(NAME blurr_bench_smoke_test
           COMMAND ${CMAKE_COMMAND} -DBENCH=$<TARGET_FILE:blurr-bench>
                   -P ${CMAKE_CURRENT_SOURCE_DIR}/bench_smoke_test.cmake)
  set_tests_properties(blurr_bench_smoke_test PROPERTIES TIMEOUT 300)
endif()

# blurr-opbench: each op shape of one Act timed alone, against its roofline floor.
add_executable(blurr-opbench op_bench.cc)
target_link_libraries(blurr-opbench PRIVATE blurr_model blurr_backend_factory blurr_cli absl::flags absl::str_format
                                            absl::strings nlohmann_json::nlohmann_json)
blurr_target_warnings(blurr-opbench)
if(BLURR_BUILD_TESTS)
  # CI smoke: every case runs on the CPU reference at pi0-tiny shapes and the JSON is written.
  add_test(NAME blurr_opbench_smoke_test
           COMMAND ${CMAKE_COMMAND} -DOPBENCH=$<TARGET_FILE:blurr-opbench>
                   -P ${CMAKE_CURRENT_SOURCE_DIR}/opbench_smoke_test.cmake)
  set_tests_properties(blurr_opbench_smoke_test PROPERTIES TIMEOUT 300)
endif()

# ncu_kernel_table.py (gpu-check's ncu-act step: an Act's kernel time by kernel): its parser and table
# checked on a built-in sample (standard library only, any python3).
if(BLURR_BUILD_TESTS)
  find_package(Python3 COMPONENTS Interpreter)
  if(Python3_Interpreter_FOUND)
    add_test(NAME ncu_kernel_table_self_test
             COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/ncu_kernel_table.py --self-test)
  endif()
endif()

# blurr-launch-bench: the cost of one kernel launch inside a CUDA graph (CUDA builds only; run by
# scripts/gpu-check on the GPU machine).
if(BLURR_HAVE_CUDA)
  add_library(blurr_launch_kernels STATIC launch_kernels.cu)
  target_include_directories(blurr_launch_kernels PUBLIC ${PROJECT_SOURCE_DIR})
  target_link_libraries(blurr_launch_kernels PUBLIC CUDA::cudart)
  set_target_properties(blurr_launch_kernels PROPERTIES CUDA_STANDARD 17 CUDA_STANDARD_REQUIRED ON)
  add_executable(blurr-launch-bench launch_bench.cc)
  target_link_libraries(blurr-launch-bench PRIVATE blurr_launch_kernels blurr_backend_cuda blurr_cli absl::flags absl::status
                                                   absl::statusor absl::strings nlohmann_json::nlohmann_json)
  blurr_target_warnings(blurr-launch-bench)
endif()
