# libsm4depth_client: sessions to sm4depth-server over gRPC, calibration files, stereo reference.
# No LibTorch: a program that only talks to a server links this and the imaging library.
add_library(sm4depth_client STATIC
  calibration.cc
  ordered_session.cc
  remote_backend.cc
  stereo.cc
  wire_conversion.cc)
target_include_directories(sm4depth_client PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>)
# CLI11 (header only) reads INI calibration files inside calibration.cc: no installed header
# uses it, so a program on the installed library does not need it.
target_link_libraries(sm4depth_client
  PUBLIC sm4depth_imaging sm4depth_proto gRPC::grpc++ opencv_calib3d Threads::Threads
  PRIVATE $<BUILD_INTERFACE:CLI11::CLI11>)

# The same sessions on the network in this process (the server's pipeline without gRPC).
add_library(sm4depth_embedded STATIC embedded_backend.cc)
target_link_libraries(sm4depth_embedded PUBLIC sm4depth_client sm4depth_service)

# The flag checks and parse-error sentences every binary's CLI11 parser shares (header only).
add_library(sm4depth_flag_checks INTERFACE)
target_include_directories(sm4depth_flag_checks INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/cli)
target_link_libraries(sm4depth_flag_checks INTERFACE CLI11::CLI11 absl::str_format)

# The sm4depth CLI: offline commands and the streaming commands (in process or --server).
add_executable(sm4depth
  cli/backend_flags.cc
  cli/bench_command.cc
  cli/depth_outputs.cc
  cli/frame_source.cc
  cli/health_command.cc
  cli/interrupt.cc
  cli/main.cc
  cli/offline_commands.cc
  cli/progress.cc
  cli/stream_commands.cc
  cli/weights_flags.cc)
# libavformat (Debian's FFmpeg, which OpenCV's videoio reads with): a video file's container and
# duration, to tell a truncated file from one whose frame count is an estimate (frame_source.cc).
find_package(PkgConfig REQUIRED)
pkg_check_modules(LIBAVFORMAT REQUIRED IMPORTED_TARGET libavformat libavutil)
target_link_libraries(sm4depth PRIVATE sm4depth_embedded sm4depth_core opencv_videoio sm4depth_process_allocator
                      sm4depth_flag_checks absl::strings nlohmann_json::nlohmann_json
                      PkgConfig::LIBAVFORMAT)

# The frei0r filter (FFmpeg -vf frei0r, MLT frei0r.sm4depth): build/lib/frei0r-1/sm4depth.so.
# Only the f0r_* entry points are exported; everything else stays inside the module.
find_path(FREI0R_INCLUDE_DIR frei0r.h REQUIRED)
add_library(sm4depth_frei0r MODULE frei0r/sm4depth_frei0r.cc frei0r/depth_matte.cc)
set_target_properties(sm4depth_frei0r PROPERTIES
  OUTPUT_NAME sm4depth PREFIX ""
  LIBRARY_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/lib/frei0r-1
  CXX_VISIBILITY_PRESET hidden VISIBILITY_INLINES_HIDDEN ON)
target_include_directories(sm4depth_frei0r PRIVATE ${FREI0R_INCLUDE_DIR})
target_link_libraries(sm4depth_frei0r PRIVATE sm4depth_embedded)
# TRAP: -z nodelete. FFmpeg unloads and loads the plugin again (any -filter_complex, and a
# -vf graph rebuilt at a resolution change); the second load registered the generated protobuf
# descriptors again in the process's libprotobuf, which aborts ("File already exists in
# database: sm4depth/v1/depth_service.proto"), losing the render. Kept loaded, it is found again.
target_link_options(sm4depth_frei0r PRIVATE -Wl,--no-undefined -Wl,--exclude-libs,ALL
                    -Wl,-z,nodelete)
# The matte mapping on its own, for the tests.
add_library(sm4depth_depth_matte STATIC frei0r/depth_matte.cc)
target_include_directories(sm4depth_depth_matte PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/frei0r)
target_link_libraries(sm4depth_depth_matte PUBLIC sm4depth_imaging)
