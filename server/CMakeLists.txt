# The streaming service. The scheduler is a library of its own: no gRPC, no LibTorch.
add_library(sm4depth_scheduler STATIC scheduler.cc)
target_include_directories(sm4depth_scheduler PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(sm4depth_scheduler PUBLIC absl::status absl::statusor absl::strings
                      Threads::Threads)

find_package(gRPC CONFIG REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(MICROHTTPD REQUIRED IMPORTED_TARGET libmicrohttpd)  # /metrics, /healthz
add_library(sm4depth_service STATIC
  depth_server.cc
  depth_service.cc
  frame_processing.cc
  metrics.cc
  security.cc)
target_include_directories(sm4depth_service PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(sm4depth_service
  PUBLIC sm4depth_scheduler sm4depth_core sm4depth_proto gRPC::grpc++
         gRPC::grpc++_reflection spdlog::spdlog
  PRIVATE PkgConfig::MICROHTTPD)

# The same library with the fault-injection points live (fault_injection.h), for
# tests/fault_injection_test.cc only: the server never links it.
if(SM4DEPTH_BUILD_TESTS)
  get_target_property(_service_sources sm4depth_service SOURCES)
  add_library(sm4depth_service_faults STATIC ${_service_sources} fault_injection.cc)
  target_compile_definitions(sm4depth_service_faults PUBLIC SM4DEPTH_FAULT_INJECTION)
  target_include_directories(sm4depth_service_faults PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(sm4depth_service_faults
    PUBLIC sm4depth_scheduler sm4depth_core sm4depth_proto gRPC::grpc++
           gRPC::grpc++_reflection spdlog::spdlog
    PRIVATE PkgConfig::MICROHTTPD)
endif()

add_executable(sm4depth-server server_main.cc)
target_link_libraries(sm4depth-server
  PRIVATE sm4depth_service sm4depth_flag_checks sm4depth_process_allocator)
