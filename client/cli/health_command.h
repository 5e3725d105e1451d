// `sm4depth health [ADDR]`: one grpc.health.v1 check of a server, for a container's HEALTHCHECK
// and for scripts. Exit 0 when SERVING, 1 when not (unreachable, loading, draining), 2 for a bad
// address. Without ADDR: SM4DEPTH_LISTEN (the address the server in the same container listens
// on, a wildcard host read as 127.0.0.1), else 127.0.0.1:50051.
#ifndef SM4DEPTH_CLIENT_CLI_HEALTH_COMMAND_H_
#define SM4DEPTH_CLIENT_CLI_HEALTH_COMMAND_H_

#include <CLI/CLI.hpp>

#include <functional>
#include <string>

namespace sm4depth::cli {

std::function<int()> AddHealthCommand(CLI::App& app);

// "0.0.0.0:50051" -> "127.0.0.1:50051", "[::]:1" -> "[::1]:1", ":1" -> "127.0.0.1:1"; other
// addresses unchanged.
std::string LocalAddressFor(const std::string& listen);

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_HEALTH_COMMAND_H_
