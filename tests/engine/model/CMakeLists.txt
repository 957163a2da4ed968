blurr_add_test(flops_test SOURCES flops_test.cc LIBS blurr_model)
blurr_add_test(pi0_model_test SOURCES pi0_model_test.cc LIBS blurr_model blurr_backend_cpu blurr_loader)
