#include "metrics.h"

#include <arpa/inet.h>
#include <netdb.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <cmath>
#include <cstring>
#include <functional>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace sm4depth::server {

Histogram::Histogram(std::vector<double> upper_bounds)
    : bounds_(std::move(upper_bounds)),
      buckets_(new std::atomic<uint64_t>[bounds_.size() + 1]) {
  for (size_t i = 0; i <= bounds_.size(); ++i) buckets_[i].store(0);
}

void Histogram::Observe(double v) {
  size_t i = 0;
  while (i < bounds_.size() && v > bounds_[i]) ++i;
  buckets_[i].fetch_add(1, std::memory_order_relaxed);
  double old = sum_.load(std::memory_order_relaxed);
  while (!sum_.compare_exchange_weak(old, old + v, std::memory_order_relaxed)) {
  }
  count_.fetch_add(1, std::memory_order_relaxed);
}

Histogram::Snapshot Histogram::snapshot() const {
  Snapshot s;
  s.bounds = bounds_;
  uint64_t running = 0;
  for (size_t i = 0; i <= bounds_.size(); ++i) {
    running += buckets_[i].load(std::memory_order_relaxed);
    s.cumulative.push_back(running);
  }
  s.sum = sum_.load(std::memory_order_relaxed);
  s.count = count_.load(std::memory_order_relaxed);
  return s;
}

Counter& CounterFamily::With(const std::string& label_value) {
  std::lock_guard<std::mutex> lock(mu_);
  auto& c = counters_[label_value];
  if (!c) c = std::make_unique<Counter>();
  return *c;
}

std::map<std::string, double> CounterFamily::values() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::map<std::string, double> v;
  for (const auto& [k, c] : counters_) v[k] = c->value();
  return v;
}

namespace {

std::vector<double> SecondsBuckets() {
  return {0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30};
}

void Header(std::string* out, const char* name, const char* type, const char* help) {
  absl::StrAppend(out, "# HELP ", name, " ", help, "\n# TYPE ", name, " ", type, "\n");
}

std::string Num(double v) {
  if (std::isinf(v)) return v > 0 ? "+Inf" : "-Inf";
  return absl::StrFormat("%.9g", v);
}

std::string Escape(const std::string& s) {
  std::string out;
  for (char c : s) {
    if (c == '\\' || c == '"') out.push_back('\\');
    if (c == '\n') {
      out += "\\n";
      continue;
    }
    out.push_back(c);
  }
  return out;
}

void RenderFamily(std::string* out, const char* name, const char* label, const char* help,
                  const CounterFamily& f) {
  Header(out, name, "counter", help);
  for (const auto& [k, v] : f.values()) {
    absl::StrAppend(out, name, "{", label, "=\"", Escape(k), "\"} ", Num(v), "\n");
  }
}

void RenderScalar(std::string* out, const char* name, const char* type, const char* help,
                  double v) {
  Header(out, name, type, help);
  absl::StrAppend(out, name, " ", Num(v), "\n");
}

void RenderHistogram(std::string* out, const char* name, const char* help, const Histogram& h) {
  Header(out, name, "histogram", help);
  Histogram::Snapshot s = h.snapshot();
  for (size_t i = 0; i < s.bounds.size(); ++i) {
    absl::StrAppend(out, name, "_bucket{le=\"", Num(s.bounds[i]), "\"} ", s.cumulative[i], "\n");
  }
  absl::StrAppend(out, name, "_bucket{le=\"+Inf\"} ", s.cumulative.back(), "\n");
  absl::StrAppend(out, name, "_sum ", Num(s.sum), "\n", name, "_count ", s.count, "\n");
}

}  // namespace

ServiceMetrics::ServiceMetrics()
    : batch_frames({1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64}),
      queue_seconds(SecondsBuckets()),
      preprocess_seconds(SecondsBuckets()),
      inference_seconds(SecondsBuckets()),
      postprocess_seconds(SecondsBuckets()),
      total_seconds(SecondsBuckets()) {}

std::string ServiceMetrics::RenderPrometheus() const {
  std::string out;
  RenderFamily(&out, "sm4depth_frames_total", "status",
               "Frames answered, by final status (ok or the gRPC status name).", frames);
  Header(&out, "sm4depth_frames_dropped_total", "counter",
         "Frames answered without running, by reason (drop policy, deadline, cancellation).");
  if (dropped_frames) {
    for (const auto& [reason, v] : dropped_frames()) {
      absl::StrAppend(&out, "sm4depth_frames_dropped_total{reason=\"", reason, "\"} ", Num(v),
                      "\n");
    }
  }
  RenderScalar(&out, "sm4depth_batches_total", "counter", "Batches run by the network.",
               batches.value());
  RenderHistogram(&out, "sm4depth_batch_frames", "Frames per batch.", batch_frames);
  RenderHistogram(&out, "sm4depth_queue_seconds",
                  "Admission to the start of the frame's batch.", queue_seconds);
  RenderHistogram(&out, "sm4depth_preprocess_seconds", "Decoding and FOV alignment.",
                  preprocess_seconds);
  RenderHistogram(&out, "sm4depth_inference_seconds", "The network's run of a batch.",
                  inference_seconds);
  RenderHistogram(&out, "sm4depth_postprocess_seconds", "Mapping back and encoding a frame.",
                  postprocess_seconds);
  RenderHistogram(&out, "sm4depth_frame_seconds", "Receipt to answer, per frame.",
                  total_seconds);
  RenderScalar(&out, "sm4depth_streams_active", "gauge", "Open streams.", streams_active.value());
  RenderScalar(&out, "sm4depth_frames_in_flight", "gauge", "Frames received, not yet answered.",
               frames_in_flight.value());
  RenderScalar(&out, "sm4depth_serving", "gauge", "1 when the model is loaded and warmed up.",
               serving.value());
  RenderScalar(&out, "sm4depth_stream_states_created_total", "counter",
               "Per-stream states created.", stream_states_created.value());
  RenderScalar(&out, "sm4depth_stream_states_released_total", "counter",
               "Per-stream states released.", stream_states_released.value());
  RenderScalar(&out, "sm4depth_frame_states_created_total", "counter",
               "Per-frame states created.", frame_states_created.value());
  RenderScalar(&out, "sm4depth_frame_states_released_total", "counter",
               "Per-frame states released.", frame_states_released.value());
  Header(&out, "sm4depth_model_info", "gauge", "The loaded model (labels), always 1.");
  std::string labels;
  for (const auto& [k, v] : model_labels) {
    absl::StrAppend(&labels, labels.empty() ? "" : ",", k, "=\"", Escape(v), "\"");
  }
  absl::StrAppend(&out, "sm4depth_model_info{", labels, "} 1\n");
  return out;
}

MetricsHttpServer::MetricsHttpServer(const ServiceMetrics* metrics, std::function<bool()> serving)
    : metrics_(metrics), serving_(std::move(serving)) {}

MetricsHttpServer::~MetricsHttpServer() { Stop(); }

absl::StatusOr<int> MetricsHttpServer::Start(const std::string& listen) {
  const size_t colon = listen.rfind(':');
  int port = 0;
  if (colon == std::string::npos || !absl::SimpleAtoi(listen.substr(colon + 1), &port) ||
      port < 0 || port > 65535) {
    return absl::InvalidArgumentError(
        absl::StrCat("--metrics-listen must be HOST:PORT, got '", listen, "'"));
  }
  std::string host = listen.substr(0, colon);
  if (host.size() >= 2 && host.front() == '[') host = host.substr(1, host.size() - 2);
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  hints.ai_flags = AI_PASSIVE | AI_NUMERICSERV;
  addrinfo* res = nullptr;
  const std::string port_text = std::to_string(port);
  if (int rc = ::getaddrinfo(host.empty() ? nullptr : host.c_str(), port_text.c_str(), &hints, &res);
      rc != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("--metrics-listen ", listen, ": ", ::gai_strerror(rc)));
  }
  int fd = ::socket(res->ai_family, SOCK_STREAM | SOCK_CLOEXEC, 0);
  int one = 1;
  ::setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof(one));
  if (fd < 0 || ::bind(fd, res->ai_addr, res->ai_addrlen) != 0 || ::listen(fd, 16) != 0) {
    int err = errno;
    ::freeaddrinfo(res);
    if (fd >= 0) ::close(fd);
    return absl::UnavailableError(
        absl::StrCat("cannot listen on ", listen, " for metrics: ", std::strerror(err)));
  }
  ::freeaddrinfo(res);
  sockaddr_storage bound{};
  socklen_t len = sizeof(bound);
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&bound), &len);
  const int bound_port =
      bound.ss_family == AF_INET6
          ? ntohs(reinterpret_cast<sockaddr_in6*>(&bound)->sin6_port)
          : ntohs(reinterpret_cast<sockaddr_in*>(&bound)->sin_port);
  fd_ = fd;
  thread_ = std::thread([this] { Loop(); });
  return bound_port;
}

void MetricsHttpServer::Loop() {
  while (!stopping_.load()) {
    pollfd p{fd_, POLLIN, 0};
    if (::poll(&p, 1, 200) <= 0) continue;
    int c = ::accept4(fd_, nullptr, nullptr, SOCK_CLOEXEC);
    if (c < 0) continue;
    timeval tv{2, 0};
    ::setsockopt(c, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv));
    std::string request;
    char buf[2048];
    while (request.find("\r\n\r\n") == std::string::npos && request.size() < 16384) {
      ssize_t n = ::recv(c, buf, sizeof(buf), 0);
      if (n <= 0) break;
      request.append(buf, static_cast<size_t>(n));
    }
    std::string status = "404 Not Found", type = "text/plain", body = "not found\n";
    if (request.rfind("GET ", 0) != 0 && request.rfind("HEAD ", 0) != 0) {
      status = "405 Method Not Allowed";
      body = "only GET\n";
    } else {
      const size_t sp = request.find(' ');
      const std::string path = request.substr(sp + 1, request.find(' ', sp + 1) - sp - 1);
      if (path == "/metrics") {
        status = "200 OK";
        type = "text/plain; version=0.0.4; charset=utf-8";
        body = metrics_->RenderPrometheus();
      } else if (path == "/healthz") {
        const bool ok = serving_();
        status = ok ? "200 OK" : "503 Service Unavailable";
        body = ok ? "SERVING\n" : "NOT_SERVING\n";
      }
    }
    std::string response = absl::StrCat("HTTP/1.1 ", status, "\r\nContent-Type: ", type,
                                        "\r\nContent-Length: ", body.size(),
                                        "\r\nConnection: close\r\n\r\n", body);
    size_t off = 0;
    while (off < response.size()) {
      ssize_t n = ::send(c, response.data() + off, response.size() - off, MSG_NOSIGNAL);
      if (n <= 0) break;
      off += static_cast<size_t>(n);
    }
    ::close(c);
  }
}

void MetricsHttpServer::Stop() {
  stopping_.store(true);
  if (thread_.joinable()) thread_.join();
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

}  // namespace sm4depth::server
