# libsm4depth_imaging: FOV alignment, image decoding, depth encodings and files, point clouds.
# No LibTorch: the client library and the CLI's file outputs use it without the network.
# TRAP: fuzz/CMakeLists.txt compiles a subset of these sources again (clang, libFuzzer); a new
# file that those sources call must be listed there too, or only CI's fuzz build fails to link.
add_library(sm4depth_imaging STATIC
  atomic_file.cc
  credential_files.cc
  depth_encoding.cc
  fov_alignment.cc
  image_decode.cc
  model_input.cc
  point_cloud.cc
  readable_file.cc
  video_stabilizer.cc
)
target_include_directories(sm4depth_imaging PUBLIC $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/include>
                                                $<INSTALL_INTERFACE:include>)
target_link_libraries(sm4depth_imaging
  PUBLIC absl::status absl::statusor absl::strings absl::str_format absl::span
         opencv_core opencv_imgproc opencv_imgcodecs
  PRIVATE OpenEXR::OpenEXR OpenSSL::Crypto ZLIB::ZLIB)
# OpenCV's own targets carry its include directory to programs on the installed library.
target_include_directories(sm4depth_imaging SYSTEM PUBLIC $<BUILD_INTERFACE:${OpenCV_INCLUDE_DIRS}>)

# libsm4depth_core: the network and weight files, on top of the imaging library.
# LibTorch stays inside this library: its public headers (include/sm4depth) do not include it.
add_library(sm4depth_core STATIC
  checkpoint.cc
  checkpoint_torch_zip.cc
  depth_model.cc
  device_execution.cc
  hsc_decoder.cc
  mapped_file.cc
  network_config.cc
  onednn_linear.cc
  reduced_precision.cc
  scene_transformer.cc
  sm4depth_net.cc
  state_dict.cc
  swin_backbone.cc
  window_attention_kernel.cc
  zip_archive.cc
)
target_include_directories(sm4depth_core
  PUBLIC ${PROJECT_SOURCE_DIR}/include
  PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(sm4depth_core
  PUBLIC sm4depth_imaging Threads::Threads
  PRIVATE ${TORCH_LIBRARIES} nlohmann_json::nlohmann_json)
target_include_directories(sm4depth_core SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS})

# oneDNN itself for the bf16 Swin linears (core/onednn_linear.h): Debian's libdnnl-dev, the
# oneDNN 2.6 that Debian's LibTorch is linked with (one copy in the process). Without it those
# linears run through ATen's bf16 linear, as before.
# Not with a CUDA LibTorch (PyTorch's own builds): it carries its own oneDNN inside
# libtorch_cpu, and a second one in the process could bind its symbols to the wrong copy.
find_path(SM4DEPTH_DNNL_INCLUDE_DIR dnnl.hpp)
find_library(SM4DEPTH_DNNL_LIBRARY NAMES dnnl)
if(SM4DEPTH_DNNL_INCLUDE_DIR AND SM4DEPTH_DNNL_LIBRARY AND NOT TORCH_CUDA_LIBRARIES)
  target_compile_definitions(sm4depth_core PRIVATE SM4DEPTH_HAVE_ONEDNN)
  target_include_directories(sm4depth_core SYSTEM PRIVATE ${SM4DEPTH_DNNL_INCLUDE_DIR})
  target_link_libraries(sm4depth_core PRIVATE ${SM4DEPTH_DNNL_LIBRARY})
else()
  message(WARNING "No oneDNN (libdnnl-dev), or a CUDA LibTorch: the backbone's linears on the CPU use ATen's slower path")
endif()

# The CUDA code paths (core/device_execution.h: the model's own stream, asynchronous copies,
# CUDA graphs). TorchConfig sets TORCH_CUDA_LIBRARIES only in a CUDA build of LibTorch
# (Torch_DIR): there they are built and linked.
option(SM4DEPTH_CUDA_COMPILE_CHECK "Without a CUDA LibTorch: compile the CUDA code paths against LibTorch's CUDA headers and a CUDA toolkit, where both are found" ON)
if(TORCH_CUDA_LIBRARIES)
  target_compile_definitions(sm4depth_core PRIVATE SM4DEPTH_WITH_CUDA)
  message(STATUS "LibTorch has CUDA: the CUDA code paths are built")
elseif(SM4DEPTH_CUDA_COMPILE_CHECK)
  # Debian's LibTorch has no CUDA libraries, but it ships LibTorch's CUDA headers. Where a CUDA
  # toolkit is installed as well, the build compiles (cannot link) the CUDA code of
  # device_execution.cc against them, so that it at least compiles with LibTorch 1.13: the
  # object library cuda_paths_compile, part of the default build. It runs only where
  # tests/gpu/run.sh builds against a CUDA LibTorch.
  find_package(CUDAToolkit QUIET)
  find_file(SM4DEPTH_C10_CUDA_STREAM_H c10/cuda/CUDAStream.h PATHS ${TORCH_INCLUDE_DIRS} NO_DEFAULT_PATH)
  if(CUDAToolkit_FOUND AND SM4DEPTH_C10_CUDA_STREAM_H)
    # TRAP: Debian's libtorch-dev leaves out c10/cuda/impl/cuda_cmake_macros.h, the one header
    # LibTorch's configure step generates for c10_cuda; every c10/cuda header includes it.
    # Written here as a shared CUDA build of LibTorch generates it.
    set(shim "${CMAKE_CURRENT_BINARY_DIR}/cuda_compile_check_include")
    file(WRITE "${shim}/c10/cuda/impl/cuda_cmake_macros.h"
         "#pragma once\n// As LibTorch's configure step writes it for a shared build (see core/CMakeLists.txt).\n#define C10_CUDA_BUILD_SHARED_LIBS\n")
    add_library(cuda_paths_compile OBJECT device_execution.cc)
    target_compile_definitions(cuda_paths_compile PRIVATE SM4DEPTH_WITH_CUDA)
    target_include_directories(cuda_paths_compile PRIVATE ${PROJECT_SOURCE_DIR}/include ${CMAKE_CURRENT_SOURCE_DIR})
    target_include_directories(cuda_paths_compile SYSTEM BEFORE PRIVATE "${shim}")
    target_include_directories(cuda_paths_compile SYSTEM PRIVATE ${TORCH_INCLUDE_DIRS} ${CUDAToolkit_INCLUDE_DIRS})
    target_link_libraries(cuda_paths_compile PRIVATE ${TORCH_LIBRARIES} absl::status absl::statusor absl::strings)
    message(STATUS "No CUDA LibTorch: the CUDA code paths are compiled, not linked, against LibTorch's CUDA headers and CUDA ${CUDAToolkit_VERSION} (cuda_paths_compile)")
  else()
    message(STATUS "No CUDA LibTorch and no CUDA toolkit: the CUDA code paths are not compiled in this build")
  endif()
endif()

# TRAP: at::parallel_for is an inline template over `#pragma omp parallel` (LibTorch here is
# built with OpenMP): a file compiled without -fopenmp runs every "parallel" loop on the calling
# thread alone, silently. Debian's TorchConfig adds no such flag. The attention's products, the
# AVX-512 row kernels' callers and the depth head all use it.
find_package(OpenMP REQUIRED)
target_link_libraries(sm4depth_core PRIVATE OpenMP::OpenMP_CXX)

# The fused window attention calls the Fortran BLAS sgemm_ that LibTorch links (Debian's
# libblas.so.3, provided by libopenblas0-openmp). Without it the kernel falls back to ATen ops.
find_library(SM4DEPTH_BLAS_LIBRARY NAMES libblas.so.3 blas openblas)
if(SM4DEPTH_BLAS_LIBRARY)
  target_compile_definitions(sm4depth_core PRIVATE SM4DEPTH_HAVE_SGEMM)
  target_link_libraries(sm4depth_core PRIVATE ${SM4DEPTH_BLAS_LIBRARY})
else()
  message(WARNING "No BLAS library found: window attention uses the slower ATen path")
endif()

# Row kernels (core/avx512_kernels.h: the attention's bias + softmax, the depth head, LayerNorm
# to bf16), AVX-512 with SLEEF's vector exp (Debian's libsleef-dev; LibTorch already loads libsleef.so.3). Only this
# file is built for AVX-512; it runs where the CPU has it (checked at run time).
find_path(SM4DEPTH_SLEEF_INCLUDE_DIR sleef.h)
find_library(SM4DEPTH_SLEEF_LIBRARY NAMES sleef)
if(SM4DEPTH_SLEEF_INCLUDE_DIR AND SM4DEPTH_SLEEF_LIBRARY AND
   CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64")
  target_sources(sm4depth_core PRIVATE avx512_kernels.cc)
  # -Wno-(maybe-)uninitialized: GCC 12's own _mm512_reduce_* intrinsics trip them (their
  # _mm512_undefined_* temporaries), not this code.
  set_source_files_properties(avx512_kernels.cc PROPERTIES
    COMPILE_OPTIONS "-mavx512f;-mavx512bw;-mavx512vl;-Wno-maybe-uninitialized;-Wno-uninitialized")
  target_compile_definitions(sm4depth_core PRIVATE SM4DEPTH_HAVE_AVX512_KERNELS)
  target_include_directories(sm4depth_core SYSTEM PRIVATE ${SM4DEPTH_SLEEF_INCLUDE_DIR})
  target_link_libraries(sm4depth_core PRIVATE ${SM4DEPTH_SLEEF_LIBRARY})
else()
  message(WARNING "No libsleef (libsleef-dev) or not x86-64: the row kernels fall back to ATen's ops")
endif()

# The service programs' heap allocator (include/sm4depth/process_allocator.h): an INTERFACE
# target whose source is compiled into each program that links it, with libjemalloc.
add_library(sm4depth_process_allocator INTERFACE)
target_sources(sm4depth_process_allocator INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/process_allocator.cc)
target_include_directories(sm4depth_process_allocator INTERFACE ${PROJECT_SOURCE_DIR}/include)
if(SM4DEPTH_JEMALLOC)
  # Debian's libjemalloc-dev (jemalloc 5.3), unprefixed: it replaces malloc in the program.
  find_library(SM4DEPTH_JEMALLOC_LIBRARY NAMES jemalloc REQUIRED)
  find_path(SM4DEPTH_JEMALLOC_INCLUDE_DIR jemalloc/jemalloc.h REQUIRED)
  target_include_directories(sm4depth_process_allocator SYSTEM INTERFACE ${SM4DEPTH_JEMALLOC_INCLUDE_DIR})
  target_compile_definitions(sm4depth_process_allocator INTERFACE SM4DEPTH_JEMALLOC=1)
  target_link_libraries(sm4depth_process_allocator INTERFACE ${SM4DEPTH_JEMALLOC_LIBRARY})
else()
  target_compile_definitions(sm4depth_process_allocator INTERFACE SM4DEPTH_JEMALLOC=0)
endif()
