# Server tests: a real blurr-server process on a free port (--listen 127.0.0.1:0), real clients.
# grpc.health.v1 and (a client subset of) grpc.reflection.v1alpha are compiled here for the clients.
blurr_generate_protos(
  TARGET blurr_test_grpc_protos
  PROTO_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/proto
  PROTOS grpc/health/v1/health.proto grpc/reflection/v1alpha/reflection.proto
  PYTHON_OUT ${CMAKE_CURRENT_BINARY_DIR}/python)

add_library(blurr_server_test_util STATIC server_test_util.cc)
target_include_directories(blurr_server_test_util PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_server_test_util PUBLIC blurr_proto blurr_test_grpc_protos gRPC::grpc++ absl::strings
                      absl::synchronization absl::time Threads::Threads)
target_compile_definitions(blurr_server_test_util PRIVATE BLURR_SERVER_BINARY="$<TARGET_FILE:blurr-server>")
add_dependencies(blurr_server_test_util blurr-server)
blurr_target_warnings(blurr_server_test_util)

blurr_add_test(server_test SOURCES server_test.cc LIBS blurr_server_test_util)
blurr_add_test(server_lifecycle_test SOURCES server_lifecycle_test.cc LIBS blurr_server_test_util)
blurr_add_test(multi_device_test SOURCES multi_device_test.cc LIBS blurr_server_test_util)
blurr_add_test(batching_test SOURCES batching_test.cc LIBS blurr_server_test_util)
