# blurr_backend: the Backend interface (header + small shared helpers).
add_library(blurr_backend backend.cc op_checks.cc)
target_link_libraries(blurr_backend PUBLIC blurr_core)
# PIC: also linked into the CUDA backend module (cuda/CMakeLists.txt).
set_target_properties(blurr_backend PROPERTIES POSITION_INDEPENDENT_CODE ON)
blurr_target_warnings(blurr_backend)

add_subdirectory(cpu)
if(BLURR_HAVE_CUDA)
  add_subdirectory(cuda)
endif()

# blurr_backend_factory: CreateBackend(Device, DType) over every backend that was built. The CUDA
# backend is not linked in: it is the module libblurr_cuda_backend.so (cuda/CMakeLists.txt), opened
# at run time on the first CUDA request, so binaries linking the factory (blurr-server, the tools,
# the tests) are not linked to the CUDA libraries (cuda/cuda_backend_module.h says why).
add_library(blurr_backend_factory backend_factory.cc)
target_link_libraries(blurr_backend_factory PUBLIC blurr_backend PRIVATE blurr_backend_cpu)
if(TARGET blurr_cuda_backend_module)
  target_link_libraries(blurr_backend_factory PRIVATE ${CMAKE_DL_LIBS})
  add_dependencies(blurr_backend_factory blurr_cuda_backend_module)
  target_compile_definitions(blurr_backend_factory PRIVATE BLURR_HAVE_CUDA=1
    BLURR_CUDA_BACKEND_MODULE_PATH="$<TARGET_FILE:blurr_cuda_backend_module>")
endif()
blurr_target_warnings(blurr_backend_factory)
