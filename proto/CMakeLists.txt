# blurr_proto: C++ messages and gRPC stubs of blurr.v1; blurr_proto_python: the Python modules,
# generated into ${BLURR_PYTHON_GEN_DIR} (build/python) for client/python.
set(BLURR_PYTHON_GEN_DIR ${PROJECT_BINARY_DIR}/python CACHE INTERNAL "generated Python modules")
blurr_generate_protos(
  TARGET blurr_proto
  PROTO_ROOT ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOS blurr/v1/policy_service.proto
  PYTHON_OUT ${BLURR_PYTHON_GEN_DIR})
