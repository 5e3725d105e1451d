# The wire contract: C++ messages and gRPC stubs generated from proto/sm4depth/v1.
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_program(SM4DEPTH_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(proto_src ${CMAKE_CURRENT_SOURCE_DIR}/sm4depth/v1/depth_service.proto)
set(gen ${CMAKE_CURRENT_BINARY_DIR}/gen)
set(gen_files
  ${gen}/sm4depth/v1/depth_service.pb.cc ${gen}/sm4depth/v1/depth_service.pb.h
  ${gen}/sm4depth/v1/depth_service.grpc.pb.cc ${gen}/sm4depth/v1/depth_service.grpc.pb.h)
add_custom_command(
  OUTPUT ${gen_files}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${gen}
  COMMAND protobuf::protoc --proto_path=${CMAKE_CURRENT_SOURCE_DIR} --cpp_out=${gen}
          --grpc_out=${gen} --plugin=protoc-gen-grpc=${SM4DEPTH_GRPC_CPP_PLUGIN} ${proto_src}
  DEPENDS ${proto_src}
  COMMENT "Generating the sm4depth.v1 protobuf and gRPC code")

add_library(sm4depth_proto STATIC ${gen_files})
target_include_directories(sm4depth_proto SYSTEM PUBLIC ${gen})
target_link_libraries(sm4depth_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
# Generated code is not ours to warn about.
target_compile_options(sm4depth_proto PRIVATE -w)
