# blurr_generate_protos(TARGET <lib> PROTO_ROOT <dir> PROTOS <relative paths...> PYTHON_OUT <dir>)
# Generates C++ messages + gRPC stubs into a static library <lib>, and Python modules
# (messages + gRPC stubs) under PYTHON_OUT for the Python client.
find_package(Protobuf REQUIRED)
find_program(BLURR_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
find_program(BLURR_GRPC_PYTHON_PLUGIN grpc_python_plugin REQUIRED)

function(blurr_generate_protos)
  cmake_parse_arguments(ARG "" "TARGET;PROTO_ROOT;PYTHON_OUT" "PROTOS" ${ARGN})
  set(cpp_out ${CMAKE_CURRENT_BINARY_DIR}/gen)
  file(MAKE_DIRECTORY ${cpp_out} ${ARG_PYTHON_OUT})
  set(srcs)
  set(py_outputs)
  foreach(proto ${ARG_PROTOS})
    get_filename_component(dir ${proto} DIRECTORY)
    get_filename_component(name ${proto} NAME_WE)
    set(abs ${ARG_PROTO_ROOT}/${proto})
    set(gen_srcs ${cpp_out}/${dir}/${name}.pb.cc ${cpp_out}/${dir}/${name}.grpc.pb.cc)
    set(gen_hdrs ${cpp_out}/${dir}/${name}.pb.h ${cpp_out}/${dir}/${name}.grpc.pb.h)
    add_custom_command(
      OUTPUT ${gen_srcs} ${gen_hdrs}
      COMMAND protobuf::protoc --proto_path=${ARG_PROTO_ROOT} --cpp_out=${cpp_out}
              --grpc_out=${cpp_out} --plugin=protoc-gen-grpc=${BLURR_GRPC_CPP_PLUGIN} ${abs}
      DEPENDS ${abs}
      COMMENT "protoc (C++): ${proto}")
    list(APPEND srcs ${gen_srcs})
    set(py ${ARG_PYTHON_OUT}/${dir}/${name}_pb2.py ${ARG_PYTHON_OUT}/${dir}/${name}_pb2_grpc.py)
    add_custom_command(
      OUTPUT ${py}
      COMMAND protobuf::protoc --proto_path=${ARG_PROTO_ROOT} --python_out=${ARG_PYTHON_OUT}
              --grpc_python_out=${ARG_PYTHON_OUT} --plugin=protoc-gen-grpc_python=${BLURR_GRPC_PYTHON_PLUGIN} ${abs}
      DEPENDS ${abs}
      COMMENT "protoc (Python): ${proto}")
    list(APPEND py_outputs ${py})
  endforeach()
  add_library(${ARG_TARGET} STATIC ${srcs})
  target_include_directories(${ARG_TARGET} PUBLIC ${cpp_out})
  target_link_libraries(${ARG_TARGET} PUBLIC protobuf::libprotobuf gRPC::grpc++)
  add_custom_target(${ARG_TARGET}_python ALL DEPENDS ${py_outputs})
endfunction()
