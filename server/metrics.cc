#include "metrics.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <microhttpd.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <functional>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "security.h"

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
  RenderScalar(&out, "sm4depth_gathered_batches_total", "counter",
               "Batches whose inputs did not lie side by side in the input ring and were copied "
               "into one tensor.",
               gathered_batches.value());
  const InputBuffers inputs = input_buffers ? input_buffers() : InputBuffers{};
  RenderScalar(&out, "sm4depth_input_buffer_allocations_total", "counter",
               "Network input buffers allocated (the input ring counts once); flat in a steady "
               "state.",
               inputs.allocations);
  RenderScalar(&out, "sm4depth_input_ring_misses_total", "counter",
               "Frames whose slot in the input ring was still out, aligned into a pooled buffer.",
               inputs.ring_misses);
  RenderScalar(&out, "sm4depth_input_cached_bytes", "gauge",
               "Input buffers given back and held for reuse, in bytes.", inputs.cached_bytes);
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
  RenderScalar(&out, "sm4depth_streams_refused_total", "counter",
               "Streams refused at --max-streams.", streams_refused.value());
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
  // Only once a model serves (it said `sm4depth_model_info{} 1` while none was loaded).
  if (!model_labels.empty()) absl::StrAppend(&out, "sm4depth_model_info{", labels, "} 1\n");
  return out;
}

// ---- HTTP: GNU libmicrohttpd ----------------------------------------------------------------
// One internal thread over epoll: an idle or slow connection costs a socket, never the thread
// (the hand-written loop served one connection at a time, so one client that never finished
// its request header delayed every scrape, and 18 of them made /metrics time out). Bounded:
// kMaxConnections at once, kConnectionTimeoutS idle, kMaxRequestBytes per connection.

namespace {

constexpr unsigned kMaxConnections = 1024;

// TRAP: 1024 held connections were the whole of a container's usual open-file limit (1024):
// gRPC's accept then failed with EMFILE and never took a connection again, while /healthz
// still said SERVING. So the metrics endpoint takes at most a quarter of the process's limit
// (server_main raises the soft limit to the hard one first), leaving the rest to gRPC, the
// checkpoint and the logs.
unsigned ConnectionLimit() {
  rlimit r{};
  if (::getrlimit(RLIMIT_NOFILE, &r) != 0 || r.rlim_cur == RLIM_INFINITY) return kMaxConnections;
  return static_cast<unsigned>(
      std::clamp<rlim_t>(r.rlim_cur / 4, 16, static_cast<rlim_t>(kMaxConnections)));
}
constexpr unsigned kConnectionTimeoutS = 5;
constexpr size_t kMaxRequestBytes = 16 * 1024;
constexpr unsigned kBacklog = 256;

MHD_Result Reply(MHD_Connection* c, unsigned status, const std::string& type,
                 const std::string& body) {
  MHD_Response* r = MHD_create_response_from_buffer(body.size(), const_cast<char*>(body.data()),
                                                    MHD_RESPMEM_MUST_COPY);
  if (r == nullptr) return MHD_NO;
  MHD_add_response_header(r, MHD_HTTP_HEADER_CONTENT_TYPE, type.c_str());
  // One request per connection, as before: scrapers and probes that read to the end of the
  // stream (curl, the tests' clients) see it end; a scrape every few seconds gains nothing from
  // keep-alive.
  MHD_add_response_header(r, MHD_HTTP_HEADER_CONNECTION, "close");
  const MHD_Result queued = MHD_queue_response(c, status, r);
  MHD_destroy_response(r);
  return queued;
}

MHD_Result Handle(void* cls, MHD_Connection* c, const char* url, const char* method,
                  const char* /*version*/, const char* /*upload_data*/, size_t* upload_data_size,
                  void** request_state) {
  const std::string m = method;
  if (m != MHD_HTTP_METHOD_GET && m != MHD_HTTP_METHOD_HEAD) {
    *upload_data_size = 0;  // a body is not read: the answer closes the connection
    return Reply(c, MHD_HTTP_METHOD_NOT_ALLOWED, "text/plain", "only GET\n");
  }
  if (*request_state == nullptr) {  // headers only so far: answer on the next call
    static int headers_seen;
    *request_state = &headers_seen;
    return MHD_YES;
  }
  const MetricsHttpServer::Page page = static_cast<const MetricsHttpServer*>(cls)->Get(url);
  return Reply(c, page.status, page.content_type, page.body);
}

}  // namespace

MetricsHttpServer::Page MetricsHttpServer::Get(const std::string& path) const {
  Page page;
  if (path == "/metrics") {
    page.status = MHD_HTTP_OK;
    page.content_type = "text/plain; version=0.0.4; charset=utf-8";
    page.body = metrics_->RenderPrometheus();
  } else if (path == "/healthz") {
    const bool ok = serving_();
    page.status = ok ? MHD_HTTP_OK : MHD_HTTP_SERVICE_UNAVAILABLE;
    page.body = ok ? "SERVING\n" : "NOT_SERVING\n";
  }
  return page;
}

MetricsHttpServer::MetricsHttpServer(const ServiceMetrics* metrics, std::function<bool()> serving)
    : metrics_(metrics), serving_(std::move(serving)) {}

MetricsHttpServer::~MetricsHttpServer() { Stop(); }

absl::StatusOr<int> MetricsHttpServer::Start(const std::string& listen) {
  auto bind = ResolveForBinding("--metrics-listen", listen);
  if (!bind.ok()) return bind.status();
  const int port = bind->port;
  unsigned flags = MHD_USE_INTERNAL_POLLING_THREAD | MHD_USE_EPOLL | MHD_USE_ITC;
  // Both families on [::], as gRPC listens there (MHD_USE_IPv6 alone was IPv6 only: a scrape
  // of 127.0.0.1 was refused).
  if (bind->family == AF_INET6) flags |= MHD_USE_DUAL_STACK;
  sockaddr_storage addr = bind->addr;
  errno = 0;
  daemon_ = MHD_start_daemon(
      flags, 0, nullptr, nullptr, &Handle, this,
      MHD_OPTION_SOCK_ADDR, reinterpret_cast<sockaddr*>(&addr),
      MHD_OPTION_LISTEN_BACKLOG_SIZE, kBacklog,
      MHD_OPTION_CONNECTION_LIMIT, ConnectionLimit(),
      MHD_OPTION_CONNECTION_TIMEOUT, kConnectionTimeoutS,
      MHD_OPTION_CONNECTION_MEMORY_LIMIT, kMaxRequestBytes,
      MHD_OPTION_END);
  if (daemon_ == nullptr) {
    const int err = errno;
    return absl::UnavailableError(absl::StrCat("cannot listen on ", listen, " for metrics",
                                               err != 0 ? ": " : "",
                                               err != 0 ? std::strerror(err) : ""));
  }
  const MHD_DaemonInfo* info = MHD_get_daemon_info(daemon_, MHD_DAEMON_INFO_BIND_PORT);
  return info != nullptr ? static_cast<int>(info->port) : port;
}

void MetricsHttpServer::Stop() {
  if (daemon_ != nullptr) MHD_stop_daemon(daemon_);
  daemon_ = nullptr;
}

}  // namespace sm4depth::server
