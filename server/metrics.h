// Counters, gauges and histograms in the Prometheus text format, plus the HTTP endpoint that
// serves them. Lock-free on the hot path (atomics); labelled families take a mutex on first
// use of a label only.
#ifndef SM4DEPTH_SERVER_METRICS_H_
#define SM4DEPTH_SERVER_METRICS_H_

#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

struct MHD_Daemon;

namespace sm4depth::server {

class Counter {
 public:
  void Add(double v = 1) {
    double old = value_.load(std::memory_order_relaxed);
    while (!value_.compare_exchange_weak(old, old + v, std::memory_order_relaxed)) {
    }
  }
  double value() const { return value_.load(std::memory_order_relaxed); }

 private:
  std::atomic<double> value_{0};
};

class Gauge {
 public:
  void Set(double v) { value_.store(v, std::memory_order_relaxed); }
  void Add(double v) {
    double old = value_.load(std::memory_order_relaxed);
    while (!value_.compare_exchange_weak(old, old + v, std::memory_order_relaxed)) {
    }
  }
  double value() const { return value_.load(std::memory_order_relaxed); }

 private:
  std::atomic<double> value_{0};
};

class Histogram {
 public:
  explicit Histogram(std::vector<double> upper_bounds);
  void Observe(double v);
  struct Snapshot {
    std::vector<double> bounds;
    std::vector<uint64_t> cumulative;  // per bound, then +Inf
    double sum = 0;
    uint64_t count = 0;
  };
  Snapshot snapshot() const;

 private:
  std::vector<double> bounds_;
  std::unique_ptr<std::atomic<uint64_t>[]> buckets_;  // bounds_.size() + 1
  std::atomic<double> sum_{0};
  std::atomic<uint64_t> count_{0};
};

// A family of counters by one label value (e.g. reason).
class CounterFamily {
 public:
  Counter& With(const std::string& label_value);
  std::map<std::string, double> values() const;

 private:
  mutable std::mutex mu_;
  std::map<std::string, std::unique_ptr<Counter>> counters_;
};

// Every metric of the service, named once here.
struct ServiceMetrics {
  ServiceMetrics();
  CounterFamily frames;          // sm4depth_frames_total{status} (final status of every frame)
  // sm4depth_frames_dropped_total{reason}: read from the scheduler at scrape time.
  std::function<std::map<std::string, double>()> dropped_frames;
  // The model's input buffers (InputPool), read at scrape time: buffers allocated so far
  // (sm4depth_input_buffer_allocations_total), frames whose ring slot was still out
  // (sm4depth_input_ring_misses_total), bytes held for reuse (sm4depth_input_cached_bytes).
  struct InputBuffers {
    double allocations = 0, ring_misses = 0, cached_bytes = 0;
  };
  std::function<InputBuffers()> input_buffers;
  Counter batches;               // sm4depth_batches_total
  Counter gathered_batches;      // sm4depth_gathered_batches_total (inputs copied together)
  Histogram batch_frames;        // sm4depth_batch_frames
  Histogram queue_seconds, preprocess_seconds, inference_seconds, postprocess_seconds,
      total_seconds;
  Gauge streams_active;          // sm4depth_streams_active
  Counter streams_refused;       // sm4depth_streams_refused_total (over --max-streams)
  Gauge frames_in_flight;        // sm4depth_frames_in_flight
  Gauge serving;                 // sm4depth_serving (1 after warm-up)
  Counter stream_states_created, stream_states_released;
  Counter frame_states_created, frame_states_released;
  std::map<std::string, std::string> model_labels;  // sm4depth_model_info{...} 1

  std::string RenderPrometheus() const;
};

// GET /metrics (Prometheus text) and /healthz over HTTP/1.1, on GNU libmicrohttpd (one epoll
// thread; idle and slow connections bounded in number, time and request size). Any other path
// is 404, any other method 405.
class MetricsHttpServer {
 public:
  MetricsHttpServer(const ServiceMetrics* metrics, std::function<bool()> serving);
  ~MetricsHttpServer();
  // "host:port"; port 0 picks a free one. Returns the bound port.
  absl::StatusOr<int> Start(const std::string& listen);
  void Stop();

  // The answer to GET `path`.
  struct Page {
    unsigned status = 404;
    std::string content_type = "text/plain";
    std::string body = "not found\n";
  };
  Page Get(const std::string& path) const;

 private:
  const ServiceMetrics* metrics_;
  std::function<bool()> serving_;
  struct MHD_Daemon* daemon_ = nullptr;
};

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_METRICS_H_
