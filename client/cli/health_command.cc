#include "health_command.h"

#include <chrono>
#include <cstdlib>
#include <iostream>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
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
  const auto timeout = std::chrono::milliseconds(
      static_cast<int64_t>(std::min(flags.timeout_s, kLongestWaitS) * 1000));
  // Each server of a list on its own, at once: "a,b: SERVING" said so when only one of them
  // was (a client of the list needs one), which hid the others.
  const std::vector<std::string> targets = absl::StrSplit(address, ',');
  std::vector<std::unique_ptr<DepthClient>> clients;
  for (const std::string& target : targets) {
    ClientOptions options;
    options.targets = target;
    options.connect_timeout = timeout;
    options.call_timeout = timeout;
    flags.security.Apply(&options);
    auto client = DepthClient::Create(options);
    if (!client.ok()) return Fail(client.status());
    clients.push_back(std::move(*client));
  }
  std::vector<absl::Status> serving(clients.size());
  std::vector<std::thread> waits;
  for (size_t i = 0; i < clients.size(); ++i) {
    waits.emplace_back([&, i] { serving[i] = clients[i]->WaitForServing(timeout); });
  }
  for (std::thread& t : waits) t.join();
  int code = kExitOk;
  for (size_t i = 0; i < targets.size(); ++i) {
    if (serving[i].ok()) {
      if (!flags.quiet) std::cout << targets[i] << ": SERVING\n";
    } else {
      std::cerr << "sm4depth: " << serving[i].message() << "\n";
      code = kExitRuntimeFailure;  // never 2: a probe tells "not healthy" from "bad address"
    }
  }
  return code;
}

}  // namespace

std::function<int()> AddHealthCommand(CLI::App& app) {
  auto flags = std::make_shared<HealthFlags>();
  CLI::App* cmd = app.add_subcommand(
      "health", "check a server's grpc.health.v1 status (exit 0 SERVING, 1 not serving)");
  cmd->add_option("address", flags->address,
                  "HOST:PORT, or a list HOST:PORT,HOST:PORT (each checked: exit 0 when all are "
                  "SERVING); default: SM4DEPTH_LISTEN with a wildcard host as 127.0.0.1, else "
                  "127.0.0.1:50051");
  cmd->add_option("--timeout", flags->timeout_s, "seconds to wait for SERVING")
      ->check(NumberAbove(0))
      ->capture_default_str();
  cmd->add_flag("-q,--quiet", flags->quiet, "print nothing when SERVING");
  flags->security.Add(cmd);
  return [flags] { return RunHealth(*flags); };
}

}  // namespace sm4depth::cli
