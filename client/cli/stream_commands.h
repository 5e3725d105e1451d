// The streaming subcommands of `sm4depth`: image, video, stereo. Each runs one session of the
// client library, in process by default or through sm4depth-server with --server.
#ifndef SM4DEPTH_CLIENT_CLI_STREAM_COMMANDS_H_
#define SM4DEPTH_CLIENT_CLI_STREAM_COMMANDS_H_

#include <CLI/CLI.hpp>

#include <functional>

namespace sm4depth::cli {

std::function<int()> AddImageCommand(CLI::App& app);
std::function<int()> AddVideoCommand(CLI::App& app);
std::function<int()> AddStereoCommand(CLI::App& app);

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_STREAM_COMMANDS_H_
