# blurr_loader: safetensors reading and writing, pi0 checkpoint loading (both layouts), norm stats,
# synthetic weights and the synthetic checkpoint writer.
add_library(blurr_loader
  checkpoint.cc
  checkpoint_writer.cc
  json_util.cc
  norm_stats.cc
  pi0_config_json.cc
  safetensors.cc
  synthetic.cc
)
target_link_libraries(blurr_loader
  PUBLIC blurr_core blurr_model nlohmann_json::nlohmann_json
         absl::status absl::statusor absl::strings absl::str_format absl::flat_hash_map absl::flat_hash_set
         absl::span absl::function_ref
  PRIVATE Threads::Threads)
blurr_target_warnings(blurr_loader)
