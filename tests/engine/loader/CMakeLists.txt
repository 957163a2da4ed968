# Tests for engine/loader.
blurr_add_test(safetensors_test SOURCES safetensors_test.cc LIBS blurr_loader)
blurr_add_test(checkpoint_test SOURCES checkpoint_test.cc LIBS blurr_loader)
blurr_add_test(norm_stats_test SOURCES norm_stats_test.cc LIBS blurr_loader)
blurr_add_test(synthetic_test SOURCES synthetic_test.cc LIBS blurr_loader)
