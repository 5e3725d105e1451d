find_package(benchmark REQUIRED)
add_executable(bench_forward bench_forward.cc)
target_link_libraries(bench_forward PRIVATE sm4depth_core benchmark::benchmark)
