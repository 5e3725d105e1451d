find_package(GTest REQUIRED)
include(GoogleTest)

add_library(sm4depth_test_support STATIC test_support.cc)
target_link_libraries(sm4depth_test_support PUBLIC GTest::gtest sm4depth_core)
target_compile_definitions(sm4depth_test_support PUBLIC
  SM4DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  SM4DEPTH_BINARY_DIR="${PROJECT_BINARY_DIR}/bin")

# One binary per area; every test becomes its own CTest entry. SERIAL: the binary's tests
# measure throughput, so CTest runs each of them alone (another test on the other core slows
# the network several times over and no measurement settles).
function(sm4depth_test name)
  cmake_parse_arguments(ARG "SERIAL" "" "" ${ARGN})
  add_executable(${name} ${ARG_UNPARSED_ARGUMENTS})
  target_link_libraries(${name} PRIVATE sm4depth_test_support GTest::gtest_main)
  if(ARG_SERIAL)
    gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600 RUN_SERIAL TRUE)
  else()
    gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600)
  endif()
endfunction()

sm4depth_test(parity_test parity_test.cc)
target_link_libraries(parity_test PRIVATE nlohmann_json::nlohmann_json)
add_library(sm4depth_torch_zip_writer STATIC torch_zip_writer.cc)
sm4depth_test(checkpoint_loader_test checkpoint_loader_test.cc)
target_link_libraries(checkpoint_loader_test PRIVATE sm4depth_torch_zip_writer GTest::gmock)
# White-box access to the loader's StateDict.
target_include_directories(checkpoint_loader_test PRIVATE ${PROJECT_SOURCE_DIR}/core)
add_dependencies(checkpoint_loader_test sm4depth)
sm4depth_test(fov_alignment_test fov_alignment_test.cc)
sm4depth_test(readable_file_test readable_file_test.cc)
sm4depth_test(atomic_file_test atomic_file_test.cc)
sm4depth_test(network_test network_test.cc)
sm4depth_test(precision_test precision_test.cc)
# White-box: the AVX-512 row kernels (attention softmax, LayerNorm to bf16) against ATen.
sm4depth_test(avx512_kernels_test avx512_kernels_test.cc)
target_include_directories(avx512_kernels_test PRIVATE ${PROJECT_SOURCE_DIR}/core)
target_include_directories(avx512_kernels_test SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS})
target_link_libraries(avx512_kernels_test PRIVATE ${TORCH_LIBRARIES})
sm4depth_test(onednn_linear_test onednn_linear_test.cc)
target_include_directories(onednn_linear_test PRIVATE ${PROJECT_SOURCE_DIR}/core)
target_include_directories(onednn_linear_test SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS})
target_link_libraries(onednn_linear_test PRIVATE ${TORCH_LIBRARIES})
target_link_libraries(precision_test PRIVATE opencv_videoio)
sm4depth_test(image_decode_test image_decode_test.cc)
sm4depth_test(depth_encoding_test depth_encoding_test.cc)
target_link_libraries(depth_encoding_test PRIVATE OpenEXR::OpenEXR)
sm4depth_test(video_stabilizer_test video_stabilizer_test.cc)
sm4depth_test(cli_test cli_test.cc)
# The CLI's progress lines, from its source (the CLI is an executable, not a library).
sm4depth_test(progress_test progress_test.cc ${PROJECT_SOURCE_DIR}/client/cli/progress.cc)
target_include_directories(progress_test PRIVATE ${PROJECT_SOURCE_DIR})
target_link_libraries(cli_test PRIVATE nlohmann_json::nlohmann_json)
add_dependencies(cli_test sm4depth)
  sm4depth_test(scheduler_test scheduler_test.cc)
  target_link_libraries(scheduler_test PRIVATE sm4depth_scheduler)

  add_library(sm4depth_service_test_support STATIC service_test_support.cc)
  target_link_libraries(sm4depth_service_test_support PUBLIC sm4depth_service GTest::gtest)
  # deploy/test-image.sh's client: frames into the container image from outside (not a CTest).
  add_executable(container_client_for_tests container_client_for_tests.cc)
  target_link_libraries(container_client_for_tests PRIVATE sm4depth_service_test_support
                        sm4depth_client opencv_videoio)
  add_executable(stream_client_for_tests stream_client_for_tests.cc)
  target_link_libraries(stream_client_for_tests PRIVATE sm4depth_service_test_support)
  sm4depth_test(service_test service_test.cc)
  target_link_libraries(service_test PRIVATE sm4depth_service_test_support)
  add_dependencies(service_test sm4depth sm4depth-server stream_client_for_tests)
  # Cancellation races on purpose: the service built with its fault-injection points live.
  add_library(sm4depth_service_test_support_faults STATIC service_test_support.cc)
  target_link_libraries(sm4depth_service_test_support_faults
                        PUBLIC sm4depth_service_faults GTest::gtest)
  sm4depth_test(fault_injection_test fault_injection_test.cc)
  target_link_libraries(fault_injection_test PRIVATE sm4depth_service_test_support_faults)
  # The soak (2 minutes in CI) and its positive control: a deliberate leak it must catch.
  add_executable(soak soak.cc)
  # On the server's heap allocator: what the soak measures is the server's memory.
  target_link_libraries(soak PRIVATE sm4depth_service_test_support_faults sm4depth_process_allocator)
  add_test(NAME soak COMMAND soak --seconds 120)
  add_test(NAME soak_positive_control
           COMMAND soak --seconds 45 --leak-bytes-per-frame 1048576 --expect-leak)
  # RUN_SERIAL: what the soak can detect is its threshold over the frames it runs; beside
  # another test the control ran 148 frames instead of about 1000 and its leak went unseen.
  set_tests_properties(soak soak_positive_control PROPERTIES TIMEOUT 400 RUN_SERIAL TRUE)
  # TLS, mTLS, rotation, tokens and the connection limits (certificates from openssl).
  sm4depth_test(security_test security_test.cc)
  target_link_libraries(security_test PRIVATE sm4depth_service_test_support sm4depth_client)
  # The pixels' way in and out (one pass, no frame-sized allocation in the steady state),
  # counted by the test's own malloc: the binary must not link jemalloc.
  sm4depth_test(input_path_test input_path_test.cc)
  target_link_libraries(input_path_test PRIVATE sm4depth_service_test_support)
# White-box: builds the published layouts with LibTorch and runs the shape inference on them.
sm4depth_test(variant_inference_test variant_inference_test.cc)
target_include_directories(variant_inference_test PRIVATE ${PROJECT_SOURCE_DIR}/core)
target_include_directories(variant_inference_test SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS})
target_link_libraries(variant_inference_test PRIVATE ${TORCH_LIBRARIES})

# The client library against a fake server; real servers as processes for failover; the CLI's
# streaming commands end to end.
add_library(sm4depth_client_test_support STATIC fake_depth_server.cc server_process.cc)
target_link_libraries(sm4depth_client_test_support PUBLIC sm4depth_client sm4depth_test_support)
sm4depth_test(client_session_test client_session_test.cc)
# The sessions' ordering, window and ending without gRPC (also under TSan: scripts/sanitizers.sh).
sm4depth_test(ordered_session_test ordered_session_test.cc)
target_link_libraries(ordered_session_test PRIVATE sm4depth_client)
target_link_libraries(client_session_test PRIVATE sm4depth_client_test_support)
sm4depth_test(client_failover_test client_failover_test.cc)
target_link_libraries(client_failover_test PRIVATE sm4depth_client_test_support sm4depth_embedded
                      sm4depth_service_test_support)
add_dependencies(client_failover_test sm4depth-server)
sm4depth_test(scale_out_test scale_out_test.cc)
target_link_libraries(scale_out_test PRIVATE sm4depth_client_test_support
                      sm4depth_service_test_support)
add_dependencies(scale_out_test sm4depth sm4depth-server)
# Stable video depth: the stabiliser in the network's pass, the service's per-stream state, the
# video command, and the flicker and cut measurements on vtest.avi (bench_stable_video).
sm4depth_test(stable_video_test stable_video_test.cc)
target_link_libraries(stable_video_test PRIVATE sm4depth_client_test_support sm4depth_embedded
                      sm4depth_service_test_support opencv_videoio nlohmann_json::nlohmann_json)
add_dependencies(stable_video_test sm4depth sm4depth-server)
if(TARGET bench_stable_video)  # not in the sanitizer builds (SM4DEPTH_BUILD_BENCH=OFF)
  add_dependencies(stable_video_test bench_stable_video)
endif()
sm4depth_test(calibration_test calibration_test.cc)
target_link_libraries(calibration_test PRIVATE sm4depth_client)
sm4depth_test(point_cloud_test point_cloud_test.cc)
add_dependencies(point_cloud_test sm4depth)
sm4depth_test(video_command_test video_command_test.cc)
target_link_libraries(video_command_test PRIVATE sm4depth_client_test_support opencv_videoio)
add_dependencies(video_command_test sm4depth sm4depth-server)
if(SM4DEPTH_JEMALLOC)
  sm4depth_test(process_allocator_test process_allocator_test.cc)
  target_link_libraries(process_allocator_test PRIVATE sm4depth_client_test_support
                        sm4depth_process_allocator)
  add_dependencies(process_allocator_test sm4depth sm4depth-server)
endif()
sm4depth_test(stereo_command_test stereo_command_test.cc)
target_link_libraries(stereo_command_test PRIVATE sm4depth_client_test_support opencv_videoio)
add_dependencies(stereo_command_test sm4depth)

# The frei0r filter: loaded with dlopen, and run by FFmpeg and melt.
sm4depth_test(frei0r_plugin_test frei0r_plugin_test.cc)
target_link_libraries(frei0r_plugin_test PRIVATE sm4depth_depth_matte opencv_videoio ${CMAKE_DL_LIBS})
target_include_directories(frei0r_plugin_test PRIVATE ${FREI0R_INCLUDE_DIR})
target_compile_definitions(frei0r_plugin_test PRIVATE
  SM4DEPTH_FREI0R_DIR="${PROJECT_BINARY_DIR}/lib/frei0r-1")
add_dependencies(frei0r_plugin_test sm4depth_frei0r sm4depth)
sm4depth_test(frei0r_host_test frei0r_host_test.cc)
target_link_libraries(frei0r_host_test PRIVATE sm4depth_client_test_support
                      sm4depth_service_test_support opencv_videoio)
target_compile_definitions(frei0r_host_test PRIVATE
  SM4DEPTH_FREI0R_DIR="${PROJECT_BINARY_DIR}/lib/frei0r-1")
add_dependencies(frei0r_host_test sm4depth_frei0r sm4depth sm4depth-server)
sm4depth_test(bench_command_test bench_command_test.cc SERIAL)
target_link_libraries(bench_command_test PRIVATE sm4depth_client_test_support
                      nlohmann_json::nlohmann_json)
add_dependencies(bench_command_test sm4depth sm4depth-server)

# deploy/k8s and deploy/compose.yaml against what sm4depth-server really exposes (flags, ports,
# health, metrics), and the rendered objects against the Kubernetes API schemas (offline, npm).
# Exit 77 (kubectl missing or older than 1.21) is reported as skipped, not passed.
add_test(NAME deploy_manifests
         COMMAND bash ${PROJECT_SOURCE_DIR}/deploy/test-manifests.sh $<TARGET_FILE:sm4depth-server>)
set_tests_properties(deploy_manifests PROPERTIES SKIP_RETURN_CODE 77 TIMEOUT 300)

# `cmake --install` and the installed client library in a program of one's own
# (tests/install_consumer): configured against the prefix alone, it gets depth from the
# installed server.
add_test(NAME install_consumer
         COMMAND bash ${PROJECT_SOURCE_DIR}/tests/install_consumer/run.sh ${PROJECT_BINARY_DIR}
                 ${PROJECT_SOURCE_DIR})
set_tests_properties(install_consumer PROPERTIES TIMEOUT 300)

# Keeps the one-stream benchmark (bench/one_stream.cc) running; not a measurement: one round of
# two frames on the tiny variant.
if(TARGET bench_one_stream)
  add_test(NAME bench_one_stream_runs
           COMMAND bench_one_stream --rounds 1 --frames 2 --random-weights tiny --precision fp32)
  set_tests_properties(bench_one_stream_runs PROPERTIES TIMEOUT 300)
endif()

# The CUDA code paths compile (core/CMakeLists.txt): with a CUDA LibTorch they are part of
# sm4depth_core; with Debian's LibTorch and a CUDA toolkit, the object library
# cuda_paths_compile (re-checked here, a no-op when the build is up to date). Neither: the test
# says so and is reported as skipped.
if(TORCH_CUDA_LIBRARIES)
  add_test(NAME cuda_paths_compile COMMAND ${CMAKE_COMMAND} --build ${PROJECT_BINARY_DIR} --target sm4depth_core)
elseif(TARGET cuda_paths_compile)
  add_test(NAME cuda_paths_compile COMMAND ${CMAKE_COMMAND} --build ${PROJECT_BINARY_DIR} --target cuda_paths_compile)
else()
  add_test(NAME cuda_paths_compile
           COMMAND sh -c "echo 'no CUDA LibTorch and no CUDA toolkit found: the CUDA code paths were not compiled'; exit 77")
  set_tests_properties(cuda_paths_compile PROPERTIES SKIP_RETURN_CODE 77)
endif()
set_tests_properties(cuda_paths_compile PROPERTIES TIMEOUT 600)
