# blurr_server: the gRPC adapter (service, validation, options and status mapping, metrics);
# blurr-server: the executable.
execute_process(COMMAND git describe --always --dirty --abbrev=12
                WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
                OUTPUT_VARIABLE BLURR_GIT_REVISION OUTPUT_STRIP_TRAILING_WHITESPACE
                ERROR_QUIET RESULT_VARIABLE blurr_git_result)
if(NOT blurr_git_result EQUAL 0 OR BLURR_GIT_REVISION STREQUAL "")
  set(BLURR_GIT_REVISION "unknown")
endif()

add_library(blurr_server
  metrics.cc
  options_mapping.cc
  policy_service.cc
  status_mapping.cc
  validation.cc)
target_include_directories(blurr_server PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_server PUBLIC blurr_proto blurr_runtime gRPC::grpc++ prometheus-cpp::pull
                      prometheus-cpp::core absl::strings absl::synchronization absl::time)
blurr_target_warnings(blurr_server)

add_executable(blurr-server server_main.cc)
target_link_libraries(blurr-server PRIVATE blurr_server blurr_cli gRPC::grpc++_reflection absl::flags
                      Threads::Threads)
target_compile_definitions(blurr-server PRIVATE BLURR_VERSION="${PROJECT_VERSION}"
                           BLURR_GIT_REVISION="${BLURR_GIT_REVISION}")
blurr_target_warnings(blurr-server)
