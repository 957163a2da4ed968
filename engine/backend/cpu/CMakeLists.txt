# blurr_backend_cpu: the FP32 reference backend (OpenBLAS sgemm, plain loops elsewhere).
add_library(blurr_backend_cpu
  cpu_backend.cc
  cpu_kernels.cc
)
target_link_libraries(blurr_backend_cpu
  PUBLIC blurr_backend
  PRIVATE PkgConfig::OPENBLAS_PC Threads::Threads absl::strings absl::status absl::statusor)
blurr_target_warnings(blurr_backend_cpu)
# The attention loops are written with independent partial sums so they vectorize; GCC does so
# only at -O3 (about 3x faster). No -ffast-math: the results are the same bits as at -O2.
set_source_files_properties(cpu_kernels.cc PROPERTIES COMPILE_OPTIONS "$<$<NOT:$<CONFIG:Debug>>:-O3>")
