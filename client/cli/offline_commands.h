// The offline subcommands of `sm4depth` (no server): infer, convert, info.
#ifndef SM4DEPTH_CLIENT_CLI_OFFLINE_COMMANDS_H_
#define SM4DEPTH_CLIENT_CLI_OFFLINE_COMMANDS_H_

#include <CLI/CLI.hpp>

#include <functional>

namespace sm4depth::cli {

// Each adds its subcommand to the app; the returned function runs it after parsing and
// returns the exit code.
std::function<int()> AddInferCommand(CLI::App& app);
std::function<int()> AddConvertCommand(CLI::App& app);
std::function<int()> AddInfoCommand(CLI::App& app);

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_OFFLINE_COMMANDS_H_
