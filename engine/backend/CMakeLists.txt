# blurr_backend: the Backend interface (header + small shared helpers).
add_library(blurr_backend backend.cc op_checks.cc)
target_link_libraries(blurr_backend PUBLIC blurr_core)
blurr_target_warnings(blurr_backend)

add_subdirectory(cpu)
if(BLURR_HAVE_CUDA)
  add_subdirectory(cuda)
endif()

# blurr_backend_factory: CreateBackend(Device, DType) over every backend that was built.
add_library(blurr_backend_factory backend_factory.cc)
target_link_libraries(blurr_backend_factory PUBLIC blurr_backend PRIVATE blurr_backend_cpu)
if(TARGET blurr_backend_cuda)
  target_link_libraries(blurr_backend_factory PRIVATE blurr_backend_cuda)
  target_compile_definitions(blurr_backend_factory PRIVATE BLURR_HAVE_CUDA=1)
endif()
blurr_target_warnings(blurr_backend_factory)
