# The sm4depth CLI. (The client library joins it with the streaming subcommands.)
add_executable(sm4depth
  cli/main.cc
  cli/offline_commands.cc)
target_link_libraries(sm4depth PRIVATE sm4depth_core CLI11::CLI11 absl::strings absl::str_format)
