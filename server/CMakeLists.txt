# The streaming service. The scheduler is a library of its own: no gRPC, no LibTorch.
add_library(sm4depth_scheduler STATIC scheduler.cc)
target_include_directories(sm4depth_scheduler PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(sm4depth_scheduler PUBLIC absl::status absl::statusor absl::strings
                      Threads::Threads)
