# A program of one's own on the installed client library, as docs/CLIENT.md shows it:
# configured against `cmake --install` output only (CMAKE_PREFIX_PATH), never this tree.
cmake_minimum_required(VERSION 3.18)
project(sm4depth_install_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(sm4depth 0.1 CONFIG REQUIRED)
add_executable(depth_of_one_frame depth_of_one_frame.cc)
target_link_libraries(depth_of_one_frame PRIVATE sm4depth::client)
