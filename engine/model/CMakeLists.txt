add_library(blurr_model
  flops.cc
  inference_options.cc
  pi0_config.cc
  pi0_model.cc
  weight_table.cc
)
target_link_libraries(blurr_model PUBLIC blurr_core blurr_backend absl::flat_hash_map absl::span)
blurr_target_warnings(blurr_model)
