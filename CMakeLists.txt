cmake_minimum_required(VERSION 3.18)
project(sm4depth VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
# The frei0r plugin is a shared module built from the project's static libraries.
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  # The network is unusably slow without optimisation; tests that run it need Release.
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_CXX_FLAGS_RELEASE "-O2 -DNDEBUG")

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_CXX_COMPILER_LAUNCHER "${CCACHE_PROGRAM}")
endif()

option(SM4DEPTH_BUILD_TESTS "Build the GoogleTest suite" ON)
option(SM4DEPTH_BUILD_BENCH "Build the Google Benchmark binaries" ON)

find_package(Torch REQUIRED)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio calib3d)
find_package(absl REQUIRED)
find_package(spdlog REQUIRED)
find_package(CLI11 REQUIRED)
find_package(Threads REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
# Header-only (Debian's nlohmann-json3-dev): the safetensors header and the CLI's --json.
find_package(nlohmann_json 3.10 CONFIG REQUIRED)
# EXR depth files (Debian's libopenexr-dev, OpenEXR 3.1).
find_package(OpenEXR 3 CONFIG REQUIRED)
# TLS files are parsed at start-up (core/credential_files.cc): gRPC's own OpenSSL.
find_package(OpenSSL REQUIRED)

# Torch's exported flags carry -D_GLIBCXX_USE_CXX11_ABI; keep them on torch users only.
add_compile_options(-Wall -Wextra)

# Sanitizer builds (scripts/sanitizers.sh): everything after core/ is instrumented. The network's
# core stays as it is: LibTorch is not instrumented, and the scheduler, service and client
# code under test is where the threads and the parsing of outside input are.
set(SM4DEPTH_SANITIZE "" CACHE STRING "address,undefined or thread (empty: none)")
# jemalloc for the programs that run the network as a service (include/sm4depth/
# process_allocator.h says why). Not under sanitizers: they bring their own malloc.
option(SM4DEPTH_JEMALLOC "Link sm4depth-server, sm4depth, the soak and the benchmarks with jemalloc" ON)
if(SM4DEPTH_SANITIZE AND SM4DEPTH_JEMALLOC)
  message(STATUS "SM4DEPTH_SANITIZE=${SM4DEPTH_SANITIZE}: glibc malloc, not jemalloc")
  set(SM4DEPTH_JEMALLOC OFF)
endif()

set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
add_subdirectory(core)
if(SM4DEPTH_SANITIZE)
  # -Wno-maybe-uninitialized: gcc 12 warns inside <regex> and <functional> under -fsanitize.
  add_compile_options(-fsanitize=${SM4DEPTH_SANITIZE} -fno-omit-frame-pointer -g1 -Wno-maybe-uninitialized
                      -fno-sanitize-recover=all)
  add_link_options(-fsanitize=${SM4DEPTH_SANITIZE})
endif()
add_subdirectory(proto)
add_subdirectory(server)
add_subdirectory(client)
if(SM4DEPTH_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(SM4DEPTH_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
