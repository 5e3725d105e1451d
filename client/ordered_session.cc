#include "ordered_session.h"

#include <algorithm>

#include "absl/strings/str_cat.h"

namespace sm4depth::client_internal {

OrderedSession::OrderedSession(SessionOptions options) : options_(std::move(options)) {
  if (options_.on_result) {
    delivery_ = std::thread([this, on_result = options_.on_result, destroyed = destroyed_] {
      DeliveryLoop(on_result, *destroyed);
    });
  }
}

OrderedSession::~OrderedSession() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (!cancelled_ && !failed_) {
      cancelled_ = closing_ = true;
      AnswerAllLocked(absl::CancelledError("the session was destroyed"));
    }
  }
  cv_.notify_all();
  if (delivery_.joinable() && delivery_.get_id() != std::this_thread::get_id()) delivery_.join();
  if (delivery_.joinable()) {
    // TRAP: destroyed from inside its own callback. The loop went on after the callback
    // returned, locking the freed mutex and calling back for the results still queued (a
    // use-after-free under valgrind). Told here, it returns at once; no further callbacks.
    destroyed_->store(true);
    delivery_.detach();
  }
}

absl::StatusOr<uint64_t> OrderedSession::Send(const DepthFrame& frame, SendMode mode) {
  if (options_.window < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("session window must be at least 1, got ", options_.window));
  }
  // An ended session, or a full window without waiting, says so at once: the checks below may
  // wait (a remote session asks a server for its message limit), and an ended session waited
  // a connect timeout again before it returned its status.
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (absl::Status st = RefusalLocked(mode); !st.ok()) return st;
  }
  FrameContext context;
  // Encoding happens outside the lock; the sequence number is fixed below, in taking order.
  const Clock::time_point building = Clock::now();
  auto request = BuildDepthRequest(frame, options_.request, 0, &context);
  if (!request.ok()) return request.status();
  if (absl::Status st = CheckRequest(*request); !st.ok()) return st;

  uint64_t sequence;
  std::shared_ptr<v1::DepthRequest> shared;
  {
    std::unique_lock<std::mutex> lock(mu_);
    if (absl::Status st = RefusalLocked(mode); !st.ok()) return st;
    if (outstanding_ >= options_.window) {
      cv_.wait(lock, [&] {
        return outstanding_ < options_.window || !RefusalLocked(SendMode::kBlock).ok();
      });
      if (absl::Status st = RefusalLocked(SendMode::kBlock); !st.ok()) return st;
    }
    // The round trip counts from the frame's taking (its encoding included), not the wait for
    // room in the window before it: that wait is the caller's backpressure, not latency.
    const Clock::duration encoding = context.sent_at - building;
    context.sent_at = Clock::now() - encoding;
    sequence = next_sequence_++;
    request->set_frame_id(sequence);
    context.sequence = sequence;
    if (frame.index < 0) context.index = static_cast<int64_t>(sequence);
    shared = std::make_shared<v1::DepthRequest>(std::move(*request));
    Slot& slot = slots_[sequence];
    slot.request = shared;
    slot.context = std::move(context);
    ++outstanding_;
    ++stats_.sent;
  }
  OnFrameAdded(sequence, std::move(shared));
  return sequence;
}

absl::Status OrderedSession::RefusalLocked(SendMode mode) const {
  if (failed_) return status_;
  if (cancelled_) return absl::CancelledError("the session was cancelled");
  if (closing_) return absl::FailedPreconditionError("the session is closed");
  if (mode == SendMode::kNoWait && outstanding_ >= options_.window) {
    return absl::ResourceExhaustedError(absl::StrCat(
        "would block: ", options_.window, " frames in flight (the session's window)"));
  }
  return absl::OkStatus();
}

std::map<uint64_t, OrderedSession::Slot>::iterator OrderedSession::FirstUnansweredLocked(
    uint64_t from) {
  for (auto it = slots_.lower_bound(from); it != slots_.end(); ++it) {
    if (!it->second.result) return it;
  }
  return slots_.end();
}

void OrderedSession::DeliverLocked() {
  bool moved = false;
  while (!slots_.empty() && slots_.begin()->second.result) {
    ready_.push_back(std::move(*slots_.begin()->second.result));
    slots_.erase(slots_.begin());
    moved = true;
  }
  if (moved) cv_.notify_all();
}

bool OrderedSession::Answer(uint64_t sequence, v1::DepthResponse response) {
  FrameContext context;
  int attempts = 0;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = slots_.find(sequence);
    if (it == slots_.end() || it->second.result) return false;
    context = it->second.context;
    attempts = it->second.attempts;
  }
  // Decoding the depth map happens outside the lock.
  DepthResult result = ResultFromResponse(std::move(response), context, attempts);
  std::lock_guard<std::mutex> lock(mu_);
  auto it = slots_.find(sequence);
  if (it == slots_.end() || it->second.result) return false;
  it->second.result = std::move(result);
  DeliverLocked();
  return true;
}

void OrderedSession::AnswerAllLocked(const absl::Status& status) {
  for (auto& [sequence, slot] : slots_) {
    if (!slot.result) slot.result = ResultWithStatus(slot.context, status, slot.attempts);
  }
  DeliverLocked();
  cv_.notify_all();
}

void OrderedSession::Fail(const absl::Status& status) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (cancelled_ || failed_) return;
    failed_ = true;
    status_ = status;
    AnswerAllLocked(status);
  }
  cv_.notify_all();
}

void OrderedSession::Cancel() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (cancelled_ || failed_ || DrainedLocked()) return;  // nothing left to cancel
    cancelled_ = closing_ = true;
    status_ = absl::CancelledError("the session was cancelled");
    AnswerAllLocked(status_);
  }
  OnCancelled();
  cv_.notify_all();
}

bool OrderedSession::DrainedLocked() const {
  return (closing_ || cancelled_ || failed_) && slots_.empty();
}

std::optional<DepthResult> OrderedSession::Next() {
  return Next(std::chrono::milliseconds::max());
}

std::optional<DepthResult> OrderedSession::Next(std::chrono::milliseconds timeout) {
  if (options_.on_result) return std::nullopt;  // results go to the callback
  std::unique_lock<std::mutex> lock(mu_);
  auto ready = [&] { return !ready_.empty() || DrainedLocked(); };
  // TRAP: wait_for adds the timeout to the clock's now; a huge one (milliseconds::max() / 2)
  // overflowed into the past and returned at once. Over a year is waited for without end.
  if (timeout >= std::chrono::hours(24 * 365)) {
    cv_.wait(lock, ready);
  } else if (!cv_.wait_for(lock, timeout, ready)) {
    return std::nullopt;
  }
  if (ready_.empty()) return std::nullopt;
  DepthResult r = std::move(ready_.front());
  ready_.pop_front();
  --outstanding_;
  ++stats_.answered;
  cv_.notify_all();
  return r;
}

void OrderedSession::DeliveryLoop(const std::function<void(DepthResult)>& on_result,
                                  const std::atomic<bool>& destroyed) {
  std::unique_lock<std::mutex> lock(mu_);
  while (true) {
    cv_.wait(lock, [&] { return !ready_.empty() || DrainedLocked(); });
    if (ready_.empty()) return;
    DepthResult r = std::move(ready_.front());
    ready_.pop_front();
    lock.unlock();
    on_result(std::move(r));
    if (destroyed.load()) return;  // `this` is gone
    lock.lock();
    --outstanding_;
    ++stats_.answered;
    cv_.notify_all();
  }
}

absl::Status OrderedSession::Close() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    closing_ = true;
  }
  OnClosing();
  cv_.notify_all();
  {
    std::unique_lock<std::mutex> lock(mu_);
    // TRAP: called from inside a callback, the wait for every callback to return could never
    // end (this one is still running), and the session hung for good. From there Close()
    // waits for every answer; the callbacks still due run once this one returns.
    const bool in_callback =
        delivery_.joinable() && delivery_.get_id() == std::this_thread::get_id();
    if (options_.on_result && !in_callback) {
      cv_.wait(lock, [&] { return outstanding_ == 0 && slots_.empty(); });
    } else {
      cv_.wait(lock, [&] { return slots_.empty(); });
    }
  }
  if (delivery_.joinable() && delivery_.get_id() != std::this_thread::get_id()) delivery_.join();
  std::lock_guard<std::mutex> lock(mu_);
  return status_;
}

SessionStats OrderedSession::stats() const {
  std::lock_guard<std::mutex> lock(mu_);
  SessionStats s = stats_;
  s.in_flight = outstanding_;
  return s;
}

}  // namespace sm4depth::client_internal
