// The session logic both back ends share: sequence numbers, the in-flight window, results handed
// back strictly in send order (answers may arrive in any order), callback or pull delivery,
// close, cancel and failure, each frame answered exactly once. A back end only moves frames:
// it is told when a frame is added, and calls Answer (or Fail) from any thread.
#ifndef SM4DEPTH_CLIENT_ORDERED_SESSION_H_
#define SM4DEPTH_CLIENT_ORDERED_SESSION_H_

#include <atomic>
#include <condition_variable>
#include <deque>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <thread>

#include "sm4depth/client.h"
#include "wire_conversion.h"

namespace sm4depth::client_internal {

class OrderedSession : public DepthSession {
 public:
  explicit OrderedSession(SessionOptions options);
  // Derived destructors call Cancel() and stop their own threads first (the hooks are virtual);
  // this one then waits for the delivery thread.
  ~OrderedSession() override;

  absl::StatusOr<uint64_t> Send(const DepthFrame& frame, SendMode mode) final;
  std::optional<DepthResult> Next() final;
  std::optional<DepthResult> Next(std::chrono::milliseconds timeout) final;
  absl::Status Close() final;
  void Cancel() final;
  SessionStats stats() const final;

 protected:
  struct Slot {
    std::shared_ptr<const v1::DepthRequest> request;
    FrameContext context;
    int attempts = 0;  // the back end counts its sends
    std::optional<DepthResult> result;
  };

  // Hooks, called without mu_ held.
  // A frame the back end cannot carry (e.g. over the message limit); checked before it is taken.
  virtual absl::Status CheckRequest(const v1::DepthRequest&) { return absl::OkStatus(); }
  virtual void OnFrameAdded(uint64_t sequence, std::shared_ptr<const v1::DepthRequest> request) = 0;
  virtual void OnClosing() = 0;
  virtual void OnCancelled() = 0;

  // For back ends, from any thread. Unknown or already answered sequence numbers are ignored
  // (false).
  bool Answer(uint64_t sequence, v1::DepthResponse response);
  // The session cannot go on: every frame without an answer is answered with status, Send
  // refuses new frames, Close returns status.
  void Fail(const absl::Status& status);

  // With mu_ held.
  std::map<uint64_t, Slot>::iterator FirstUnansweredLocked(uint64_t from = 0);
  bool EndedLocked() const { return cancelled_ || failed_; }

  mutable std::mutex mu_;
  std::map<uint64_t, Slot> slots_;  // sent, not yet handed to ready_ (answered or not)
  bool closing_ = false;
  bool cancelled_ = false;
  bool failed_ = false;
  SessionStats stats_;

 private:
  // Why Send takes no frame now (ended; with kNoWait, a full window), or OK.
  absl::Status RefusalLocked(SendMode mode) const;
  void DeliverLocked();  // moves the answered frames at the front to ready_
  void AnswerAllLocked(const absl::Status& status);
  bool DrainedLocked() const;  // no more frames can come and every one was handed over
  // `on_result` and `destroyed` are the delivery thread's own: the session may be destroyed from
  // inside the callback, and the loop then returns without touching it again.
  void DeliveryLoop(const std::function<void(DepthResult)>& on_result,
                    const std::atomic<bool>& destroyed);

  const SessionOptions options_;
  // Set by a destructor that runs on the delivery thread (the callback destroyed the session).
  const std::shared_ptr<std::atomic<bool>> destroyed_ = std::make_shared<std::atomic<bool>>(false);
  std::condition_variable cv_;  // window room, a ready result, everything answered
  std::deque<DepthResult> ready_;
  uint64_t next_sequence_ = 0;
  int64_t outstanding_ = 0;  // taken by Send and not yet consumed (Next, or callback returned)
  absl::Status status_;
  std::thread delivery_;
};

}  // namespace sm4depth::client_internal

#endif  // SM4DEPTH_CLIENT_ORDERED_SESSION_H_
