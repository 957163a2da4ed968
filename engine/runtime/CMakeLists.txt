add_library(blurr_runtime engine.cc)
target_link_libraries(blurr_runtime PUBLIC blurr_model blurr_loader blurr_tokenizer blurr_backend_factory
                      absl::synchronization)
blurr_target_warnings(blurr_runtime)
