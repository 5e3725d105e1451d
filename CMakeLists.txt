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
find_package(ZLIB REQUIRED)  # PNG chunks' CRCs (core/image_decode.cc)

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

# cmake --install build [--prefix P] (default /usr/local): the two programs in P/bin, the frei0r
# filter in P/lib/frei0r-1 (where FFmpeg and MLT look for frei0r plugins without FREI0R_PATH),
# and the client library with its headers and a CMake package: find_package(sm4depth CONFIG)
# gives sm4depth::client to a program of one's own (docs/CLIENT.md; tests/install_consumer).
# The in-process library (sm4depth_embedded) is not installed: it needs the network's LibTorch
# build; such programs build inside this tree.
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(TARGETS sm4depth sm4depth-server RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(TARGETS sm4depth_frei0r LIBRARY DESTINATION lib/frei0r-1)
set_target_properties(sm4depth_client PROPERTIES EXPORT_NAME client)
set_target_properties(sm4depth_imaging PROPERTIES EXPORT_NAME imaging)
set_target_properties(sm4depth_proto PROPERTIES EXPORT_NAME proto)
install(TARGETS sm4depth_client sm4depth_imaging sm4depth_proto EXPORT sm4depthTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
        INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
# The headers of what is installed; those of the network and the in-process library are not.
install(DIRECTORY include/sm4depth DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}
        PATTERN embedded.h EXCLUDE PATTERN depth_model.h EXCLUDE PATTERN checkpoint.h EXCLUDE
        PATTERN network_config.h EXCLUDE PATTERN process_allocator.h EXCLUDE)
set(SM4DEPTH_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/sm4depth)
install(EXPORT sm4depthTargets NAMESPACE sm4depth:: DESTINATION ${SM4DEPTH_CMAKE_DIR})
configure_package_config_file(client/sm4depthConfig.cmake.in
                              ${PROJECT_BINARY_DIR}/sm4depthConfig.cmake
                              INSTALL_DESTINATION ${SM4DEPTH_CMAKE_DIR})
write_basic_package_version_file(${PROJECT_BINARY_DIR}/sm4depthConfigVersion.cmake
                                 COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/sm4depthConfig.cmake
              ${PROJECT_BINARY_DIR}/sm4depthConfigVersion.cmake
        DESTINATION ${SM4DEPTH_CMAKE_DIR})
if(SM4DEPTH_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(SM4DEPTH_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
