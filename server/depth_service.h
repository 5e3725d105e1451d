// The gRPC side of the service: one small reactor per stream (and per unary call) that never
// blocks, feeding frames to the scheduler and writing answers back in arrival order. The
// model runs behind the scheduler's BatchExecutor; decoding, alignment and postprocessing run
// on the worker pool.
#ifndef SM4DEPTH_SERVER_DEPTH_SERVICE_H_
#define SM4DEPTH_SERVER_DEPTH_SERVICE_H_

#include <atomic>
#include <memory>
#include <mutex>
#include <string>

#include "frame_processing.h"
#include "metrics.h"
#include "scheduler.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/v1/depth_service.grpc.pb.h"
#include "thread_pool.h"

namespace sm4depth::server {

struct ServiceLimits {
  int64_t max_frame_pixels = kDefaultMaxFramePixels;
  // The largest gRPC message: a frame whose answer would be larger fails alone, before it runs.
  // 0: no message (in process).
  int64_t max_message_bytes = kDefaultMaxMessageBytes;
  // Open streams over all connections (0: no limit); with max_inflight_per_stream it bounds
  // the frames in flight in total. A stream over it is refused RESOURCE_EXHAUSTED at once.
  int max_streams = 0;
};

class FrameState;

// A frame's deadline: the earlier of its call's and `timeout_us` after its arrival (0 or over
// a year: no limit of its own). The server's streams and unary calls and the in-process
// back end all take it from here.
std::optional<SteadyTime> FrameDeadline(std::optional<SteadyTime> call_deadline,
                                        SteadyTime arrival, int64_t timeout_us);

// Whoever answers a frame: a stream or a unary call.
class FrameOwner {
 public:
  virtual ~FrameOwner() = default;
  // The frame's response is final (OK or an error). Exactly once per frame.
  virtual void OnFrameDone(const std::shared_ptr<FrameState>& frame) = 0;
  // A frame that was held by the block policy has been admitted: read the next one.
  virtual void OnFrameAdmitted() = 0;
};

// Per-frame state (counted in the metrics, so tests can prove none leaks).
class FrameState : public ScheduledFrame {
 public:
  FrameState(std::weak_ptr<FrameOwner> owner, uint64_t stream_id, SteadyTime arrival,
             std::optional<SteadyTime> deadline, ServiceMetrics* metrics);
  ~FrameState() override;

  // Sets the request, keeping the fields the answer echoes (Complete never reads request:
  // preprocessing may still be reading it when a cancellation ends the frame).
  void SetRequest(v1::DepthRequest r) {
    request = std::move(r);
    frame_id = request.frame_id();
    timestamp_us = request.timestamp_us();
  }

  const std::weak_ptr<FrameOwner> owner;
  v1::DepthRequest request;
  uint64_t frame_id = 0;
  int64_t timestamp_us = 0;
  v1::DepthResponse response;
  PreparedFrame prepared;
  int64_t preprocess_us = 0;
  int64_t inference_us = 0;
  int64_t postprocess_us = 0;
  uint32_t batch_size = 0;
  // The stream's stabiliser (null: not stabilised); used on the device thread only.
  std::shared_ptr<VideoStabilizer> stabilizer;
  bool done = false;  // guarded by the owner's lock
  std::atomic<bool> completed{false};
  std::atomic<bool> released{false};

 private:
  ServiceMetrics* metrics_;
};

// Everything the calls share: scheduler, worker pool, model, metrics, limits, serving state.
class ServiceCore : public FrameSink, public BatchExecutor {
 public:
  ServiceCore(const SchedulerOptions& scheduler_options, const ServiceLimits& limits,
              int preprocess_threads, ServiceMetrics* metrics);
  ~ServiceCore() override;

  // Serving starts when the warmed-up model is installed; stops at shutdown.
  void InstallModel(std::shared_ptr<DepthModel> model);
  bool serving() const { return serving_.load(); }
  void StopServing(const std::string& why);
  std::shared_ptr<DepthModel> model() const;

  uint64_t NextStreamId() { return next_stream_id_.fetch_add(1); }
  // A place for one more stream under limits().max_streams; CloseStream gives it back.
  bool TryOpenStream();
  void CloseStream() { open_streams_.fetch_sub(1); }
  // A new frame from its owner. kHeld: the owner waits for OnFrameAdmitted before reading on.
  // `stabilization` is the owner's stream's (frame_processing.h); a frame whose options it
  // refuses is answered at once with the reason (kRejected).
  Admission Submit(const std::shared_ptr<FrameState>& frame,
                   StreamStabilization* stabilization = nullptr);
  // The owner has delivered (or dropped) the frame's answer.
  void Release(const std::shared_ptr<FrameState>& frame);
  void CancelStream(uint64_t stream_id) { scheduler_.CancelStream(stream_id); }
  // Ends a frame with an error status (or, for OK, with the response as filled).
  void Complete(const std::shared_ptr<FrameState>& frame, const absl::Status& status);

  // Graceful stop: no new frames; waits for queued and running ones.
  bool Drain(Duration timeout);
  void Stop();

  ServiceMetrics& metrics() { return *metrics_; }
  const ServiceLimits& limits() const { return limits_; }
  const SchedulerOptions& scheduler_options() const { return scheduler_.options(); }
  SchedulerStats scheduler_stats() const { return scheduler_.stats(); }

  // FrameSink
  void OnFrameEnded(const FramePtr& frame, const absl::Status& reason) override;
  void OnFrameQueued(const FramePtr& frame) override;
  // BatchExecutor
  void Execute(Batch batch) override;

 private:
  void Preprocess(const std::shared_ptr<FrameState>& frame);

  ServiceLimits limits_;
  ServiceMetrics* metrics_;
  SteadyClock clock_;
  Scheduler scheduler_;
  ThreadPool pool_;
  mutable std::mutex model_mu_;
  std::shared_ptr<DepthModel> model_;
  std::atomic<bool> serving_{false};
  std::string not_serving_reason_ = "the model is loading";
  std::atomic<uint64_t> next_stream_id_{1};
  std::atomic<int> open_streams_{0};
  std::atomic<bool> stopped_{false};
};

class DepthServiceImpl final : public v1::DepthService::CallbackService {
 public:
  DepthServiceImpl(ServiceCore* core, std::string server_version)
      : core_(core), server_version_(std::move(server_version)) {}

  grpc::ServerBidiReactor<v1::DepthRequest, v1::DepthResponse>* StreamDepth(
      grpc::CallbackServerContext* context) override;
  grpc::ServerUnaryReactor* EstimateDepth(grpc::CallbackServerContext* context,
                                          const v1::DepthRequest* request,
                                          v1::DepthResponse* response) override;
  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext* context,
                                         const v1::GetModelInfoRequest* request,
                                         v1::ModelInfo* response) override;

 private:
  ServiceCore* core_;
  std::string server_version_;
};

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_DEPTH_SERVICE_H_
