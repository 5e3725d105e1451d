#include "health_command.h"

#include <chrono>
#include <cstdlib>
#include <iostream>
#include <memory>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "backend_flags.h"
#include "exit_codes.h"
#include "flag_checks.h"
#include "sm4depth/client.h"

namespace sm4depth::cli {

std::string LocalAddressFor(const std::string& listen) {
  for (const char* wildcard : {"0.0.0.0:", "*:", ":"}) {
    if (absl::StartsWith(listen, wildcard)) {
      return absl::StrCat("127.0.0.1:", listen.substr(std::string(wildcard).size()));
    }
  }
  if (absl::StartsWith(listen, "[::]:")) return absl::StrCat("[::1]:", listen.substr(5));
  return listen;
}

namespace {

struct HealthFlags {
  std::string address;
  double timeout_s = 3;
  bool quiet = false;
  SecurityFlags security;
};

int RunHealth(const HealthFlags& flags) {
  std::string address = flags.address;
  if (address.empty()) {
    const char* listen = std::getenv("SM4DEPTH_LISTEN");
    address = listen != nullptr && *listen != '\0' ? LocalAddressFor(listen) : "127.0.0.1:50051";
  }
  ClientOptions options;
  options.targets = address;
  const auto timeout = std::chrono::milliseconds(
      static_cast<int64_t>(std::min(flags.timeout_s, kLongestWaitS) * 1000));
  options.connect_timeout = timeout;
  options.call_timeout = timeout;
  flags.security.Apply(&options);
  auto client = DepthClient::Create(options);
  if (!client.ok()) return Fail(client.status());
  absl::Status serving = (*client)->WaitForServing(timeout);
  if (!serving.ok()) {
    std::cerr << "sm4depth: " << serving.message() << "\n";
    return kExitRuntimeFailure;  // never 2: a probe tells "not healthy" from "bad address" only
  }
  if (!flags.quiet) std::cout << address << ": SERVING\n";
  return kExitOk;
}

}  // namespace

std::function<int()> AddHealthCommand(CLI::App& app) {
  auto flags = std::make_shared<HealthFlags>();
  CLI::App* cmd = app.add_subcommand(
      "health", "check a server's grpc.health.v1 status (exit 0 SERVING, 1 not serving)");
  cmd->add_option("address", flags->address,
                  "HOST:PORT (default: SM4DEPTH_LISTEN with a wildcard host as 127.0.0.1, else "
                  "127.0.0.1:50051)");
  cmd->add_option("--timeout", flags->timeout_s, "seconds to wait for SERVING")
      ->check(NumberAbove(0))
      ->capture_default_str();
  cmd->add_flag("-q,--quiet", flags->quiet, "print nothing when SERVING");
  flags->security.Add(cmd);
  return [flags] { return RunHealth(*flags); };
}

}  // namespace sm4depth::cli
