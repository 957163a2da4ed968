# The C++ client: blurr_client_cpp (blurr::PolicyClient and the closed-loop load runner) and the
# blurr-cli tool (info / run / load).
add_library(blurr_client_cpp policy_client.cc load_runner.cc)
target_include_directories(blurr_client_cpp PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(blurr_client_cpp
  PUBLIC blurr_proto gRPC::grpc++ absl::status absl::statusor absl::strings absl::time absl::span
         nlohmann_json::nlohmann_json
  PRIVATE blurr_image_io absl::random_random absl::str_format absl::synchronization Threads::Threads)
blurr_target_warnings(blurr_client_cpp)

add_executable(blurr-cli blurr_cli.cc)
target_link_libraries(blurr-cli PRIVATE blurr_client_cpp blurr_image_io blurr_cli absl::flags absl::str_format
                                        nlohmann_json::nlohmann_json)
blurr_target_warnings(blurr-cli)
