# ctest -R blurr_bench_smoke_test: runs blurr-bench on the CPU for pi0-tiny (a few Acts) and checks
# that its --json output parses and has the rows asked for. No timing is checked.
#   cmake -DBENCH=/path/to/blurr-bench -P bench_smoke_test.cmake
if(NOT BENCH)
  message(FATAL_ERROR "pass -DBENCH=<path of blurr-bench>")
endif()

function(run_bench expected_rows)
  execute_process(COMMAND ${BENCH} --synthetic pi0-tiny --device cpu --acts 3 --warmup 1 --json ${ARGN}
                  OUTPUT_VARIABLE out ERROR_VARIABLE err RESULT_VARIABLE rc)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "blurr-bench ${ARGN} exited ${rc}:\n${err}")
  endif()
  string(JSON rows ERROR_VARIABLE json_error LENGTH "${out}" rows)
  if(json_error)
    message(FATAL_ERROR "blurr-bench ${ARGN}: output is not the expected JSON (${json_error}):\n${out}")
  endif()
  if(NOT rows EQUAL expected_rows)
    message(FATAL_ERROR "blurr-bench ${ARGN}: ${rows} rows, expected ${expected_rows}")
  endif()
  math(EXPR last "${rows} - 1")
  foreach(i RANGE ${last})
    string(JSON acts GET "${out}" rows ${i} acts)
    string(JSON median GET "${out}" rows ${i} latency_ms median)
    string(JSON gflop GET "${out}" rows ${i} gflop)
    if(NOT acts EQUAL 3 OR median LESS_EQUAL 0 OR gflop LESS_EQUAL 0)
      message(FATAL_ERROR "blurr-bench ${ARGN}: row ${i} has acts=${acts} median=${median} gflop=${gflop}")
    endif()
  endforeach()
  message(STATUS "blurr-bench ${ARGN}: ${rows} rows OK")
endfunction()

run_bench(1)
run_bench(4 --preset pi0,blurr --cameras 1,2)
run_bench(9 --ablation)
# A bad flag exits with 2.
execute_process(COMMAND ${BENCH} --synthetic pi0-tiny --device cpu --no_such_flag
                OUTPUT_QUIET ERROR_QUIET RESULT_VARIABLE rc)
if(NOT rc EQUAL 2)
  message(FATAL_ERROR "blurr-bench with an unknown flag exited ${rc}, expected 2")
endif()
