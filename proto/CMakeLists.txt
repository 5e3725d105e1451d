# The wire contract: C++ messages and gRPC stubs generated from proto/sm4depth/v1, plus the
# standard grpc.health.v1 client stubs.
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_program(SM4DEPTH_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)

set(gen ${CMAKE_CURRENT_BINARY_DIR}/gen)
set(gen_files)
foreach(proto sm4depth/v1/depth_service grpc/health/v1/health)
  set(outputs ${gen}/${proto}.pb.cc ${gen}/${proto}.pb.h ${gen}/${proto}.grpc.pb.cc
              ${gen}/${proto}.grpc.pb.h)
  add_custom_command(
    OUTPUT ${outputs}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${gen}
    COMMAND protobuf::protoc --proto_path=${CMAKE_CURRENT_SOURCE_DIR} --cpp_out=${gen}
            --grpc_out=${gen} --plugin=protoc-gen-grpc=${SM4DEPTH_GRPC_CPP_PLUGIN}
            ${CMAKE_CURRENT_SOURCE_DIR}/${proto}.proto
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${proto}.proto
    COMMENT "Generating C++ and gRPC code for ${proto}.proto")
  list(APPEND gen_files ${outputs})
endforeach()

add_library(sm4depth_proto STATIC ${gen_files})
target_include_directories(sm4depth_proto SYSTEM PUBLIC $<BUILD_INTERFACE:${gen}>)
target_link_libraries(sm4depth_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
# Generated code is not ours to warn about.
target_compile_options(sm4depth_proto PRIVATE -w)
