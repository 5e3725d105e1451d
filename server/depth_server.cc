#include "depth_server.h"

#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <limits>
#include <system_error>

#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <grpcpp/resource_quota.h>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "fault_injection.h"
#include "sm4depth/checkpoint.h"
#include "spdlog/spdlog.h"

namespace sm4depth::server {

namespace {
// TRAP: a flag in microseconds or milliseconds becomes nanoseconds (Duration), and above about
// 292 years the product overflows: --max-queue-delay-us 9223372036854775807 meant no delay at
// all, and --shutdown-grace-ms 9223372036854775807 no grace (every frame cancelled at once). A
// year is as good as no limit.
constexpr int64_t kYearMs = int64_t{365} * 24 * 3600 * 1000;
constexpr int64_t kYearUs = kYearMs * 1000;
}  // namespace

namespace {

// Why gRPC could not listen, for the one-line error: gRPC only logs it (its error text names
// the system call deep inside). Bind the address once ourselves and say what the system said.
// The path of a unix: listen address (unix:PATH, unix:///PATH); "" for any other.
std::string UnixSocketPath(const std::string& listen) {
  if (!absl::StartsWith(listen, "unix:")) return "";
  std::string path = listen.substr(5);
  if (absl::StartsWith(path, "//")) path = path.substr(2);
  return path;
}

// TRAP: gRPC unlinks a unix socket's path before it binds its own, so a second server on the
// path took it over: new clients reached it, and the first served on, unreachable for good. A
// path some process accepts connections on is refused, as a port in use is; a stale socket
// (nobody accepts) is replaced.
absl::Status UnixSocketFree(const std::string& listen, const std::string& path) {
  struct stat st {};
  if (::lstat(path.c_str(), &st) != 0 || !S_ISSOCK(st.st_mode)) return absl::OkStatus();
  sockaddr_un addr{};
  addr.sun_family = AF_UNIX;
  if (path.size() >= sizeof(addr.sun_path)) return absl::OkStatus();  // gRPC refuses it
  std::memcpy(addr.sun_path, path.c_str(), path.size());
  const int fd = ::socket(AF_UNIX, SOCK_STREAM, 0);
  if (fd < 0) return absl::OkStatus();
  const bool taken = ::connect(fd, reinterpret_cast<const sockaddr*>(&addr), sizeof(addr)) == 0;
  ::close(fd);
  if (!taken) return absl::OkStatus();
  return absl::UnavailableError(absl::StrCat("cannot listen on ", listen, ": ",
                                             std::strerror(EADDRINUSE),
                                             " (another server accepts connections there)"));
}

std::string WhyNoBind(const std::string& listen) {
  if (const std::string path = UnixSocketPath(listen); !path.empty()) {
    // It said "a TCP address is needed" for a directory that does not exist.
    std::string dir = std::filesystem::path(path).parent_path().string();
    if (dir.empty()) dir = ".";
    if (::access(dir.c_str(), W_OK) != 0) {
      return absl::StrCat("cannot make a socket in ", dir, ": ", std::strerror(errno));
    }
    return "see the log above";
  }
  auto address = ResolveForBinding("--listen", listen);
  if (!address.ok()) return std::string(address.status().message());
  std::string why = "see the log above";
  const int fd = ::socket(address->family, SOCK_STREAM, 0);
  if (fd >= 0) {
    const int one = 1;
    ::setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));  // as gRPC binds
    if (::bind(fd, reinterpret_cast<const sockaddr*>(&address->addr), address->length) != 0) {
      why = std::strerror(errno);
    }
    ::close(fd);
  }
  return why;
}

}  // namespace

DepthServer::DepthServer(const ServerOptions& options) : options_(options) {}

absl::StatusOr<std::unique_ptr<DepthServer>> DepthServer::Start(const ServerOptions& options) {
  auto policy = ParseDropPolicy(options.drop_policy);
  if (!policy.ok()) return policy.status();
  auto precision = ParsePrecision(options.precision);
  if (!precision.ok()) return precision.status();
  // Every numeric limit by its flag, in one table: the message names the one flag that is
  // wrong, what it takes and what it got (one message that listed every limit left the user to
  // find the wrong one).
  const ServerOptions& o = options;
  constexpr int64_t kNone = std::numeric_limits<int64_t>::max();
  const struct {
    const char* flag;
    int64_t value, min, max;
    const char* note;
  } ranges[] = {
      {"--threads", o.threads, 0, kMaxThreads, " (0: one per core)"},
      {"--preprocess-threads", o.preprocess_threads, 1, kMaxThreads, ""},
      {"--max-batch-size", o.max_batch_size, 1, 64, ""},
      {"--max-queue-delay-us", o.max_queue_delay_us, 0, kNone, ""},
      {"--max-queue-frames", o.max_queue_frames, 1, kNone, ""},
      {"--max-inflight-per-stream", o.max_inflight_per_stream, 1, kNone, ""},
      {"--max-frame-pixels", o.max_frame_pixels, 1, kNone, ""},
      {"--max-message-bytes", o.max_message_bytes, int64_t{1} << 20, (int64_t{1} << 31) - 1,
       " (1 MiB to 2 GiB)"},
      {"--shutdown-grace-ms", o.shutdown_grace_ms, 0, kNone, ""},
      {"--max-streams", o.max_streams, 1, kNone, ""},
      {"--max-streams-per-connection", o.max_streams_per_connection, 1, kNone, ""},
      {"--keepalive-min-ping-interval-ms", o.keepalive_min_ping_interval_ms, 1, kNone, ""},
      {"--keepalive-max-ping-strikes", o.keepalive_max_ping_strikes, 1, kNone,
       " (gRPC takes 0 for no limit)"},
      {"--max-connection-idle-ms", o.max_connection_idle_ms, 1, kNone, ""},
      {"--max-connection-age-ms", o.max_connection_age_ms, 1, kNone, ""},
      {"--max-connection-age-grace-ms", o.max_connection_age_grace_ms, 0, kNone, ""},
      {"--handshake-timeout-ms", o.handshake_timeout_ms, 1, kNone, ""},
      {"--grpc-max-threads", o.grpc_max_threads, 2, kNone, ""},
      {"--grpc-memory-bytes", o.grpc_memory_bytes, int64_t{64} << 20, kNone, " (64 MiB)"},
  };
  for (const auto& r : ranges) {
    if (r.value >= r.min && r.value <= r.max) continue;
    return absl::InvalidArgumentError(
        r.max == kNone ? absl::StrFormat("%s must be at least %d%s, got %d", r.flag, r.min, r.note,
                                         r.value)
                       : absl::StrFormat("%s must be in %d..%d%s, got %d", r.flag, r.min, r.max,
                                         r.note, r.value));
  }
  {
    // Device and precision refused at start-up, before anything listens or loads.
    ModelOptions mo;
    mo.device = options.device;
    mo.precision = *precision;
    mo.threads = options.threads;
    mo.cuda_graphs = options.cuda_graphs;
    if (absl::Status st = CheckModelOptions(mo); !st.ok()) return st;
  }
  if (options.grpc_memory_bytes < 2 * options.max_message_bytes) {
    // One message read and one written at a time at the least; fewer fails every large frame.
    return absl::InvalidArgumentError(
        "--grpc-memory-bytes must be at least twice --max-message-bytes");
  }
  if (options.keepalive_min_ping_interval_ms >= kClientKeepaliveTimeMs) {
    // limits.h: the client library pings every kClientKeepaliveTimeMs; a minimum above it would
    // answer every client's keepalive with GOAWAY too_many_pings.
    return absl::InvalidArgumentError(absl::StrCat(
        "--keepalive-min-ping-interval-ms must be below the client library's ping interval (",
        kClientKeepaliveTimeMs, " ms)"));
  }
  // Addresses before anything listens: a bad --metrics-listen must not start gRPC first.
  auto listen = ParseListenAddress("--listen", options.listen);
  if (!listen.ok()) return listen.status();
  if (!options.metrics_listen.empty()) {
    auto metrics = ParseListenAddress("--metrics-listen", options.metrics_listen);
    if (!metrics.ok()) return metrics.status();
    auto wildcard = [](const std::string& host) {
      return host.empty() || host == "0.0.0.0" || host == "::";
    };
    // One address by two names (localhost and 127.0.0.1) is one address too.
    auto same_address = [&] {
      auto a = ResolveForBinding("--listen", options.listen);
      auto b = ResolveForBinding("--metrics-listen", options.metrics_listen);
      return a.ok() && b.ok() && a->family == b->family && a->length == b->length &&
             std::memcmp(&a->addr, &b->addr, a->length) == 0;
    };
    if (!listen->unix_socket && !metrics->unix_socket && listen->port != 0 &&
        listen->port == metrics->port &&
        (listen->host == metrics->host || wildcard(listen->host) || wildcard(metrics->host) ||
         same_address())) {
      return absl::InvalidArgumentError(absl::StrCat(
          "--metrics-listen ", options.metrics_listen, " and --listen ", options.listen,
          " are the same port: give the metrics another one"));
    }
  }
  auto credentials = MakeServerCredentials(options.security, options.listen);
  if (!credentials.ok()) return credentials.status();
  if (options.checkpoint.empty() == options.random_weights.empty()) {
    return absl::InvalidArgumentError(
        "give exactly one of --checkpoint (the authors' best_ckpt or a safetensors file) and "
        "--random-weights VARIANT[:SEED]");
  }
  if (!options.checkpoint.empty()) {
    // Fail fast on a bad file; the heavy load happens in the background.
    auto summary = InspectCheckpoint(options.checkpoint);
    if (!summary.ok()) return summary.status();
  } else if (absl::Status st = DepthModel::CheckRandomSpec(options.random_weights); !st.ok()) {
    return st;  // before listening ("tiny:abc" was refused after the port was bound)
  }

  std::unique_ptr<DepthServer> server(new DepthServer(options));
  SchedulerOptions so;
  so.max_batch_size = options.max_batch_size;
  so.max_queue_delay = std::chrono::microseconds(std::min(options.max_queue_delay_us, kYearUs));
  so.max_queue_frames = options.max_queue_frames;
  so.max_inflight_per_stream = options.max_inflight_per_stream;
  so.drop_policy = *policy;
  ServiceLimits limits;
  limits.max_frame_pixels = options.max_frame_pixels;
  limits.max_message_bytes = options.max_message_bytes;
  limits.max_streams = options.max_streams;
  try {
    server->core_ =
        std::make_unique<ServiceCore>(so, limits, options.preprocess_threads, &server->metrics_);
  } catch (const std::system_error& e) {
    // TRAP: a thread that cannot start throws (uncaught, it aborted the server): a container's
    // limit on processes, or --preprocess-threads near that limit.
    return absl::ResourceExhaustedError(absl::StrCat(
        "cannot start ", options.preprocess_threads, " preprocessing threads: ", e.what()));
  }
  server->service_ = std::make_unique<DepthServiceImpl>(server->core_.get(), kServerVersion);

  grpc::EnableDefaultHealthCheckService(true);
  if (options.reflection) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  // Trap: gRPC listens with SO_REUSEPORT by default, so a second server on a port in use
  // "starts" and the kernel splits new connections between the two (a stale server with an old
  // checkpoint would answer half the streams). Off: the second one fails to bind.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  builder.AddListeningPort(options.listen, credentials->credentials, &server->port_);
  builder.SetMaxReceiveMessageSize(static_cast<int>(options.max_message_bytes));
  builder.SetMaxSendMessageSize(static_cast<int>(options.max_message_bytes));
  // Keepalive as the client library pings (limits.h), and its enforcement: a client that pings
  // more often than the minimum gets `strikes` warnings, then GOAWAY too_many_pings.
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIME_MS, kServerKeepaliveTimeMs);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, kKeepaliveTimeoutMs);
  builder.AddChannelArgument(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MIN_RECV_PING_INTERVAL_WITHOUT_DATA_MS,
                             static_cast<int>(options.keepalive_min_ping_interval_ms));
  builder.AddChannelArgument(GRPC_ARG_HTTP2_MAX_PING_STRIKES, options.keepalive_max_ping_strikes);
  // Connections: streams multiplexed on one, how long one may sit idle, and a maximum age after
  // which the server sends GOAWAY (clients reconnect, re-resolving names: replicas added by an
  // autoscaler get streams). Streams open at GOAWAY continue for the grace, which must be
  // longer than a stream (a video); one still open after it is cut, and the client library
  // re-sends its unanswered frames on a new stream.
  builder.AddChannelArgument(GRPC_ARG_MAX_CONCURRENT_STREAMS, options.max_streams_per_connection);
  builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_IDLE_MS,
                             static_cast<int>(std::min<int64_t>(options.max_connection_idle_ms, INT32_MAX)));
  builder.AddChannelArgument(GRPC_ARG_MAX_CONNECTION_AGE_MS,
                             static_cast<int>(std::min<int64_t>(options.max_connection_age_ms, INT32_MAX)));
  builder.AddChannelArgument(
      GRPC_ARG_MAX_CONNECTION_AGE_GRACE_MS,
      static_cast<int>(std::min<int64_t>(options.max_connection_age_grace_ms, INT32_MAX)));
  // A connection that has not finished its TLS (or HTTP/2) handshake by then is closed.
  builder.AddChannelArgument(GRPC_ARG_SERVER_HANDSHAKE_TIMEOUT_MS,
                             static_cast<int>(std::min<int64_t>(options.handshake_timeout_ms, INT32_MAX)));
  // gRPC's own memory (transport buffers, metadata) and threads, bounded.
  grpc::ResourceQuota quota("sm4depth-server");
  quota.Resize(static_cast<size_t>(options.grpc_memory_bytes));
  quota.SetMaxThreads(options.grpc_max_threads);
  builder.SetResourceQuota(quota);
  builder.RegisterService(server->service_.get());
  if (const std::string path = UnixSocketPath(options.listen); !path.empty()) {
    if (absl::Status st = UnixSocketFree(options.listen, path); !st.ok()) return st;
  }
  server->grpc_server_ = builder.BuildAndStart();
  if (!server->grpc_server_ || server->port_ == 0) {
    return absl::UnavailableError(
        absl::StrCat("cannot listen on ", options.listen, ": ", WhyNoBind(options.listen)));
  }
  server->SetHealth(false);

  if (!options.metrics_listen.empty()) {
    ServiceCore* core = server->core_.get();
    const std::atomic<bool>* tls_ok = &server->tls_ok_;
    server->metrics_server_ = std::make_unique<MetricsHttpServer>(
        &server->metrics_, [core, tls_ok] { return core->serving() && tls_ok->load(); });
    auto port = server->metrics_server_->Start(options.metrics_listen);
    if (!port.ok()) {
      server->Shutdown();
      return port.status();
    }
    server->metrics_port_ = *port;
  }
  // TRAP: tests and scripts read the port from this line's "(port N), metrics on port M".
  spdlog::info("listening on {} (port {}), metrics {}", options.listen, server->port_,
               options.metrics_listen.empty() ? "off"
                                              : absl::StrCat("on port ", server->metrics_port_));
  spdlog::info("transport: {}", credentials->description);
  server->announced_ = true;
  server->loader_ = std::thread([s = server.get()] { s->LoadModel(); });
  if (credentials->tls) server->tls_monitor_ = std::thread([s = server.get()] { s->MonitorTls(); });
  return server;
}

void DepthServer::SetHealth(bool serving) {
  if (!grpc_server_) return;
  serving = serving && tls_ok_.load();
  if (auto* health = grpc_server_->GetHealthCheckService()) {
    health->SetServingStatus(serving);
    health->SetServingStatus(kHealthServiceName, serving);
  }
}

void DepthServer::MonitorTls() {
  const auto interval = std::chrono::seconds(options_.security.tls_reload_interval_s);
  std::unique_lock<std::mutex> lock(mu_);
  while (!cv_.wait_for(lock, interval, [&] { return shut_down_.load(); })) {
    lock.unlock();
    const absl::Status files = CheckTlsFiles(options_.security);
    lock.lock();
    if (shut_down_.load() || files.ok() == tls_ok_.load()) continue;
    tls_ok_.store(files.ok());
    if (!files.ok()) {
      spdlog::error("the TLS files no longer serve: {}; NOT_SERVING until they do (new "
                    "connections fail their handshake meanwhile)",
                    std::string(files.message()));
    } else {
      spdlog::info("the TLS files serve again");
    }
    SetHealth(core_->serving());
  }
}

void DepthServer::LoadModel() {
  ModelOptions mo;
  mo.device = options_.device;
  mo.threads = options_.threads;
  mo.precision = *ParsePrecision(options_.precision);
  mo.cuda_graphs = options_.cuda_graphs;
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<std::unique_ptr<DepthModel>> model =
      options_.checkpoint.empty() ? DepthModel::CreateRandom(options_.random_weights, mo)
                                  : DepthModel::Load(options_.checkpoint, mo);
  absl::Status status = model.status();
  if (status.ok() && options_.warmup) {
    spdlog::info("warming up batch sizes 1..{}", options_.max_batch_size);
    // Asked between batch sizes: SIGTERM during a long warm-up stops it (the server then
    // exits 0 within one batch; it waited out every batch size before).
    status = (*model)->Warmup(options_.max_batch_size, [this] { return shut_down_.load(); });
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  SM4DEPTH_FAULT_POINT(kInstall, uint64_t{0});
  bool serving = false;
  if (status.ok()) {
    const ModelInfo info = (*model)->info();
    if (info.cuda_graphs) {
      spdlog::info("CUDA graphs: {} batch sizes captured", (*model)->captured_cuda_graphs());
      if (const std::string why = (*model)->cuda_graph_error(); !why.empty()) {
        spdlog::warn("CUDA graph capture failed, that batch size runs eagerly: {}", why);
      }
    }
    {
      // TRAP: checked and installed under mu_, which Shutdown takes to set shut_down_: the
      // server serves before its shutdown or never. Checked without it, a SIGTERM between the
      // check and the install left the serving gauge at 1 and the health SERVING after
      // Shutdown had set NOT_SERVING.
      std::lock_guard<std::mutex> lock(mu_);
      if (!shut_down_.load()) {
        metrics_.model_labels = {{"variant", info.variant},
                                 {"device", info.device},
                                 {"precision", PrecisionName(info.precision)},
                                 {"random_weights", info.random_weights ? "true" : "false"}};
        core_->InstallModel(std::shared_ptr<DepthModel>(std::move(*model)));
        SetHealth(true);
        serving = true;
      }
    }
    if (serving) {
      if (info.random_weights) {
        spdlog::warn("serving a randomly initialised network ({}): depth values are meaningless",
                     info.source);
      }
      spdlog::info("SERVING {} ({:.1f} M parameters) on {} after {:.1f} s", info.variant,
                   info.parameters / 1e6, info.device, seconds);
    } else {
      status = absl::CancelledError("the server shut down before the model served");
    }
  }
  if (absl::IsCancelled(status)) {
    spdlog::info("model loading stopped: {}", std::string(status.message()));
  } else if (!status.ok()) {
    spdlog::error("model loading failed: {}", std::string(status.message()));
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    load_finished_ = true;
    load_status_ = status;
  }
  cv_.notify_all();
}

absl::Status DepthServer::WaitUntilServing(std::chrono::milliseconds timeout) {
  std::unique_lock<std::mutex> lock(mu_);
  if (!cv_.wait_for(lock, timeout, [&] { return load_finished_; })) {
    return absl::DeadlineExceededError("the model is still loading");
  }
  return load_status_;
}

absl::Status DepthServer::load_status() const {
  std::lock_guard<std::mutex> lock(mu_);
  return load_status_;
}

void DepthServer::Shutdown() {
  {
    std::lock_guard<std::mutex> lock(mu_);  // against LoadModel's install (see there)
    if (shut_down_.exchange(true)) return;
  }
  cv_.notify_all();  // the TLS monitor
  if (tls_monitor_.joinable()) tls_monitor_.join();
  if (announced_) spdlog::info("shutting down: NOT_SERVING, finishing frames in flight");
  SetHealth(false);
  if (core_) {
    core_->StopServing("the server is shutting down");
    if (!core_->Drain(std::chrono::milliseconds(std::min(options_.shutdown_grace_ms, kYearMs)))) {
      spdlog::warn("frames still in flight after {} ms; cancelling them",
                   options_.shutdown_grace_ms);
    }
  }
  if (grpc_server_) {
    // Answers already computed are written; streams still open are then cancelled.
    grpc_server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  }
  if (loader_.joinable()) loader_.join();
  if (core_) core_->Stop();
  if (metrics_server_) metrics_server_->Stop();
  if (announced_) spdlog::info("stopped");
}

DepthServer::~DepthServer() {
  Shutdown();
  if (grpc_server_) grpc_server_->Wait();
}

}  // namespace sm4depth::server
