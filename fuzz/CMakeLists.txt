# libFuzzer targets for the code that parses outside input (issue 14, "Fuzzing"): the request
# validator, the image header guard, the zip reader, the restricted unpickler and the
# safetensors header reader. A CMake project of its own, so that the main build is untouched:
#
#   CC=clang-14 CXX=clang++-14 cmake -S fuzz -B build-fuzz -G Ninja && cmake --build build-fuzz
#
# (scripts/fuzz.sh does exactly this). It compiles the few sources it needs from the top-level
# tree by path, with -fsanitize=fuzzer-no-link,address,undefined, and links each target with
# -fsanitize=fuzzer,address,undefined. No LibTorch: none of the parsers under test uses it.
#
# TRAP: the source lists below name files of core/ and server/ one by one. A file renamed or
# replaced there (as core/json.cc was, by nlohmann-json) must be changed here too; `scripts/fuzz.sh
# replay`, run by scripts/test.sh, fails to build when it is not.
cmake_minimum_required(VERSION 3.18)
project(sm4depth_fuzz LANGUAGES CXX)

if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
  message(FATAL_ERROR "libFuzzer needs clang (Debian: clang-14 libclang-rt-14-dev); configure "
                      "with CXX=clang++-14, or use scripts/fuzz.sh")
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()
# -O1 as the libFuzzer documentation suggests: fast enough, and the stack traces of a report
# stay close to the source. -g for symbolised reports.
set(CMAKE_CXX_FLAGS_RELWITHDEBINFO "-O1 -g")

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_CXX_COMPILER_LAUNCHER "${CCACHE_PROGRAM}")
endif()

get_filename_component(SM4DEPTH_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)

find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
find_package(absl REQUIRED)
find_package(Threads REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)  # proto/CMakeLists.txt generates the gRPC stubs as well
find_package(OpenEXR CONFIG REQUIRED)      # depth_encoding.cc's EXR files
find_package(nlohmann_json CONFIG REQUIRED)  # the safetensors header (state_dict.cc)
find_package(ZLIB REQUIRED)                 # PNG chunks' CRCs (image_decode.cc)

add_compile_options(-Wall -Wextra)
# Everything compiled here is instrumented, generated protobuf code included (its parser gives
# the request fuzzer coverage feedback on the message's structure). -fno-sanitize-recover: a
# UBSan report aborts, so libFuzzer records it as a crash and saves the input.
set(SM4DEPTH_FUZZ_SANITIZE "fuzzer-no-link,address,undefined")
add_compile_options(-fsanitize=${SM4DEPTH_FUZZ_SANITIZE} -fno-sanitize-recover=all
                    -fno-omit-frame-pointer)

set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)

# The wire contract, generated exactly as the main build does it.
add_subdirectory(${SM4DEPTH_ROOT}/proto ${PROJECT_BINARY_DIR}/proto)

# Image decoding and FOV alignment (a subset of libsm4depth_imaging).
add_library(fuzz_imaging STATIC
  ${SM4DEPTH_ROOT}/core/atomic_file.cc
  ${SM4DEPTH_ROOT}/core/depth_encoding.cc
  ${SM4DEPTH_ROOT}/core/fov_alignment.cc
  ${SM4DEPTH_ROOT}/core/image_decode.cc
  ${SM4DEPTH_ROOT}/core/model_input.cc
  ${SM4DEPTH_ROOT}/core/readable_file.cc
  ${SM4DEPTH_ROOT}/core/video_stabilizer.cc
)
target_include_directories(fuzz_imaging PUBLIC ${SM4DEPTH_ROOT}/include)
target_include_directories(fuzz_imaging SYSTEM PUBLIC ${OpenCV_INCLUDE_DIRS})
target_link_libraries(fuzz_imaging
  PUBLIC absl::status absl::statusor absl::strings absl::str_format absl::span
         opencv_core opencv_imgproc opencv_imgcodecs OpenEXR::OpenEXR nlohmann_json::nlohmann_json
         ZLIB::ZLIB)

# The weight-file readers, with in_memory_file.cc in place of core/mapped_file.cc: the same
# MappedFile class over an exactly sized heap copy of the fuzzer's input (see that file).
add_library(fuzz_weights STATIC
  ${SM4DEPTH_ROOT}/core/checkpoint_torch_zip.cc
  ${SM4DEPTH_ROOT}/core/state_dict.cc
  ${SM4DEPTH_ROOT}/core/zip_archive.cc
  in_memory_file.cc
)
target_include_directories(fuzz_weights PUBLIC ${SM4DEPTH_ROOT}/core ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(fuzz_weights PUBLIC fuzz_imaging)

# The request path of the service (no gRPC server, no network).
add_library(fuzz_frame STATIC ${SM4DEPTH_ROOT}/server/frame_processing.cc)
target_include_directories(fuzz_frame PUBLIC ${SM4DEPTH_ROOT}/server)
target_link_libraries(fuzz_frame PUBLIC fuzz_imaging sm4depth_proto)

set(SM4DEPTH_FUZZERS request image zip pickle safetensors)
foreach(name ${SM4DEPTH_FUZZERS})
  add_executable(${name}_fuzzer ${name}_fuzzer.cc)
  target_include_directories(${name}_fuzzer PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_options(${name}_fuzzer PRIVATE -fsanitize=fuzzer,address,undefined)
endforeach()
target_link_libraries(request_fuzzer PRIVATE fuzz_frame)
target_link_libraries(image_fuzzer PRIVATE fuzz_imaging)
target_link_libraries(zip_fuzzer PRIVATE fuzz_weights)
target_link_libraries(pickle_fuzzer PRIVATE fuzz_weights)
target_link_libraries(safetensors_fuzzer PRIVATE fuzz_weights)
