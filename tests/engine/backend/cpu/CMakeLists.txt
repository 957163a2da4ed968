# Tests of the CPU reference backend: every op against a double-precision loop in the test.
blurr_add_test(cpu_backend_test
  SOURCES cpu_backend_test.cc
  LIBS blurr_backend_cpu)
