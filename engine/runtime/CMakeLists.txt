add_library(blurr_runtime device_set.cc engine.cc episode_store.cc model_source.cc scheduler.cc warmup.cc)
target_link_libraries(blurr_runtime PUBLIC blurr_model blurr_loader blurr_tokenizer blurr_backend_factory
                      absl::synchronization)
blurr_target_warnings(blurr_runtime)
# episode_store.cc, scheduler.cc, device_set.cc (dlopen of the CUDA driver to count devices)
target_link_libraries(blurr_runtime PUBLIC absl::flat_hash_map absl::flat_hash_set absl::time absl::str_format
                      absl::strings Threads::Threads PRIVATE ${CMAKE_DL_LIBS})
