find_package(GTest REQUIRED)
include(GoogleTest)

add_library(sm4depth_test_support STATIC test_support.cc)
target_link_libraries(sm4depth_test_support PUBLIC GTest::gtest sm4depth_core)
target_compile_definitions(sm4depth_test_support PUBLIC
  SM4DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  SM4DEPTH_BINARY_DIR="${PROJECT_BINARY_DIR}/bin")

# One binary per area; every test becomes its own CTest entry.
function(sm4depth_test name)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE sm4depth_test_support GTest::gtest_main)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600)
endfunction()

sm4depth_test(parity_test parity_test.cc)
