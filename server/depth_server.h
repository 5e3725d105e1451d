// The whole server: gRPC (service, health, reflection), the service core, model loading and
// warm-up, the metrics endpoint, and the graceful stop. main() and the tests both use it.
#ifndef SM4DEPTH_SERVER_DEPTH_SERVER_H_
#define SM4DEPTH_SERVER_DEPTH_SERVER_H_

#include <grpcpp/server.h>

#include <atomic>
#include <chrono>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "absl/status/statusor.h"
#include "depth_service.h"
#include "metrics.h"
#include "scheduler.h"
#include "security.h"

namespace sm4depth::server {

inline constexpr char kServerVersion[] = "sm4depth-server 0.1.0";
inline constexpr char kHealthServiceName[] = "sm4depth.v1.DepthService";

struct ServerOptions {
  std::string listen = "0.0.0.0:50051";
  std::string checkpoint;      // or
  std::string random_weights;  // VARIANT[:SEED]
  std::string device = "cpu";
  std::string precision = "fp32";
  bool cuda_graphs = false;    // CUDA: capture each batch size's forward (ModelOptions)
  int threads = 0;             // the network's intra-op threads; 0: one per core
  int preprocess_threads = 2;  // decode, alignment and postprocessing workers
  int max_batch_size = 4;
  int64_t max_queue_delay_us = 5000;
  int max_queue_frames = 64;
  int max_inflight_per_stream = 4;
  std::string drop_policy = "block";
  std::string metrics_listen;  // empty: no metrics endpoint
  int64_t max_frame_pixels = kDefaultMaxFramePixels;
  int64_t max_message_bytes = kDefaultMaxMessageBytes;
  bool reflection = false;
  bool warmup = true;
  int64_t shutdown_grace_ms = 30000;

  SecurityOptions security;
  // Abuse limits (docs/SECURITY.md says what each protects).
  int max_streams = 256;                  // open streams, over all connections
  int max_streams_per_connection = 32;    // HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS
  int64_t keepalive_min_ping_interval_ms = kServerMinPingIntervalMs;
  int keepalive_max_ping_strikes = 2;     // pings too early, then GOAWAY too_many_pings
  int64_t max_connection_idle_ms = 30 * 60 * 1000;
  int64_t max_connection_age_ms = 30 * 60 * 1000;        // then GOAWAY: clients reconnect
  int64_t max_connection_age_grace_ms = 6 * 3600 * 1000;  // streams still open may finish
  int64_t handshake_timeout_ms = 10000;
  int64_t grpc_memory_bytes = int64_t{4} << 30;  // gRPC's resource quota: buffers
  int grpc_max_threads = 256;                    // gRPC's resource quota: threads
};

class DepthServer {
 public:
  // Checks the options (and that the checkpoint is readable), starts listening, and loads and
  // warms up the model in the background; health is NOT_SERVING until then.
  static absl::StatusOr<std::unique_ptr<DepthServer>> Start(const ServerOptions& options);
  ~DepthServer();

  int port() const { return port_; }
  int metrics_port() const { return metrics_port_; }
  ServiceCore& core() { return *core_; }
  ServiceMetrics& metrics() { return metrics_; }

  // Blocks until the model serves or its loading failed.
  absl::Status WaitUntilServing(std::chrono::milliseconds timeout);
  // Set when model loading failed (the server then never serves).
  absl::Status load_status() const;

  // Graceful stop: NOT_SERVING, refuse new frames, finish those in flight (up to the grace
  // period), then shut gRPC down. Idempotent.
  void Shutdown();

 private:
  explicit DepthServer(const ServerOptions& options);
  void LoadModel();
  // With TLS: checks the files every --tls-reload-interval-s, as gRPC's watcher reloads them.
  void MonitorTls();
  // `serving`, and the TLS files usable (tls_ok_).
  void SetHealth(bool serving);

  ServerOptions options_;
  ServiceMetrics metrics_;
  std::unique_ptr<ServiceCore> core_;
  std::unique_ptr<DepthServiceImpl> service_;
  std::unique_ptr<grpc::Server> grpc_server_;
  std::unique_ptr<MetricsHttpServer> metrics_server_;
  int port_ = 0;
  int metrics_port_ = 0;
  std::thread loader_;
  std::thread tls_monitor_;
  // TRAP: a renewal that put a certificate of another key (or garbage) in place made gRPC's
  // watcher fail every new handshake, while health and /healthz stayed SERVING, so the
  // orchestrator kept routing clients to a server none could reach. False while the files on
  // disk do not form a pair: NOT_SERVING until they do again.
  std::atomic<bool> tls_ok_{true};
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool load_finished_ = false;
  absl::Status load_status_;
  std::atomic<bool> shut_down_{false};
  // After "listening on": Shutdown logs only then, so a Start that fails says one line.
  bool announced_ = false;
};

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_DEPTH_SERVER_H_
