blurr_add_test(engine_test SOURCES engine_test.cc LIBS blurr_runtime)
