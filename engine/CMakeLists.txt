# Dependencies point one way: runtime -> model -> backend/* -> core; loader and tokenizer sit beside
# model (loader knows the model's weight table). No gRPC or protobuf header anywhere under engine/.
add_subdirectory(core)
add_subdirectory(backend)
add_subdirectory(model)
add_subdirectory(tokenizer)
add_subdirectory(loader)
add_subdirectory(runtime)
