find_package(benchmark REQUIRED)
# Every benchmark runs on the service's heap allocator (include/sm4depth/process_allocator.h),
# so that what it times is what the server does.
link_libraries(sm4depth_process_allocator)
add_executable(bench_forward bench_forward.cc)
target_link_libraries(bench_forward PRIVATE sm4depth_core benchmark::benchmark absl::strings)
add_executable(bench_frame_processing bench_frame_processing.cc)
target_link_libraries(bench_frame_processing PRIVATE sm4depth_service benchmark::benchmark)
# Profiling aid (not a benchmark): includes LibTorch directly.
add_executable(profile_forward profile_forward.cc)
target_link_libraries(profile_forward PRIVATE sm4depth_core ${TORCH_LIBRARIES})
target_include_directories(profile_forward SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS})
# Stable video depth: flicker, smear and network time, plain vs stabilised (docs/STABLE_VIDEO.md).
add_executable(bench_stable_video stable_video.cc)
target_link_libraries(bench_stable_video PRIVATE sm4depth_embedded opencv_videoio CLI11::CLI11
                      nlohmann_json::nlohmann_json)
# One in-process stream against the network alone, alternated in one process (issue 12).
add_executable(bench_one_stream one_stream.cc)
target_link_libraries(bench_one_stream PRIVATE sm4depth_embedded opencv_videoio CLI11::CLI11
                      nlohmann_json::nlohmann_json absl::str_format)
