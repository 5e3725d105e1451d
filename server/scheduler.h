// The dynamic batch scheduler: admission with per-stream and global limits and a drop policy,
// batch formation across all streams, deadlines and cancellation. It knows neither gRPC nor
// LibTorch: frames are ScheduledFrames, the network is a BatchExecutor, time is a
// ClockSource, so every rule is testable with a fake model and a fake clock (Poll()).
//
// A frame's life: Admit (counts toward the queue from arrival, while it is preprocessed)
// -> MarkReady (eligible for a batch) -> dispatched in a batch -> executed -> Release (its
// answer is written; frees the stream's in-flight slot). A frame can instead end early:
// dropped by the policy, expired, cancelled with its stream (FrameSink::OnFrameEnded) or
// withdrawn by its owner (preprocessing failed). Every frame that is admitted, held or
// rejected is either run or ended through the sink: none is lost silently.
#ifndef SM4DEPTH_SERVER_SCHEDULER_H_
#define SM4DEPTH_SERVER_SCHEDULER_H_

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <thread>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth::server {

using SteadyTime = std::chrono::steady_clock::time_point;
using Duration = std::chrono::steady_clock::duration;

class ClockSource {
 public:
  virtual ~ClockSource() = default;
  virtual SteadyTime Now() const = 0;
};

class SteadyClock : public ClockSource {
 public:
  SteadyTime Now() const override { return std::chrono::steady_clock::now(); }
};

// A clock that moves only when told (tests).
class FakeClock : public ClockSource {
 public:
  SteadyTime Now() const override { return now_; }
  void Advance(Duration d) { now_ += d; }

 private:
  SteadyTime now_ = SteadyTime{} + std::chrono::hours(1);
};

enum class DropPolicy {
  kBlock,       // hold the stream's next frame (and so its reads) until there is room
  kDropOldest,  // make room by ending the oldest queued frame with RESOURCE_EXHAUSTED
  kLatestOnly,  // keep one queued frame per stream: a new frame supersedes the queued one
};
absl::StatusOr<DropPolicy> ParseDropPolicy(absl::string_view name);  // block, drop-oldest, ...
const char* DropPolicyName(DropPolicy p);

// What the scheduler knows of a frame. The service derives its per-frame state from it.
class ScheduledFrame {
 public:
  ScheduledFrame(uint64_t stream_id, SteadyTime arrival, std::optional<SteadyTime> deadline)
      : stream_id_(stream_id), arrival_(arrival), deadline_(deadline) {}
  virtual ~ScheduledFrame() = default;
  uint64_t stream_id() const { return stream_id_; }
  SteadyTime arrival() const { return arrival_; }
  std::optional<SteadyTime> deadline() const { return deadline_; }
  // When the frame was queued (after any hold) and when its batch was formed.
  SteadyTime queued_at() const { return queued_at_; }
  SteadyTime dispatched_at() const { return dispatched_at_; }
  // Numbered as frames are queued (in the queue's order, which is the order batches take
  // them in), set before the frame is handed out for preparation: the frame's slot in the
  // model's input ring (InputPool::AcquireInSequence), so that a batch is one block of memory.
  uint64_t sequence() const { return sequence_; }

 private:
  friend class Scheduler;
  enum class State { kNew, kHeld, kPreparing, kReady, kDispatched, kEnded, kReleased };
  const uint64_t stream_id_;
  const SteadyTime arrival_;
  const std::optional<SteadyTime> deadline_;
  State state_ = State::kNew;
  bool counted_ = false;  // admitted into the stream's counts (so Release must uncount it)
  uint64_t sequence_ = 0;
  SteadyTime queued_at_{};
  SteadyTime ready_at_{};
  SteadyTime dispatched_at_{};
};
using FramePtr = std::shared_ptr<ScheduledFrame>;

struct Batch {
  std::vector<FramePtr> frames;
  SteadyTime formed_at{};
};

// Told about frames the scheduler ends or admits on its own. Called without the scheduler's
// lock held, from whichever thread caused the event; implementations must not block.
class FrameSink {
 public:
  virtual ~FrameSink() = default;
  // The frame will not run: dropped (RESOURCE_EXHAUSTED), expired (DEADLINE_EXCEEDED),
  // cancelled with its stream (CANCELLED), or refused while stopping (UNAVAILABLE).
  virtual void OnFrameEnded(const FramePtr& frame, const absl::Status& reason) = 0;
  // A frame that Admit() held (kHeld) is now queued: preprocess it, read the next one.
  virtual void OnFrameQueued(const FramePtr& frame) = 0;
};

// Runs a batch on the device worker thread. When Execute returns the scheduler forms the
// next batch; completing the frames' answers (e.g. postprocessing elsewhere) is the executor's.
class BatchExecutor {
 public:
  virtual ~BatchExecutor() = default;
  virtual void Execute(Batch batch) = 0;
};

struct SchedulerOptions {
  int max_batch_size = 4;
  Duration max_queue_delay = std::chrono::milliseconds(5);
  int max_queue_frames = 64;        // admitted and not yet dispatched, over all streams
  int max_inflight_per_stream = 4;  // admitted and not yet released, per stream
  DropPolicy drop_policy = DropPolicy::kBlock;
};

struct SchedulerStats {
  int64_t admitted = 0;
  int64_t held = 0;                  // times a frame had to wait (block policy)
  int64_t dropped_queue_full = 0;
  int64_t dropped_stream_limit = 0;
  int64_t superseded = 0;            // latest-only replacements
  int64_t expired = 0;
  int64_t cancelled = 0;
  int64_t refused_stopping = 0;
  int64_t batches = 0;
  int64_t batched_frames = 0;
  std::vector<int64_t> batches_by_size;  // index = frames in the batch
  int queued = 0;                    // preparing + ready
  int ready = 0;
  int held_now = 0;
  int running = 0;                   // frames in the batch being executed
  int unreleased = 0;                // admitted, not yet released (all streams)
};

enum class Admission { kQueued, kHeld, kRejected };

class Scheduler {
 public:
  Scheduler(const SchedulerOptions& options, const ClockSource* clock, FrameSink* sink);
  ~Scheduler();
  Scheduler(const Scheduler&) = delete;
  Scheduler& operator=(const Scheduler&) = delete;

  const SchedulerOptions& options() const { return options_; }

  // A new frame. kQueued: preprocess it now. kHeld (block policy): the scheduler keeps it and
  // calls OnFrameQueued when there is room. kRejected: OnFrameEnded has been called.
  Admission Admit(const FramePtr& frame);
  // Preprocessing finished: the frame may join a batch. No-op if it already ended.
  void MarkReady(const FramePtr& frame);
  // The owner ends the frame itself (preprocessing failed); no sink call.
  void Withdraw(const FramePtr& frame);
  // The frame's answer has been delivered (or discarded): frees its stream's in-flight slot.
  void Release(const FramePtr& frame);
  // Ends the stream's held and queued frames with CANCELLED; frames already in a batch run.
  void CancelStream(uint64_t stream_id);

  // Manual stepping, for tests with a FakeClock: ends expired frames, and forms the next batch
  // if the executor is idle and a batch is due (max_batch_size ready frames, or the oldest ready
  // frame has waited max_queue_delay). The caller executes it and then calls BatchDone().
  std::optional<Batch> Poll();
  void BatchDone();
  // When Poll could next produce a batch without new events (the oldest ready frame's delay).
  std::optional<SteadyTime> NextWakeup() const;

  // Production: a batcher thread running Poll and a device thread running the executor.
  void Start(BatchExecutor* executor);
  // Refuse new frames (UNAVAILABLE) from now on; queued frames still run.
  void StopAdmitting();
  // Blocks until nothing is queued, held or running (or the timeout passes). True if idle.
  bool WaitIdle(Duration timeout);
  // Ends everything still queued with UNAVAILABLE and joins the threads.
  void Stop();

  SchedulerStats stats() const;

 private:
  struct StreamCounts {
    int unreleased = 0;  // admitted, not released
    int active = 0;      // admitted, not ended (preparing, ready or dispatched)
  };
  using Ended = std::vector<std::pair<FramePtr, absl::Status>>;
  enum class EndReason { kQueueFull, kStreamLimit, kSuperseded, kExpired, kCancelled, kStopping,
                         kWithdrawn, kRejected };

  // All with mu_ held.
  bool HasRoomLocked(uint64_t stream_id) const;
  void QueueLocked(const FramePtr& frame);
  void EndLocked(const FramePtr& frame, EndReason why, absl::Status reason, Ended* ended);
  bool EvictOldestQueuedLocked(std::optional<uint64_t> stream_id, EndReason why,
                               const absl::Status& reason, Ended* ended);
  std::optional<SteadyTime> NextWakeupLocked() const;
  // Ready frames that may join a batch now, in arrival order (see the .cc).
  std::vector<FramePtr> EligibleLocked() const;
  void BatchDoneLocked();
  void AdmitHeldLocked(std::vector<FramePtr>* queued);
  void ExpireLocked(SteadyTime now, Ended* ended);
  std::optional<Batch> FormBatchLocked(SteadyTime now);
  void Notify(const Ended& ended, const std::vector<FramePtr>& queued);

  void BatcherLoop();
  void DeviceLoop();

  const SchedulerOptions options_;
  const ClockSource* clock_;
  FrameSink* sink_;

  mutable std::mutex mu_;
  std::condition_variable batcher_cv_;  // new ready frame, executor idle, stop
  std::condition_variable device_cv_;   // a batch to run, stop
  std::condition_variable idle_cv_;     // something finished
  std::deque<FramePtr> queue_;          // preparing and ready frames, in arrival order
  std::deque<FramePtr> held_;           // block policy: frames waiting for room
  std::map<uint64_t, StreamCounts> streams_;
  int queued_count_ = 0;
  int ready_count_ = 0;
  uint64_t next_sequence_ = 0;
  bool executor_busy_ = false;
  int running_ = 0;
  bool admitting_ = true;
  bool stopping_ = false;
  std::optional<Batch> pending_batch_;
  std::vector<FramePtr> running_frames_;
  SchedulerStats stats_;

  BatchExecutor* executor_ = nullptr;
  std::thread batcher_;
  std::thread device_;
};

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_SCHEDULER_H_
