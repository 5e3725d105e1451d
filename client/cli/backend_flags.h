// The flags every streaming command shares: where depth comes from (the network in process,
// by default, or --server HOST:PORT[,HOST:PORT...]) and how frames travel.
#ifndef SM4DEPTH_CLIENT_CLI_BACKEND_FLAGS_H_
#define SM4DEPTH_CLIENT_CLI_BACKEND_FLAGS_H_

#include <CLI/CLI.hpp>

#include <memory>
#include <string>
#include <utility>

#include "absl/status/statusor.h"
#include "sm4depth/client.h"
#include "sm4depth/limits.h"
#include "flag_checks.h"
#include "weights_flags.h"

namespace sm4depth::cli {

// How a client reaches a server: TLS, a client certificate (mTLS), a bearer token. Every
// command that talks to a server takes these.
struct SecurityFlags {
  bool tls = false;
  std::string tls_ca, tls_cert, tls_key, tls_server_name, token_file;

  // Each flag needs `server` when given (null: the command always talks to a server).
  void Add(CLI::App* cmd, CLI::Option* server = nullptr);
  void Apply(ClientOptions* options) const;
};

struct BackendFlags {
  WeightsFlags weights;
  SecurityFlags security;
  std::string server;
  double connect_timeout_s = 20;
  int64_t max_message_bytes = 0;  // 0: the server's, as it advertises it
  int max_batch_size = 1;
  // Stills read (and in process, the field-of-view windows computed); a server applies its own.
  int64_t max_frame_pixels = kDefaultMaxFramePixels;
  // Session
  int window = 4;
  std::string transport = "raw";
  int jpeg_quality = 0;  // set: JPEG at this quality (an explicit opt-in)
  std::string wire_depth = "float32";
  bool flip_tta = false;

  void Add(CLI::App* cmd);
  // Checks the values (InvalidArgument) without building anything.
  absl::Status Validate() const;
  // The files it reads (checkpoint, TLS and token files), for DistinctFiles.
  std::vector<FileFlag> InputFiles() const {
    return {{"the checkpoint", weights.checkpoint}, {"--tls-ca", security.tls_ca},
            {"--tls-cert", security.tls_cert},      {"--tls-key", security.tls_key},
            {"--token-file", security.token_file}};
  }
  // The server client, or the network loaded in this process.
  absl::StatusOr<std::unique_ptr<DepthBackend>> Build() const;
  SessionOptions Session() const;
};

// "in process: tiny (RANDOM WEIGHTS) on cpu, fp32" and the like.
std::string DescribeBackend(const BackendInfo& info);

// Builds the backend and describes it on stderr once it answers (a server: once SERVING).
absl::StatusOr<std::pair<std::unique_ptr<DepthBackend>, BackendInfo>> StartBackend(
    const BackendFlags& flags);

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_BACKEND_FLAGS_H_
