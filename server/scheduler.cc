#include "scheduler.h"

#include <algorithm>

#include "absl/strings/str_cat.h"

namespace sm4depth::server {

absl::StatusOr<DropPolicy> ParseDropPolicy(absl::string_view name) {
  if (name == "block") return DropPolicy::kBlock;
  if (name == "drop-oldest") return DropPolicy::kDropOldest;
  if (name == "latest-only") return DropPolicy::kLatestOnly;
  return absl::InvalidArgumentError(absl::StrCat(
      "unknown drop policy '", name, "' (known: block, drop-oldest, latest-only)"));
}

const char* DropPolicyName(DropPolicy p) {
  switch (p) {
    case DropPolicy::kBlock: return "block";
    case DropPolicy::kDropOldest: return "drop-oldest";
    case DropPolicy::kLatestOnly: return "latest-only";
  }
  return "?";
}

Scheduler::Scheduler(const SchedulerOptions& options, const ClockSource* clock, FrameSink* sink)
    : options_(options), clock_(clock), sink_(sink) {
  stats_.batches_by_size.assign(static_cast<size_t>(std::max(1, options.max_batch_size)) + 1, 0);
}

Scheduler::~Scheduler() { Stop(); }

bool Scheduler::HasRoomLocked(uint64_t stream_id) const {
  if (queued_count_ >= options_.max_queue_frames) return false;
  auto it = streams_.find(stream_id);
  return it == streams_.end() || it->second.unreleased < options_.max_inflight_per_stream;
}

void Scheduler::QueueLocked(const FramePtr& frame) {
  frame->state_ = ScheduledFrame::State::kPreparing;
  frame->queued_at_ = clock_->Now();
  frame->sequence_ = next_sequence_++;
  frame->counted_ = true;
  queue_.push_back(frame);
  ++queued_count_;
  StreamCounts& s = streams_[frame->stream_id()];
  ++s.unreleased;
  ++s.active;
  ++stats_.admitted;
}

void Scheduler::EndLocked(const FramePtr& frame, EndReason why, absl::Status reason,
                          Ended* ended) {
  using State = ScheduledFrame::State;
  const State state = frame->state_;
  if (state == State::kPreparing || state == State::kReady) {
    auto it = std::find(queue_.begin(), queue_.end(), frame);
    if (it != queue_.end()) queue_.erase(it);
    --queued_count_;
    if (state == State::kReady) --ready_count_;
    --streams_[frame->stream_id()].active;
  } else if (state == State::kHeld) {
    auto it = std::find(held_.begin(), held_.end(), frame);
    if (it != held_.end()) held_.erase(it);
  } else if (state != State::kNew) {
    return;  // dispatched, ended or released: nothing to end
  }
  frame->state_ = State::kEnded;
  switch (why) {
    case EndReason::kQueueFull: ++stats_.dropped_queue_full; break;
    case EndReason::kStreamLimit: ++stats_.dropped_stream_limit; break;
    case EndReason::kSuperseded: ++stats_.superseded; break;
    case EndReason::kExpired: ++stats_.expired; break;
    case EndReason::kCancelled: ++stats_.cancelled; break;
    case EndReason::kStopping: ++stats_.refused_stopping; break;
    case EndReason::kRejected: ++stats_.dropped_stream_limit; break;
    case EndReason::kWithdrawn: break;
  }
  if (why != EndReason::kWithdrawn) ended->emplace_back(frame, std::move(reason));
}

bool Scheduler::EvictOldestQueuedLocked(std::optional<uint64_t> stream_id, EndReason why,
                                        const absl::Status& reason, Ended* ended) {
  for (const FramePtr& f : queue_) {
    if (!stream_id || f->stream_id() == *stream_id) {
      FramePtr victim = f;  // EndLocked erases it from queue_
      EndLocked(victim, why, reason, ended);
      return true;
    }
  }
  return false;
}

void Scheduler::AdmitHeldLocked(std::vector<FramePtr>* queued) {
  // In arrival order, but a stream at its own limit does not block the others.
  for (auto it = held_.begin(); it != held_.end() && queued_count_ < options_.max_queue_frames;) {
    if (HasRoomLocked((*it)->stream_id())) {
      FramePtr f = *it;
      it = held_.erase(it);
      QueueLocked(f);
      queued->push_back(f);
    } else {
      ++it;
    }
  }
}

Admission Scheduler::Admit(const FramePtr& frame) {
  Ended ended;
  Admission result = Admission::kQueued;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (!admitting_ || stopping_) {
      EndLocked(frame, EndReason::kStopping,
                absl::UnavailableError("the server is shutting down; frame not admitted"), &ended);
      result = Admission::kRejected;
    } else {
      const uint64_t id = frame->stream_id();
      StreamCounts& s = streams_[id];
      const int limit = options_.max_inflight_per_stream;
      // Memory bound under every policy: answers not yet delivered to a slow reader.
      // (In 64 bits: 4 x a limit over 2^29 overflowed, and every frame of every stream was
      // held for good.)
      const bool writer_backlog = s.unreleased >= 4 * int64_t{limit};
      switch (options_.drop_policy) {
        case DropPolicy::kBlock:
          // Every event that makes room admits held frames at once, so a newcomer never
          // overtakes a held frame that fits.
          if (!HasRoomLocked(id)) result = Admission::kHeld;
          break;
        case DropPolicy::kLatestOnly:
          while (EvictOldestQueuedLocked(
              id, EndReason::kSuperseded,
              absl::ResourceExhaustedError("superseded by a newer frame of the stream "
                                           "(latest-only)"),
              &ended)) {
          }
          [[fallthrough]];
        case DropPolicy::kDropOldest:
          if (writer_backlog) {
            result = Admission::kHeld;
            break;
          }
          if (s.active >= limit &&
              !EvictOldestQueuedLocked(
                  id, EndReason::kStreamLimit,
                  absl::ResourceExhaustedError(absl::StrCat(
                      "dropped: the stream has ", limit, " frames in flight (",
                      DropPolicyName(options_.drop_policy), ")")),
                  &ended)) {
            EndLocked(frame, EndReason::kRejected,
                      absl::ResourceExhaustedError(absl::StrCat(
                          "dropped: the stream has ", limit, " frames in flight, all running (",
                          DropPolicyName(options_.drop_policy), ")")),
                      &ended);
            result = Admission::kRejected;
            break;
          }
          if (queued_count_ >= options_.max_queue_frames) {
            EvictOldestQueuedLocked(
                std::nullopt, EndReason::kQueueFull,
                absl::ResourceExhaustedError(absl::StrCat(
                    "dropped: the queue is full (", options_.max_queue_frames, " frames, ",
                    DropPolicyName(options_.drop_policy), ")")),
                &ended);
          }
          break;
      }
      if (result == Admission::kQueued) {
        QueueLocked(frame);
      } else if (result == Admission::kHeld) {
        frame->state_ = ScheduledFrame::State::kHeld;
        held_.push_back(frame);
        ++stats_.held;
      }
      if (s.unreleased == 0 && s.active == 0) streams_.erase(id);
    }
  }
  Notify(ended, {});
  if (!ended.empty()) batcher_cv_.notify_one();  // an evicted frame may have blocked its stream
  return result;
}

void Scheduler::MarkReady(const FramePtr& frame) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (frame->state_ != ScheduledFrame::State::kPreparing) return;
    frame->state_ = ScheduledFrame::State::kReady;
    frame->ready_at_ = clock_->Now();
    ++ready_count_;
  }
  batcher_cv_.notify_one();
}

void Scheduler::Withdraw(const FramePtr& frame) {
  Ended ended;
  std::vector<FramePtr> queued;
  {
    std::lock_guard<std::mutex> lock(mu_);
    EndLocked(frame, EndReason::kWithdrawn, absl::OkStatus(), &ended);
    AdmitHeldLocked(&queued);
  }
  Notify(ended, queued);
  idle_cv_.notify_all();
  batcher_cv_.notify_one();  // a frame of its stream behind it may run now
}

void Scheduler::Release(const FramePtr& frame) {
  std::vector<FramePtr> queued;
  Ended ended;
  {
    std::lock_guard<std::mutex> lock(mu_);
    using State = ScheduledFrame::State;
    if (frame->state_ == State::kReleased) return;
    if (frame->state_ == State::kPreparing || frame->state_ == State::kReady ||
        frame->state_ == State::kHeld) {
      EndLocked(frame, EndReason::kWithdrawn, absl::OkStatus(), &ended);
    } else if (frame->state_ == State::kDispatched) {
      --streams_[frame->stream_id()].active;  // released before BatchDone saw it
    }
    frame->state_ = State::kReleased;
    if (frame->counted_) {
      auto it = streams_.find(frame->stream_id());
      if (it != streams_.end()) {
        --it->second.unreleased;
        if (it->second.unreleased <= 0 && it->second.active <= 0) streams_.erase(it);
      }
    }
    AdmitHeldLocked(&queued);
  }
  Notify(ended, queued);
  idle_cv_.notify_all();
  batcher_cv_.notify_one();  // ending a frame being prepared may unblock its stream
}

void Scheduler::CancelStream(uint64_t stream_id) {
  Ended ended;
  std::vector<FramePtr> queued;
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<FramePtr> victims;
    for (const FramePtr& f : queue_) {
      if (f->stream_id() == stream_id) victims.push_back(f);
    }
    for (const FramePtr& f : held_) {
      if (f->stream_id() == stream_id) victims.push_back(f);
    }
    for (const FramePtr& f : victims) {
      EndLocked(f, EndReason::kCancelled, absl::CancelledError("the stream was cancelled"),
                &ended);
    }
    AdmitHeldLocked(&queued);
  }
  Notify(ended, queued);
  idle_cv_.notify_all();
}

void Scheduler::ExpireLocked(SteadyTime now, Ended* ended) {
  std::vector<FramePtr> expired;
  for (const FramePtr& f : queue_) {
    if (f->deadline() && *f->deadline() <= now) expired.push_back(f);
  }
  for (const FramePtr& f : held_) {
    if (f->deadline() && *f->deadline() <= now) expired.push_back(f);
  }
  for (const FramePtr& f : expired) {
    EndLocked(f, EndReason::kExpired,
              absl::DeadlineExceededError("the frame's deadline passed before it ran"), ended);
  }
}

std::vector<FramePtr> Scheduler::EligibleLocked() const {
  // A stream's frames are dispatched in arrival order: a ready frame waits while an earlier
  // frame of its stream is still being prepared (decode finishes out of order on the pool).
  // Its answer would wait for that frame anyway (answers leave in order), and per-stream state
  // that the network updates, video stabilisation, needs the frames in order.
  std::vector<FramePtr> eligible;
  std::vector<uint64_t> preparing;  // streams with an earlier frame still being prepared
  for (const FramePtr& f : queue_) {
    const bool behind =
        std::find(preparing.begin(), preparing.end(), f->stream_id()) != preparing.end();
    if (f->state_ == ScheduledFrame::State::kPreparing) {
      if (!behind) preparing.push_back(f->stream_id());
    } else if (f->state_ == ScheduledFrame::State::kReady && !behind) {
      eligible.push_back(f);
    }
  }
  return eligible;
}

std::optional<Batch> Scheduler::FormBatchLocked(SteadyTime now) {
  if (executor_busy_ || ready_count_ == 0) return std::nullopt;
  std::vector<FramePtr> eligible = EligibleLocked();
  if (eligible.empty()) return std::nullopt;
  SteadyTime oldest = SteadyTime::max();
  for (const FramePtr& f : eligible) oldest = std::min(oldest, f->ready_at_);
  // While draining no frame can join a batch later: waiting for a fuller one only delays the
  // frames in flight (and the shutdown).
  if (admitting_ && static_cast<int>(eligible.size()) < options_.max_batch_size &&
      now - oldest < options_.max_queue_delay) {
    return std::nullopt;
  }
  Batch batch;
  batch.formed_at = now;
  if (static_cast<int>(eligible.size()) > options_.max_batch_size) {
    eligible.resize(options_.max_batch_size);
  }
  for (const FramePtr& f : eligible) {
    f->state_ = ScheduledFrame::State::kDispatched;
    f->dispatched_at_ = now;
    batch.frames.push_back(f);
  }
  queue_.erase(std::remove_if(queue_.begin(), queue_.end(),
                              [](const FramePtr& f) {
                                return f->state_ == ScheduledFrame::State::kDispatched;
                              }),
               queue_.end());
  queued_count_ -= static_cast<int>(batch.frames.size());
  ready_count_ -= static_cast<int>(batch.frames.size());
  // Batches take consecutive sequence numbers, so with full batches each starts where the
  // last ended: batch k holds k*B ... k*B + B-1, never across the input ring's end (a multiple
  // of B slots). A partial batch shifts that; when it leaves the queue empty, the next frame
  // starts a multiple of B again (later frames already queued keep their numbers).
  if (queue_.empty() && options_.max_batch_size > 1) {
    const uint64_t b = static_cast<uint64_t>(options_.max_batch_size);
    next_sequence_ = (next_sequence_ + b - 1) / b * b;
  }
  executor_busy_ = true;
  running_ = static_cast<int>(batch.frames.size());
  running_frames_ = batch.frames;
  ++stats_.batches;
  stats_.batched_frames += running_;
  if (running_ < static_cast<int>(stats_.batches_by_size.size())) {
    ++stats_.batches_by_size[running_];
  }
  return batch;
}

std::optional<SteadyTime> Scheduler::NextWakeupLocked() const {
  std::optional<SteadyTime> wake;
  auto earlier = [&](SteadyTime t) { wake = wake ? std::min(*wake, t) : t; };
  for (const FramePtr& f : queue_) {
    if (f->deadline()) earlier(*f->deadline());
  }
  if (!executor_busy_ && ready_count_ > 0) {
    // Only frames that may run now: one waiting for its stream's earlier frame would wake the
    // batcher in a loop until that frame is ready (MarkReady wakes it then).
    for (const FramePtr& f : EligibleLocked()) earlier(f->ready_at_ + options_.max_queue_delay);
  }
  for (const FramePtr& f : held_) {
    if (f->deadline()) earlier(*f->deadline());
  }
  return wake;
}

std::optional<SteadyTime> Scheduler::NextWakeup() const {
  std::lock_guard<std::mutex> lock(mu_);
  return NextWakeupLocked();
}

std::optional<Batch> Scheduler::Poll() {
  Ended ended;
  std::vector<FramePtr> queued;
  std::optional<Batch> batch;
  {
    std::lock_guard<std::mutex> lock(mu_);
    const SteadyTime now = clock_->Now();
    ExpireLocked(now, &ended);
    batch = FormBatchLocked(now);
    if (batch) AdmitHeldLocked(&queued);  // dispatching made room in the queue
  }
  Notify(ended, queued);
  return batch;
}

void Scheduler::BatchDoneLocked() {
  for (const FramePtr& f : running_frames_) {
    if (f->state_ == ScheduledFrame::State::kDispatched) {
      f->state_ = ScheduledFrame::State::kEnded;
      --streams_[f->stream_id()].active;
    }
  }
  running_frames_.clear();
  executor_busy_ = false;
  running_ = 0;
}

void Scheduler::BatchDone() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    BatchDoneLocked();
  }
  batcher_cv_.notify_one();
  idle_cv_.notify_all();
}

void Scheduler::Notify(const Ended& ended, const std::vector<FramePtr>& queued) {
  for (const auto& [frame, status] : ended) sink_->OnFrameEnded(frame, status);
  for (const FramePtr& f : queued) sink_->OnFrameQueued(f);
}

void Scheduler::Start(BatchExecutor* executor) {
  executor_ = executor;
  batcher_ = std::thread([this] { BatcherLoop(); });
  device_ = std::thread([this] { DeviceLoop(); });
}

void Scheduler::BatcherLoop() {
  std::unique_lock<std::mutex> lock(mu_);
  while (!stopping_) {
    Ended ended;
    std::vector<FramePtr> queued;
    ExpireLocked(clock_->Now(), &ended);
    if (!pending_batch_) {
      pending_batch_ = FormBatchLocked(clock_->Now());
      if (pending_batch_) {
        AdmitHeldLocked(&queued);
        device_cv_.notify_one();
      }
    }
    if (!ended.empty() || !queued.empty()) {
      lock.unlock();
      Notify(ended, queued);
      lock.lock();
      continue;
    }
    std::optional<SteadyTime> wake = NextWakeupLocked();
    if (wake) {
      // Production runs on the steady clock, so its time points are the condvar's.
      batcher_cv_.wait_until(lock, *wake);
    } else {
      batcher_cv_.wait(lock);
    }
  }
}

void Scheduler::DeviceLoop() {
  std::unique_lock<std::mutex> lock(mu_);
  while (true) {
    device_cv_.wait(lock, [&] { return stopping_ || pending_batch_.has_value(); });
    if (!pending_batch_) break;  // stopping with nothing to run
    Batch batch = std::move(*pending_batch_);
    pending_batch_.reset();
    lock.unlock();
    executor_->Execute(std::move(batch));
    lock.lock();
    BatchDoneLocked();
    batcher_cv_.notify_one();
    idle_cv_.notify_all();
  }
}

void Scheduler::StopAdmitting() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    admitting_ = false;
  }
  batcher_cv_.notify_all();  // a partial batch waiting for company leaves now
}

bool Scheduler::WaitIdle(Duration timeout) {
  std::unique_lock<std::mutex> lock(mu_);
  return idle_cv_.wait_for(lock, timeout, [&] {
    return queue_.empty() && held_.empty() && !executor_busy_ && !pending_batch_;
  });
}

void Scheduler::Stop() {
  Ended ended;
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_ && !batcher_.joinable() && !device_.joinable()) return;
    stopping_ = true;
    admitting_ = false;
    std::vector<FramePtr> victims(queue_.begin(), queue_.end());
    victims.insert(victims.end(), held_.begin(), held_.end());
    for (const FramePtr& f : victims) {
      EndLocked(f, EndReason::kStopping, absl::UnavailableError("the server stopped"), &ended);
    }
  }
  Notify(ended, {});
  batcher_cv_.notify_all();
  device_cv_.notify_all();
  if (batcher_.joinable()) batcher_.join();
  if (device_.joinable()) device_.join();
}

SchedulerStats Scheduler::stats() const {
  std::lock_guard<std::mutex> lock(mu_);
  SchedulerStats s = stats_;
  s.queued = queued_count_;
  s.ready = ready_count_;
  s.held_now = static_cast<int>(held_.size());
  s.running = running_;
  s.unreleased = 0;
  for (const auto& [id, c] : streams_) s.unreleased += c.unreleased;
  return s;
}

}  // namespace sm4depth::server
