blurr_add_test(engine_test SOURCES engine_test.cc LIBS blurr_runtime)
blurr_add_test(episode_store_test SOURCES episode_store_test.cc LIBS blurr_runtime)
blurr_add_test(scheduler_test SOURCES scheduler_test.cc LIBS blurr_runtime)
blurr_add_test(device_set_test SOURCES device_set_test.cc LIBS blurr_runtime)
