# Client tests. policy_client_test: blurr::PolicyClient and the load runner against an in-process
# fake PolicyService. client_end_to_end_test: the real blurr-server as a child process on a free
# loopback port, the real C++ client and blurr-cli (skips when blurr-server is not built).
blurr_add_test(policy_client_test
  SOURCES policy_client_test.cc
  LIBS blurr_client_cpp gRPC::grpc++ absl::synchronization)

blurr_add_test(client_end_to_end_test
  SOURCES end_to_end_test.cc subprocess.cc
  LIBS blurr_client_cpp blurr_image_io nlohmann_json::nlohmann_json absl::strings absl::time)
if(TARGET blurr-server)
  set(blurr_server_binary $<TARGET_FILE:blurr-server>)
  add_dependencies(client_end_to_end_test blurr-server)
else()
  set(blurr_server_binary ${PROJECT_BINARY_DIR}/server/blurr-server)
endif()
add_dependencies(client_end_to_end_test blurr-cli)
target_compile_definitions(client_end_to_end_test PRIVATE
  BLURR_SERVER_BINARY="${blurr_server_binary}" BLURR_CLI_BINARY="$<TARGET_FILE:blurr-cli>")
