// The in-process back end: the server's ServiceCore (worker pool, scheduler, device thread)
// without gRPC. A session is a FrameOwner on it, like a server stream; answers come back from
// the worker pool in any order and the ordered session hands them over in send order.
#include <chrono>

#include "absl/strings/str_cat.h"
#include "depth_service.h"
#include "metrics.h"
#include "ordered_session.h"
#include "sm4depth/embedded.h"

namespace sm4depth {
namespace {

using client_internal::OrderedSession;

// What the back end and its sessions share; sessions keep it alive.
struct EmbeddedCore {
  server::ServiceMetrics metrics;
  std::unique_ptr<server::ServiceCore> core;
  std::shared_ptr<DepthModel> model;
  int64_t max_frame_pixels = 0;
  ~EmbeddedCore() {
    if (core) core->Stop();
  }
};

class EmbeddedSession final : public OrderedSession {
 public:
  EmbeddedSession(std::shared_ptr<EmbeddedCore> shared, SessionOptions options)
      : OrderedSession(std::move(options)), shared_(std::move(shared)),
        owner_(std::make_shared<Owner>()), stream_id_(shared_->core->NextStreamId()) {
    owner_->session = this;
    owner_->core = shared_->core.get();
  }
  ~EmbeddedSession() override {
    Cancel();
    std::lock_guard<std::mutex> lock(owner_->mu);
    owner_->session = nullptr;  // frames still running are released by the core alone
  }

 private:
  class Owner : public server::FrameOwner {
   public:
    void OnFrameDone(const std::shared_ptr<server::FrameState>& frame) override {
      {
        std::lock_guard<std::mutex> lock(mu);
        if (session) {
          const uint64_t sequence = frame->frame_id;  // read before the response is moved
          session->Answer(sequence, std::move(frame->response));
        }
      }
      core->Release(frame);
    }
    void OnFrameAdmitted() override {}  // no reads to resume: Send's window is the bound

    std::mutex mu;
    EmbeddedSession* session = nullptr;  // guarded by mu
    server::ServiceCore* core = nullptr;
  };

  void OnFrameAdded(uint64_t sequence, std::shared_ptr<const v1::DepthRequest> request) override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      auto it = slots_.find(sequence);
      if (it != slots_.end()) it->second.attempts = 1;
    }
    const auto now = std::chrono::steady_clock::now();
    // As the server does (it overflowed here: the largest timeout expired the frame at once).
    auto frame = std::make_shared<server::FrameState>(
        owner_, stream_id_, now, server::FrameDeadline(std::nullopt, now, request->timeout_us()),
        &shared_->metrics);
    frame->SetRequest(*request);
    shared_->core->Submit(frame, &stabilization_);
  }
  void OnClosing() override {}
  void OnCancelled() override { shared_->core->CancelStream(stream_id_); }

  std::shared_ptr<EmbeddedCore> shared_;
  std::shared_ptr<Owner> owner_;
  const uint64_t stream_id_;
  server::StreamStabilization stabilization_;
};

class EmbeddedBackend final : public DepthBackend {
 public:
  explicit EmbeddedBackend(std::shared_ptr<EmbeddedCore> shared) : shared_(std::move(shared)) {}

  absl::StatusOr<std::unique_ptr<DepthSession>> OpenSession(
      const SessionOptions& options) override {
    if (options.window < 1) {
      return absl::InvalidArgumentError(
          absl::StrCat("session window must be at least 1, got ", options.window));
    }
    return std::unique_ptr<DepthSession>(new EmbeddedSession(shared_, options));
  }

  absl::StatusOr<DepthResult> Estimate(const DepthFrame& frame,
                                       const FrameRequestOptions& options) override {
    SessionOptions so;
    so.window = 1;
    so.request = options;
    EmbeddedSession session(shared_, so);
    auto sent = session.Send(frame, SendMode::kBlock);
    if (!sent.ok()) return sent.status();
    if (absl::Status st = session.Close(); !st.ok()) return st;
    std::optional<DepthResult> r = session.Next();
    if (!r) return absl::InternalError("the frame was not answered");
    if (!r->ok()) return r->status;
    return std::move(*r);
  }

  absl::StatusOr<BackendInfo> Describe() override {
    const ModelInfo& m = shared_->model->info();
    BackendInfo b;
    b.where = "in process";
    b.variant = m.variant;
    b.random_weights = m.random_weights;
    b.weights_source = m.source;
    b.device = m.device;
    b.precision = PrecisionName(m.precision);
    b.max_inflight_per_stream = shared_->core->scheduler_options().max_inflight_per_stream;
    b.max_frame_pixels = shared_->max_frame_pixels;
    b.max_batch_size = shared_->core->scheduler_options().max_batch_size;
    for (double x : m.range_domain_upper_bounds_m) {
      b.range_domain_upper_bounds_m.push_back(static_cast<float>(x));
    }
    return b;
  }

 private:
  std::shared_ptr<EmbeddedCore> shared_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<DepthBackend>> CreateEmbeddedBackend(
    std::shared_ptr<DepthModel> model, const EmbeddedOptions& options) {
  if (!model) return absl::InvalidArgumentError("no model");
  if (options.max_batch_size < 1 || options.max_batch_size > 64) {
    return absl::InvalidArgumentError("max batch size must be 1..64");
  }
  if (options.preprocess_threads < 1) {
    return absl::InvalidArgumentError("preprocess threads must be at least 1");
  }
  auto shared = std::make_shared<EmbeddedCore>();
  server::SchedulerOptions so;
  so.max_batch_size = options.max_batch_size;
  // A batch of one never waits; larger batches wait a little for company.
  so.max_queue_delay = options.max_batch_size == 1 ? std::chrono::microseconds(0)
                                                   : std::chrono::microseconds(5000);
  // The sessions' windows bound what is in flight; the scheduler only orders it.
  so.max_queue_frames = 1024;
  so.max_inflight_per_stream = 1024;
  so.drop_policy = server::DropPolicy::kBlock;
  server::ServiceLimits limits;
  limits.max_frame_pixels = options.max_frame_pixels;
  limits.max_message_bytes = 0;  // no wire in process: any answer fits
  shared->core = std::make_unique<server::ServiceCore>(so, limits, options.preprocess_threads,
                                                       &shared->metrics);
  shared->model = model;
  shared->max_frame_pixels = options.max_frame_pixels;
  shared->core->InstallModel(std::move(model));
  return std::unique_ptr<DepthBackend>(new EmbeddedBackend(std::move(shared)));
}

absl::StatusOr<std::unique_ptr<DepthBackend>> CreateEmbeddedBackend(
    const EmbeddedOptions& options) {
  if (options.checkpoint.empty() == options.random_weights.empty()) {
    return absl::InvalidArgumentError(
        "give exactly one of a checkpoint and random weights (VARIANT[:SEED])");
  }
  absl::StatusOr<std::unique_ptr<DepthModel>> model =
      options.checkpoint.empty() ? DepthModel::CreateRandom(options.random_weights, options.model)
                                 : DepthModel::Load(options.checkpoint, options.model);
  if (!model.ok()) return model.status();
  return CreateEmbeddedBackend(std::shared_ptr<DepthModel>(std::move(*model)), options);
}

}  // namespace sm4depth
