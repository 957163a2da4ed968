# Decides whether the CUDA backend is built.
#   BLURR_ENABLE_CUDA=AUTO: on when nvcc is found, otherwise a CPU-only build that says so.
#   BLURR_ENABLE_CUDA=ON:   nvcc must be found; configuring fails otherwise.
#   BLURR_ENABLE_CUDA=OFF:  CPU-only.
# Sets BLURR_HAVE_CUDA (bool) and BLURR_CUDA_STATUS (a sentence for the configure log).
# By default device code is compiled for sm_90a only (H100/H200); override CMAKE_CUDA_ARCHITECTURES.
set(BLURR_HAVE_CUDA OFF)
string(TOUPPER "${BLURR_ENABLE_CUDA}" _blurr_cuda_mode)
if(NOT _blurr_cuda_mode STREQUAL "OFF")
  if(NOT CMAKE_CUDA_COMPILER)
    find_program(_blurr_nvcc nvcc HINTS /usr/local/cuda/bin ENV CUDA_HOME PATH_SUFFIXES bin)
    if(_blurr_nvcc)
      set(CMAKE_CUDA_COMPILER ${_blurr_nvcc})
    endif()
  endif()
  if(CMAKE_CUDA_COMPILER)
    if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
      set(CMAKE_CUDA_ARCHITECTURES 90a)
    endif()
    # The backend links CUDA::cudart (shared); without this CMake also adds -lcudart_static to
    # every link of CUDA objects, two runtimes on one link line.
    if(NOT DEFINED CMAKE_CUDA_RUNTIME_LIBRARY)
      set(CMAKE_CUDA_RUNTIME_LIBRARY Shared)
    endif()
    enable_language(CUDA)
    find_package(CUDAToolkit REQUIRED)
    set(BLURR_HAVE_CUDA ON)
  elseif(_blurr_cuda_mode STREQUAL "ON")
    message(FATAL_ERROR "BLURR_ENABLE_CUDA=ON but nvcc was not found (set CUDA_HOME or CMAKE_CUDA_COMPILER)")
  endif()
endif()
if(BLURR_HAVE_CUDA)
  set(BLURR_CUDA_STATUS "enabled (nvcc ${CMAKE_CUDA_COMPILER_VERSION}, architectures ${CMAKE_CUDA_ARCHITECTURES})")
else()
  set(BLURR_CUDA_STATUS "disabled: CPU-only build (BLURR_ENABLE_CUDA=${BLURR_ENABLE_CUDA})")
endif()
