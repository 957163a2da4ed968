# GPU tests: the CUDA backend against the CPU reference backend. Built whenever the CUDA backend is
# (CI compiles them without a GPU; each test skips cleanly when no CUDA device is present).
if(TARGET blurr_backend_cuda)
  blurr_add_test(cuda_backend_test
    SOURCES cuda_backend_test.cc
    LIBS blurr_backend_cuda blurr_backend_cpu CUDA::cudart absl::strings)
  blurr_add_test(cuda_attention_test
    SOURCES cuda_attention_test.cc
    LIBS blurr_backend_cuda blurr_backend_cpu CUDA::cudart absl::strings)
  blurr_add_test(cuda_decoder_layer_test
    SOURCES cuda_decoder_layer_test.cc
    LIBS blurr_backend_cuda blurr_backend_cpu CUDA::cudart absl::strings)
  blurr_add_test(pi0_cuda_act_test
    SOURCES pi0_cuda_act_test.cc
    LIBS blurr_backend_cuda blurr_backend_cpu blurr_model blurr_loader CUDA::cudart absl::strings)
endif()
