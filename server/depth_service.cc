#include "depth_service.h"

#include <chrono>
#include <deque>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "fault_injection.h"
#include "spdlog/spdlog.h"

namespace sm4depth::server {
namespace {

using std::chrono::duration_cast;
using std::chrono::microseconds;

int64_t Micros(Duration d) { return duration_cast<microseconds>(d).count(); }

std::string StatusName(absl::StatusCode code) {
  return absl::AsciiStrToLower(absl::StatusCodeToString(code));
}

// The call's deadline on the steady clock, when it has a finite one.
std::optional<SteadyTime> CallDeadline(const grpc::CallbackServerContext* context) {
  const auto deadline = context->deadline();
  const auto now = std::chrono::system_clock::now();
  if (deadline - now > std::chrono::hours(24 * 365)) return std::nullopt;
  return std::chrono::steady_clock::now() +
         duration_cast<std::chrono::steady_clock::duration>(deadline - now);
}

}  // namespace

std::optional<SteadyTime> FrameDeadline(std::optional<SteadyTime> call_deadline,
                                        SteadyTime arrival, int64_t timeout_us) {
  std::optional<SteadyTime> d = call_deadline;
  // Over a year is no limit. Trap: arrival + microseconds(INT64_MAX) overflowed the clock's
  // nanoseconds and came out in the past, so "no limit" sent as the largest value expired the
  // frame at once.
  constexpr int64_t kNoLimitUs = int64_t{365} * 24 * 3600 * 1000000;
  if (timeout_us > 0 && timeout_us < kNoLimitUs) {
    SteadyTime t = arrival + microseconds(timeout_us);
    d = d ? std::min(*d, t) : t;
  }
  return d;
}

FrameState::FrameState(std::weak_ptr<FrameOwner> frame_owner, uint64_t stream_id,
                       SteadyTime arrival, std::optional<SteadyTime> deadline,
                       ServiceMetrics* metrics)
    : ScheduledFrame(stream_id, arrival, deadline), owner(std::move(frame_owner)),
      metrics_(metrics) {
  metrics_->frame_states_created.Add();
  metrics_->frames_in_flight.Add(1);
}

FrameState::~FrameState() { metrics_->frame_states_released.Add(); }

// ---- ServiceCore ---------------------------------------------------------------------------

ServiceCore::ServiceCore(const SchedulerOptions& scheduler_options, const ServiceLimits& limits,
                         int preprocess_threads, ServiceMetrics* metrics)
    : limits_(limits), metrics_(metrics), scheduler_(scheduler_options, &clock_, this),
      pool_(preprocess_threads) {
  metrics_->dropped_frames = [this] {
    const SchedulerStats s = scheduler_.stats();
    return std::map<std::string, double>{
        {"queue_full", static_cast<double>(s.dropped_queue_full)},
        {"stream_limit", static_cast<double>(s.dropped_stream_limit)},
        {"superseded", static_cast<double>(s.superseded)},
        {"deadline", static_cast<double>(s.expired)},
        {"cancelled", static_cast<double>(s.cancelled)},
        {"shutting_down", static_cast<double>(s.refused_stopping)}};
  };
  metrics_->input_buffers = [this] {
    ServiceMetrics::InputBuffers out;
    if (const std::shared_ptr<DepthModel> m = model()) {
      const InputPool& pool = m->inputs();
      out.allocations = static_cast<double>(pool.allocations());
      out.ring_misses = static_cast<double>(pool.ring_misses());
      out.cached_bytes = static_cast<double>(pool.cached_bytes());
    }
    return out;
  };
  scheduler_.Start(this);
}

ServiceCore::~ServiceCore() {
  Stop();
  metrics_->dropped_frames = nullptr;
  metrics_->input_buffers = nullptr;
}

void ServiceCore::InstallModel(std::shared_ptr<DepthModel> model) {
  // Frames are aligned into a ring of the model's pool, at their queue sequence numbers, so a
  // batch (consecutive numbers) is one block of memory the network runs on as it lies. Four
  // batches' worth up to batches of 8 (46 MB at 4): the frames in flight of a busy server (one
  // batch running, the next ones ready) fit without one waiting for a slot (a frame whose slot
  // is still out takes a pooled buffer, and its batch is gathered by one copy). Two batches'
  // worth above (92 MB at 16, 367 MB at 64). A batch of one needs no ring.
  const int b = scheduler_.options().max_batch_size;
  if (model) model->inputs().UseRing(b <= 1 ? 0 : b <= 8 ? 4 * b : 2 * b);
  {
    std::lock_guard<std::mutex> lock(model_mu_);
    model_ = std::move(model);
  }
  serving_.store(true);
  metrics_->serving.Set(1);
}

std::shared_ptr<DepthModel> ServiceCore::model() const {
  std::lock_guard<std::mutex> lock(model_mu_);
  return model_;
}

void ServiceCore::StopServing(const std::string& why) {
  {
    std::lock_guard<std::mutex> lock(model_mu_);
    not_serving_reason_ = why;
  }
  serving_.store(false);
  metrics_->serving.Set(0);
  scheduler_.StopAdmitting();
}

Admission ServiceCore::Submit(const std::shared_ptr<FrameState>& frame,
                              StreamStabilization* stabilization) {
  if (stabilization != nullptr) {
    auto stabilizer = stabilization->ForRequest(frame->request);
    if (!stabilizer.ok()) {
      Complete(frame, stabilizer.status());
      return Admission::kRejected;
    }
    frame->stabilizer = std::move(*stabilizer);
  }
  if (!serving_.load()) {
    std::string why;
    {
      std::lock_guard<std::mutex> lock(model_mu_);
      why = not_serving_reason_;
    }
    Complete(frame, absl::UnavailableError(absl::StrCat("not serving: ", why)));
    return Admission::kRejected;
  }
  SM4DEPTH_FAULT_POINT(kAdmission, frame->stream_id());
  const Admission a = scheduler_.Admit(frame);
  if (a == Admission::kQueued) Preprocess(frame);
  return a;
}

void ServiceCore::Preprocess(const std::shared_ptr<FrameState>& frame) {
  pool_.Submit([this, frame] {
    // Answered while it waited for a worker (superseded under latest-only, expired, cancelled
    // with its stream): decoding it would only delay the frames behind it.
    if (frame->completed.load()) return;
    SM4DEPTH_FAULT_POINT(kDecode, frame->stream_id());
    const SteadyTime t0 = clock_.Now();
    const std::shared_ptr<DepthModel> m = model();
    // Aligned into a buffer of the model's pool (its input size, pinned on CUDA); the frame
    // would fail at the network without a model, so it fails here.
    auto prepared = m ? PrepareFrame(frame->request, limits_.max_frame_pixels, m->inputs(),
                                     limits_.max_message_bytes, frame->sequence())
                      : absl::StatusOr<PreparedFrame>(absl::UnavailableError("no model installed"));
    frame->preprocess_us = Micros(clock_.Now() - t0);
    metrics_->preprocess_seconds.Observe(frame->preprocess_us * 1e-6);
    if (!prepared.ok()) {
      scheduler_.Withdraw(frame);
      Complete(frame, prepared.status());
      return;
    }
    frame->prepared = std::move(*prepared);
    // The aligned input is all the network needs: drop the image bytes now.
    frame->request.clear_encoded();
    frame->request.clear_raw();
    scheduler_.MarkReady(frame);
  });
}

void ServiceCore::OnFrameQueued(const FramePtr& f) {
  auto frame = std::static_pointer_cast<FrameState>(f);
  Preprocess(frame);
  if (auto owner = frame->owner.lock()) owner->OnFrameAdmitted();
}

void ServiceCore::OnFrameEnded(const FramePtr& f, const absl::Status& reason) {
  Complete(std::static_pointer_cast<FrameState>(f), reason);
}

void ServiceCore::Execute(Batch batch) {
  std::vector<std::shared_ptr<FrameState>> frames;
  std::vector<InputBuffer> images;
  std::vector<PredictOptions> options;
  for (const FramePtr& f : batch.frames) {
    auto frame = std::static_pointer_cast<FrameState>(f);
    frames.push_back(frame);
    images.push_back(frame->prepared.input);
    PredictOptions o;
    o.flip_tta = frame->request.flip_tta();
    o.stabilizer = frame->stabilizer.get();
    o.timestamp_us = frame->timestamp_us;
    options.push_back(o);
  }
  for (const auto& frame : frames) SM4DEPTH_FAULT_POINT(kRun, frame->stream_id());
  const std::shared_ptr<DepthModel> m = model();
  const SteadyTime t0 = clock_.Now();
  const int64_t gathered_before = m ? m->gathered_batches() : 0;
  absl::StatusOr<std::vector<DepthPrediction>> predictions =
      m ? m->PredictInputs(images, options) : absl::UnavailableError("no model installed");
  if (m && m->gathered_batches() != gathered_before) metrics_->gathered_batches.Add();
  const int64_t inference_us = Micros(clock_.Now() - t0);
  images.clear();
  metrics_->batches.Add();
  metrics_->batch_frames.Observe(static_cast<double>(frames.size()));
  metrics_->inference_seconds.Observe(inference_us * 1e-6);
  for (size_t i = 0; i < frames.size(); ++i) {
    const std::shared_ptr<FrameState>& frame = frames[i];
    frame->inference_us = inference_us;
    frame->batch_size = static_cast<uint32_t>(frames.size());
    frame->prepared.input = InputBuffer();  // back to the pool for the next frame
    metrics_->queue_seconds.Observe(Micros(frame->dispatched_at() - frame->queued_at()) * 1e-6);
    if (!predictions.ok()) {
      spdlog::error("batch of {} failed: {}", frames.size(), std::string(predictions.status().message()));
      Complete(frame, absl::InternalError(absl::StrCat("inference failed: ",
                                                       predictions.status().message())));
      continue;
    }
    // Postprocessing on the pool: the device thread goes on to the next batch.
    pool_.Submit([this, frame, p = std::move((*predictions)[i])] {
      const SteadyTime t1 = clock_.Now();
      const std::shared_ptr<DepthModel> mm = model();
      FillDepthResponse(p, frame->prepared, frame->request,
                        mm ? mm->info().range_domain_upper_bounds_m : std::vector<double>{},
                        &frame->response);
      frame->postprocess_us = Micros(clock_.Now() - t1);
      metrics_->postprocess_seconds.Observe(frame->postprocess_us * 1e-6);
      Complete(frame, absl::OkStatus());
    });
  }
}

void ServiceCore::Complete(const std::shared_ptr<FrameState>& frame, const absl::Status& status) {
  if (frame->completed.exchange(true)) return;
  v1::DepthResponse& r = frame->response;
  if (!status.ok()) r.Clear();
  r.set_frame_id(frame->frame_id);
  r.set_timestamp_us(frame->timestamp_us);
  r.mutable_status()->set_code(static_cast<int32_t>(status.code()));
  r.mutable_status()->set_message(std::string(status.message()));
  const SteadyTime now = clock_.Now();
  v1::FrameTimings* t = r.mutable_timings();
  if (status.ok()) {
    t->set_queue_us(Micros(frame->dispatched_at() - frame->queued_at()));
    t->set_inference_us(frame->inference_us);
    t->set_postprocess_us(frame->postprocess_us);
    t->set_batch_size(frame->batch_size);
  }
  t->set_preprocess_us(frame->preprocess_us);
  t->set_total_us(Micros(now - frame->arrival()));
  metrics_->frames.With(StatusName(status.code())).Add();
  metrics_->total_seconds.Observe(t->total_us() * 1e-6);
  if (auto owner = frame->owner.lock()) {
    owner->OnFrameDone(frame);
  } else {
    Release(frame);  // nobody left to answer
  }
}

void ServiceCore::Release(const std::shared_ptr<FrameState>& frame) {
  if (frame->released.exchange(true)) return;
  metrics_->frames_in_flight.Add(-1);
  scheduler_.Release(frame);
}

bool ServiceCore::Drain(Duration timeout) {
  scheduler_.StopAdmitting();
  return scheduler_.WaitIdle(timeout);
}

void ServiceCore::Stop() {
  if (stopped_.exchange(true)) return;
  serving_.store(false);
  metrics_->serving.Set(0);
  scheduler_.Stop();
  pool_.Stop();
}

// ---- Streams ---------------------------------------------------------------------------------

class StreamReactor;

// The state of one stream, shared with its frames (they hold it weakly). Reactions arrive on
// gRPC threads, completions on worker threads; the stream's state is under mu_. gRPC operations
// are started under ops_mu_ only (never mu_: a reaction may run inline inside Start*/Finish),
// which also makes "no operation after Finish" and "no operation after OnDone" hold: lock order
// is ops_mu_ then mu_.
class StreamState : public FrameOwner, public std::enable_shared_from_this<StreamState> {
 public:
  StreamState(ServiceCore* core, StreamReactor* reactor, std::optional<SteadyTime> deadline)
      : core_(core), reactor_(reactor), id_(core->NextStreamId()), call_deadline_(deadline) {
    core_->metrics().stream_states_created.Add();
    core_->metrics().streams_active.Add(1);
  }
  // The stream's place under --max-streams was taken by StreamDepth; given back here.
  ~StreamState() override {
    core_->CloseStream();
    core_->metrics().streams_active.Add(-1);
    core_->metrics().stream_states_released.Add();
  }

  void Start() { StartNextRead(); }
  void OnReadDone(bool ok);
  void OnWriteDone(bool ok);
  void OnCancel();
  void OnDone();

  void OnFrameDone(const std::shared_ptr<FrameState>& frame) override;
  void OnFrameAdmitted() override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      held_.reset();
    }
    StartNextRead();
  }

 private:
  void StartNextRead();
  void Advance();  // write the next answer in order, or finish
  void FinishCancelled();
  // Removes the answered frames nobody will write any more (the stream has finished).
  std::vector<std::shared_ptr<FrameState>> TakeDoneFramesLocked();

  // Runs op on the reactor unless Finish was called or the reactor is gone; true if it ran.
  template <typename Op>
  bool WithReactor(Op op);
  void CallFinish(const grpc::Status& status);

  ServiceCore* core_;
  std::recursive_mutex ops_mu_;
  StreamReactor* reactor_;  // guarded by ops_mu_; null after OnDone
  bool finish_called_ = false;  // guarded by ops_mu_
  const uint64_t id_;
  const std::optional<SteadyTime> call_deadline_;
  StreamStabilization stabilization_;
  std::mutex mu_;
  v1::DepthRequest read_buffer_;
  v1::DepthResponse write_buffer_;
  std::deque<std::shared_ptr<FrameState>> pending_;  // arrival order, not yet written
  std::shared_ptr<FrameState> writing_;
  // The frame just read, until Submit says it was not held, or until it is admitted or ends:
  // while set (and held) the stream reads no further.
  std::shared_ptr<FrameState> held_;
  bool read_outstanding_ = false;
  bool reads_done_ = false;
  bool cancelled_ = false;
  bool finished_ = false;
};

class StreamReactor : public grpc::ServerBidiReactor<v1::DepthRequest, v1::DepthResponse> {
 public:
  StreamReactor(ServiceCore* core, grpc::CallbackServerContext* context)
      : state_(std::make_shared<StreamState>(core, this, CallDeadline(context))) {
    state_->Start();
  }
  void OnReadDone(bool ok) override { state_->OnReadDone(ok); }
  void OnWriteDone(bool ok) override { state_->OnWriteDone(ok); }
  void OnCancel() override { state_->OnCancel(); }
  void OnDone() override {
    state_->OnDone();
    delete this;
  }

 private:
  std::shared_ptr<StreamState> state_;
};

template <typename Op>
bool StreamState::WithReactor(Op op) {
  std::lock_guard<std::recursive_mutex> lock(ops_mu_);
  if (reactor_ == nullptr || finish_called_) return false;
  op(reactor_);
  return true;
}

void StreamState::CallFinish(const grpc::Status& status) {
  std::lock_guard<std::recursive_mutex> lock(ops_mu_);
  if (reactor_ == nullptr || finish_called_) return;
  finish_called_ = true;
  reactor_->Finish(status);
}

void StreamState::StartNextRead() {
  v1::DepthRequest* buffer;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (read_outstanding_ || reads_done_ || cancelled_ || finished_) return;
    read_outstanding_ = true;
    buffer = &read_buffer_;
  }
  WithReactor([buffer](StreamReactor* r) { r->StartRead(buffer); });
}

void StreamState::OnReadDone(bool ok) {
  if (!ok) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      read_outstanding_ = false;
      reads_done_ = true;
    }
    Advance();
    return;
  }
  const SteadyTime now = std::chrono::steady_clock::now();
  std::shared_ptr<FrameState> frame;
  {
    std::lock_guard<std::mutex> lock(mu_);
    read_outstanding_ = false;
    frame = std::make_shared<FrameState>(
        weak_from_this(), id_, now,
        FrameDeadline(call_deadline_, now, read_buffer_.timeout_us()), &core_->metrics());
    frame->SetRequest(std::move(read_buffer_));
    read_buffer_.Clear();
    pending_.push_back(frame);
    held_ = frame;  // before Submit: the frame may end on another thread before it returns
  }
  // Under the block policy a held frame stops reading until it is admitted (OnFrameAdmitted)
  // or ends without running (OnFrameDone: expired, cancelled, refused while stopping).
  if (core_->Submit(frame, &stabilization_) != Admission::kHeld) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (held_ == frame) held_.reset();
    }
    StartNextRead();
  }
}

void StreamState::OnFrameDone(const std::shared_ptr<FrameState>& frame) {
  bool release_now = false;
  bool read_on = false;
  {
    std::lock_guard<std::mutex> lock(mu_);
    frame->done = true;
    if (held_ == frame) {
      // Trap: a held frame that ended without being admitted stopped the stream's reading for
      // good (its later frames and half-close were never read, and the call hung).
      held_.reset();
      read_on = true;
    }
    if (finished_) {
      // Cancelled or broken: nobody will read the answer.
      auto it = std::find(pending_.begin(), pending_.end(), frame);
      if (it != pending_.end()) pending_.erase(it);
      release_now = true;
    }
  }
  if (release_now) {
    core_->Release(frame);
    return;
  }
  if (read_on) StartNextRead();
  Advance();
}

void StreamState::Advance() {
  enum { kNothing, kWrite, kFinish } action = kNothing;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (finished_ || writing_) return;
    if (!pending_.empty() && pending_.front()->done) {
      writing_ = std::move(pending_.front());
      pending_.pop_front();
      write_buffer_ = std::move(writing_->response);
      action = kWrite;
    } else if (pending_.empty() && reads_done_) {
      finished_ = true;
      action = kFinish;
    }
  }
  if (action == kWrite) SM4DEPTH_FAULT_POINT(kWrite, id_);
  if (action == kWrite &&
      !WithReactor([this](StreamReactor* r) { r->StartWrite(&write_buffer_); })) {
    // Cancelled meanwhile: the answer will never be written.
    std::shared_ptr<FrameState> unwritten;
    {
      std::lock_guard<std::mutex> lock(mu_);
      unwritten = std::move(writing_);
      writing_.reset();
    }
    if (unwritten) core_->Release(unwritten);
  }
  if (action == kFinish) CallFinish(grpc::Status::OK);
}

void StreamState::OnWriteDone(bool ok) {
  std::shared_ptr<FrameState> written;
  {
    std::lock_guard<std::mutex> lock(mu_);
    written = std::move(writing_);
    writing_.reset();
    write_buffer_.Clear();
  }
  if (written) core_->Release(written);
  if (!ok) {
    // The client is gone (or the call was cancelled): stop, purge, release.
    FinishCancelled();
    return;
  }
  Advance();
}

void StreamState::OnCancel() { FinishCancelled(); }

std::vector<std::shared_ptr<FrameState>> StreamState::TakeDoneFramesLocked() {
  std::vector<std::shared_ptr<FrameState>> done;
  for (auto it = pending_.begin(); it != pending_.end();) {
    if ((*it)->done) {
      done.push_back(std::move(*it));
      it = pending_.erase(it);
    } else {
      ++it;
    }
  }
  return done;
}

void StreamState::FinishCancelled() {
  std::vector<std::shared_ptr<FrameState>> done;
  bool finish = false;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (cancelled_) return;
    cancelled_ = true;
    if (!finished_) {
      finished_ = true;
      finish = true;
    }
    done = TakeDoneFramesLocked();
  }
  // Queued frames end now (CANCELLED); running ones finish with their batch and are dropped.
  core_->CancelStream(id_);
  for (const auto& f : done) core_->Release(f);
  if (finish) CallFinish(grpc::Status(grpc::StatusCode::CANCELLED, "stream cancelled"));
}

void StreamState::OnDone() {
  std::vector<std::shared_ptr<FrameState>> done;
  {
    std::lock_guard<std::recursive_mutex> ops(ops_mu_);  // waits for an operation in progress
    reactor_ = nullptr;
  }
  {
    std::lock_guard<std::mutex> lock(mu_);
    finished_ = true;
    done = TakeDoneFramesLocked();
  }
  for (const auto& f : done) core_->Release(f);
}

// ---- Unary calls -------------------------------------------------------------------------------

// A one-frame call; counted with the stream states.
class UnaryCall : public FrameOwner {
 public:
  UnaryCall(ServiceCore* core, v1::DepthResponse* out) : core_(core), out_(out) {
    core_->metrics().stream_states_created.Add();
  }
  // Its place under --max-streams was taken by EstimateDepth; given back here.
  ~UnaryCall() override {
    core_->CloseStream();
    core_->metrics().stream_states_released.Add();
  }

  void OnFrameDone(const std::shared_ptr<FrameState>& frame) override;
  void OnFrameAdmitted() override {}
  void Cancel() { core_->CancelStream(stream_id_); }

  grpc::ServerUnaryReactor* reactor = nullptr;
  uint64_t stream_id_ = 0;
  StreamStabilization stabilization;  // one frame: always a first frame

 private:
  ServiceCore* core_;
  v1::DepthResponse* out_;
};

class UnaryReactor : public grpc::ServerUnaryReactor {
 public:
  explicit UnaryReactor(std::shared_ptr<UnaryCall> call) : call_(std::move(call)) {}
  void OnCancel() override { call_->Cancel(); }
  void OnDone() override { delete this; }

 private:
  std::shared_ptr<UnaryCall> call_;
};

void UnaryCall::OnFrameDone(const std::shared_ptr<FrameState>& frame) {
  *out_ = std::move(frame->response);
  core_->Release(frame);
  reactor->Finish(grpc::Status::OK);
}

// ---- The service -----------------------------------------------------------------------------

// A stream refused before it starts (over --max-streams): finished at once, reads nothing.
class RefusedStream : public grpc::ServerBidiReactor<v1::DepthRequest, v1::DepthResponse> {
 public:
  explicit RefusedStream(const grpc::Status& status) { Finish(status); }
  void OnDone() override { delete this; }
};

namespace {

// A unary call refused before it starts (over --max-streams).
class RefusedCall : public grpc::ServerUnaryReactor {
 public:
  explicit RefusedCall(const grpc::Status& status) { Finish(status); }
  void OnDone() override { delete this; }
};

grpc::Status TooManyStreams(const ServiceCore& core) {
  const int limit = core.limits().max_streams;
  return grpc::Status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                      absl::StrCat("this server already has ", limit,
                                   limit == 1 ? " stream" : " streams",
                                   " open, its --max-streams; try another server or later"));
}

}  // namespace

bool ServiceCore::TryOpenStream() {
  const int limit = limits_.max_streams;
  int open = open_streams_.load();
  do {
    if (limit > 0 && open >= limit) return false;
  } while (!open_streams_.compare_exchange_weak(open, open + 1));
  return true;
}

grpc::ServerBidiReactor<v1::DepthRequest, v1::DepthResponse>* DepthServiceImpl::StreamDepth(
    grpc::CallbackServerContext* context) {
  if (!core_->TryOpenStream()) {
    core_->metrics().streams_refused.Add();
    return new RefusedStream(TooManyStreams(*core_));
  }
  return new StreamReactor(core_, context);
}

grpc::ServerUnaryReactor* DepthServiceImpl::EstimateDepth(grpc::CallbackServerContext* context,
                                                          const v1::DepthRequest* request,
                                                          v1::DepthResponse* response) {
  // A unary call is a stream of one frame, and takes a place under --max-streams like one.
  // Trap: uncounted, held unary frames (block policy) piled up without bound, each with its
  // request copied.
  if (!core_->TryOpenStream()) {
    core_->metrics().streams_refused.Add();
    return new RefusedCall(TooManyStreams(*core_));
  }
  auto call = std::make_shared<UnaryCall>(core_, response);
  auto* reactor = new UnaryReactor(call);
  call->reactor = reactor;
  call->stream_id_ = core_->NextStreamId();
  const SteadyTime now = std::chrono::steady_clock::now();
  auto frame = std::make_shared<FrameState>(
      call, call->stream_id_, now, FrameDeadline(CallDeadline(context), now, request->timeout_us()),
      &core_->metrics());
  frame->SetRequest(*request);
  core_->Submit(frame, &call->stabilization);
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::GetModelInfo(grpc::CallbackServerContext* context,
                                                         const v1::GetModelInfoRequest*,
                                                         v1::ModelInfo* out) {
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  const std::shared_ptr<DepthModel> model = core_->model();
  if (!model) {
    reactor->Finish(grpc::Status(grpc::StatusCode::UNAVAILABLE, "the model is still loading"));
    return reactor;
  }
  const ModelInfo& info = model->info();
  out->set_variant(info.variant);
  out->set_parameters(static_cast<uint64_t>(info.parameters));
  out->set_range_domains(static_cast<uint32_t>(info.config.range_domains));
  out->set_bins(static_cast<uint32_t>(info.config.bins));
  out->set_input_width(static_cast<uint32_t>(info.input_width));
  out->set_input_height(static_cast<uint32_t>(info.input_height));
  out->set_device(info.device);
  out->set_precision(PrecisionName(info.precision));
  out->set_max_batch_size(static_cast<uint32_t>(core_->scheduler_options().max_batch_size));
  out->set_random_weights(info.random_weights);
  out->set_weights_source(info.source);
  for (double b : info.range_domain_upper_bounds_m) {
    out->add_range_domain_upper_bounds_m(static_cast<float>(b));
  }
  out->set_drop_policy(DropPolicyName(core_->scheduler_options().drop_policy));
  v1::ServerLimits* limits = out->mutable_limits();
  limits->set_max_frame_pixels(static_cast<uint64_t>(core_->limits().max_frame_pixels));
  limits->set_max_message_bytes(static_cast<uint64_t>(core_->limits().max_message_bytes));
  limits->set_max_inflight_per_stream(
      static_cast<uint32_t>(core_->scheduler_options().max_inflight_per_stream));
  limits->set_max_queue_frames(static_cast<uint32_t>(core_->scheduler_options().max_queue_frames));
  out->set_server_version(server_version_);
  reactor->Finish(grpc::Status::OK);
  return reactor;
}

}  // namespace sm4depth::server
