# Tests for engine/core.
blurr_add_test(core_dtype_test SOURCES dtype_test.cc LIBS blurr_core)
blurr_add_test(core_tensor_test SOURCES tensor_test.cc LIBS blurr_core)
blurr_add_test(core_random_test SOURCES random_test.cc LIBS blurr_core)
blurr_add_test(core_status_test SOURCES status_test.cc LIBS blurr_core)
