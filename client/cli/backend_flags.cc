#include "backend_flags.h"

#include <cmath>
#include <iostream>

#include "absl/strings/str_cat.h"
#include "flag_checks.h"
#include "sm4depth/embedded.h"

namespace sm4depth::cli {

void SecurityFlags::Add(CLI::App* cmd, CLI::Option* server) {
  std::vector<CLI::Option*> added = {
      cmd->add_flag("--tls", tls, "TLS to the server, its certificate checked against the "
                                  "system's roots (implied by the other --tls-* flags)"),
      cmd->add_option("--tls-ca", tls_ca, "PEM roots the server's certificate must chain to"),
      cmd->add_option("--tls-cert", tls_cert, "PEM client certificate (mTLS), with --tls-key"),
      cmd->add_option("--tls-key", tls_key, "PEM private key of --tls-cert"),
      cmd->add_option("--tls-server-name", tls_server_name,
                      "the name the server's certificate must carry (default: the host given)"),
      cmd->add_option("--token-file", token_file,
                      "file whose first line is the bearer token the server expects (needs TLS)"),
  };
  if (server != nullptr) {
    for (CLI::Option* o : added) o->needs(server);
  }
}

void SecurityFlags::Apply(ClientOptions* o) const {
  o->tls.enabled = tls;
  o->tls.ca_file = tls_ca;
  o->tls.cert_file = tls_cert;
  o->tls.key_file = tls_key;
  o->tls.server_name = tls_server_name;
  o->token_file = token_file;
}

void BackendFlags::Add(CLI::App* cmd) {
  std::vector<CLI::Option*> local = weights.Add(cmd);
  auto* batch = cmd->add_option("--max-batch-size", max_batch_size,
                                "in process: frames per network pass")
                    ->check(WholeNumber(1, 64))
                    ->capture_default_str();
  local.push_back(batch);
  // 40 MP refused 48-200 MP phone photos in image and video, and only infer could raise it.
  cmd->add_option("--max-frame-pixels", max_frame_pixels,
                  "refuse stills (and, in process, field-of-view windows) with more pixels; a "
                  "server applies its own --max-frame-pixels")
      ->check(WholeNumber(1))
      ->capture_default_str();
  auto* srv = cmd->add_option(
      "--server", server,
      "HOST:PORT[,HOST:PORT...] of sm4depth-server (streams spread over the SERVING ones); "
      "default: run the network in this process");
  for (CLI::Option* o : local) srv->excludes(o);
  security.Add(cmd, srv);
  cmd->add_option("--connect-timeout", connect_timeout_s,
                  "seconds to wait for a SERVING server (at the start and after losing one)")
      ->check(NumberAbove(0))
      ->capture_default_str();
  cmd->add_option("--max-message-bytes", max_message_bytes,
                  "largest gRPC message either way (1 MiB to 2 GiB); default: the server's "
                  "own --max-message-bytes, as it advertises it")
      ->check(WholeNumber(int64_t{1} << 20, (int64_t{1} << 31) - 1))
      ->needs(srv);
  cmd->add_option("--window", window, "frames in flight (sent, not yet written)")
      ->check(WholeNumber(1, 256))
      ->capture_default_str();
  cmd->add_option("--transport", transport,
                  "how frames travel: raw (pixels) or png, both lossless; jpeg changes the pixels")
      ->check(CLI::IsMember({"raw", "png", "jpeg"}))
      ->capture_default_str();
  cmd->add_option("--jpeg-quality", jpeg_quality,
                  "send frames as JPEG of this quality (1-100), for thin links: lossy")
      ->check(WholeNumber(1, 100));
  cmd->add_option("--wire-depth", wire_depth,
                  "depth encoding on the wire: float32 (exact) or float16 (half the bytes)")
      ->check(CLI::IsMember({"float32", "float16"}))
      ->capture_default_str();
  cmd->add_flag("--flip-tta", flip_tta, "average with the mirrored image (authors' TTA; 2x work)");
}

absl::Status BackendFlags::Validate() const {
  if (jpeg_quality != 0 && transport == "png") {
    return absl::InvalidArgumentError("--jpeg-quality sends JPEG; it cannot go with --transport png");
  }
  return absl::OkStatus();
}

SessionOptions BackendFlags::Session() const {
  SessionOptions o;
  o.window = window;
  FrameRequestOptions& r = o.request;
  r.transport = *ParseFrameTransport(jpeg_quality != 0 ? "jpeg" : transport);
  r.jpeg_quality = jpeg_quality != 0 ? jpeg_quality : 95;
  r.wire_encoding = wire_depth == "float16" ? DepthEncoding::kFloat16 : DepthEncoding::kFloat32;
  r.flip_tta = flip_tta;
  r.output_frame = OutputFrame::kOriginal;
  return o;
}

absl::StatusOr<std::unique_ptr<DepthBackend>> BackendFlags::Build() const {
  if (absl::Status st = Validate(); !st.ok()) return st;
  if (!server.empty()) {
    ClientOptions o;
    o.targets = server;
    // Clamped (a year): --connect-timeout 1e10 overflowed the clock's deadline into the past.
    o.connect_timeout = std::chrono::milliseconds(
        static_cast<int64_t>(std::min(connect_timeout_s, kLongestWaitS) * 1000));
    o.max_message_bytes = max_message_bytes;
    security.Apply(&o);
    auto client = DepthClient::Create(o);
    if (!client.ok()) return client.status();
    return std::unique_ptr<DepthBackend>(std::move(*client));
  }
  auto model = weights.Build();
  if (!model.ok()) return model.status();
  EmbeddedOptions eo;
  eo.max_batch_size = max_batch_size;
  eo.max_frame_pixels = max_frame_pixels;
  return CreateEmbeddedBackend(std::shared_ptr<DepthModel>(std::move(*model)), eo);
}

absl::StatusOr<std::pair<std::unique_ptr<DepthBackend>, BackendInfo>> StartBackend(
    const BackendFlags& flags) {
  auto backend = flags.Build();
  if (!backend.ok()) return backend.status();
  auto info = (*backend)->Describe();
  if (!info.ok()) return info.status();
  std::cerr << "sm4depth: " << DescribeBackend(*info) << "\n";
  return std::make_pair(std::move(*backend), std::move(*info));
}

std::string DescribeBackend(const BackendInfo& info) {
  return absl::StrCat(info.where, ": ", info.variant.empty() ? "?" : info.variant,
                      info.random_weights ? " (RANDOM WEIGHTS: depth values are meaningless)" : "",
                      " on ", info.device, ", ", info.precision);
}

}  // namespace sm4depth::cli
