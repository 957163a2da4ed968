add_library(blurr_model
  pi0_config.cc
  weight_table.cc
)
target_link_libraries(blurr_model PUBLIC blurr_core blurr_backend absl::flat_hash_map)
blurr_target_warnings(blurr_model)
