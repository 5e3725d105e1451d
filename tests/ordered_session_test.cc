// The client library's own concurrency, without gRPC: OrderedSession (client/ordered_session.h)
// is the part of every session that orders answers, holds the window, delivers results and
// ends the session, and both back ends run it. Here a back end answers from several threads in
// random order while the caller sends, takes results, closes, cancels, fails or destroys the
// session. Each test checks that every frame is answered exactly once, in send order, with its
// own answer or the status that ended the session.
//
// scripts/sanitizers.sh runs this under ThreadSanitizer as well as ASan + UBSan. TRAP: the
// other client tests cannot run under TSan (Debian's gRPC and Abseil are not instrumented, and
// TSan reports inside them); this one touches no gRPC, so its reports are about our code.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <deque>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "ordered_session.h"

namespace sm4depth::client_internal {
namespace {

constexpr int kAnswered = 11;  // OUT_OF_RANGE: a code no session ending uses

DepthFrame SmallFrame() {
  DepthFrame f;
  f.image = cv::Mat(12, 16, CV_8UC3, cv::Scalar(1, 2, 3));
  f.intrinsics = Intrinsics(20, 20);
  return f;
}

// Answers each frame from one of `threads` threads, in random order, after a random pause.
// Some frames are answered twice (the second answer must be ignored).
class ThreadedSession : public OrderedSession {
 public:
  ThreadedSession(SessionOptions options, int threads, unsigned seed)
      : OrderedSession(std::move(options)) {
    for (int t = 0; t < threads; ++t) {
      answerers_.emplace_back([this, seed, t] { AnswerLoop(seed * 31 + t); });
    }
  }
  ~ThreadedSession() override {
    Cancel();
    {
      std::lock_guard<std::mutex> lock(queue_mu_);
      stop_ = true;
    }
    queue_cv_.notify_all();
    for (auto& t : answerers_) t.join();
  }
  using OrderedSession::Fail;
  int64_t duplicates_accepted() const { return duplicates_accepted_.load(); }

 protected:
  void OnFrameAdded(uint64_t sequence, std::shared_ptr<const v1::DepthRequest> request) override {
    ASSERT_EQ(request->frame_id(), sequence);
    {
      std::lock_guard<std::mutex> lock(queue_mu_);
      queue_.push_back(sequence);
    }
    queue_cv_.notify_one();
  }
  void OnClosing() override {}
  void OnCancelled() override {}

 private:
  void AnswerLoop(unsigned seed) {
    std::mt19937 rng(seed);
    while (true) {
      uint64_t sequence;
      {
        std::unique_lock<std::mutex> lock(queue_mu_);
        queue_cv_.wait(lock, [&] { return stop_ || !queue_.empty(); });
        if (queue_.empty()) return;
        // Any queued frame, not the oldest: answers arrive out of order.
        const size_t pick = rng() % queue_.size();
        sequence = queue_[pick];
        queue_.erase(queue_.begin() + static_cast<std::ptrdiff_t>(pick));
      }
      std::this_thread::sleep_for(std::chrono::microseconds(rng() % 300));
      v1::DepthResponse response;
      response.set_frame_id(sequence);
      response.mutable_status()->set_code(kAnswered);
      response.mutable_status()->set_message("answer " + std::to_string(sequence));
      Answer(sequence, response);
      if (rng() % 8 == 0 && Answer(sequence, response)) duplicates_accepted_.fetch_add(1);
    }
  }

  std::mutex queue_mu_;
  std::condition_variable queue_cv_;
  std::deque<uint64_t> queue_;
  bool stop_ = false;
  std::vector<std::thread> answerers_;
  std::atomic<int64_t> duplicates_accepted_{0};
};

// Results must be 0, 1, 2, ... each with its own answer or, for frames the session's end
// overtook, the ending status (answered and overtaken frames may interleave).
void ExpectInOrder(const std::vector<DepthResult>& results, absl::StatusCode ending) {
  for (size_t i = 0; i < results.size(); ++i) {
    const DepthResult& r = results[i];
    ASSERT_EQ(r.sequence, i);
    if (static_cast<int>(r.status.code()) == kAnswered) {
      ASSERT_EQ(r.status.message(), "answer " + std::to_string(i));
    } else {
      ASSERT_EQ(r.status.code(), ending) << "frame " << i << ": " << r.status;
    }
  }
}

TEST(OrderedSession, PullModeHandsBackEveryFrameOnceInOrderWhileFourThreadsAnswer) {
  SessionOptions options;
  options.window = 8;
  ThreadedSession session(options, 4, 1);
  std::vector<DepthResult> results;
  std::thread taker([&] {
    while (auto r = session.Next()) results.push_back(std::move(*r));
  });
  constexpr int kFrames = 1500;
  const DepthFrame frame = SmallFrame();
  for (int i = 0; i < kFrames; ++i) ASSERT_TRUE(session.Send(frame, SendMode::kBlock).ok());
  EXPECT_TRUE(session.Close().ok());
  taker.join();
  ASSERT_EQ(results.size(), static_cast<size_t>(kFrames));
  ExpectInOrder(results, absl::StatusCode::kOk);
  EXPECT_EQ(session.duplicates_accepted(), 0);
  const SessionStats stats = session.stats();
  EXPECT_EQ(stats.sent, kFrames);
  EXPECT_EQ(stats.answered, kFrames);
  EXPECT_EQ(stats.in_flight, 0);
}

TEST(OrderedSession, CallbackModeWithASlowCallbackKeepsTheWindowAndTheOrder) {
  std::mutex mu;
  std::vector<DepthResult> results;
  std::atomic<int> in_callback{0};
  SessionOptions options;
  options.window = 3;
  options.on_result = [&](DepthResult r) {
    EXPECT_EQ(in_callback.fetch_add(1), 0) << "two callbacks at once";
    if (r.sequence % 16 == 0) std::this_thread::sleep_for(std::chrono::microseconds(500));
    {
      std::lock_guard<std::mutex> lock(mu);
      results.push_back(std::move(r));
    }
    in_callback.fetch_sub(1);
  };
  ThreadedSession session(options, 3, 2);
  constexpr int kFrames = 800;
  const DepthFrame frame = SmallFrame();
  for (int i = 0; i < kFrames; ++i) {
    ASSERT_TRUE(session.Send(frame, SendMode::kBlock).ok());
    EXPECT_LE(session.stats().in_flight, 3);
  }
  EXPECT_TRUE(session.Close().ok());
  std::lock_guard<std::mutex> lock(mu);
  ASSERT_EQ(results.size(), static_cast<size_t>(kFrames));
  ExpectInOrder(results, absl::StatusCode::kOk);
}

// Cancel, Fail or destruction at a random moment, from another thread, while frames are being
// sent, answered and taken: every frame sent is handed back once, in order.
enum class Ending { kCancel, kFail, kDestroy };

// Returns how many frames the ending overtook (answered with its status).
int RaceTheEnding(Ending ending, bool callback, unsigned seed) {
  std::mt19937 rng(seed);
  std::mutex mu;
  std::vector<DepthResult> results;
  SessionOptions options;
  options.window = 1 + static_cast<int>(rng() % 6);
  if (callback) {
    options.on_result = [&](DepthResult r) {
      std::lock_guard<std::mutex> lock(mu);
      results.push_back(std::move(r));
    };
  }
  auto session = std::make_unique<ThreadedSession>(options, 1 + static_cast<int>(rng() % 4), seed);
  // Destruction: the caller stops using the session first (sends that would block give up),
  // and in pull mode nobody takes results: the session is destroyed with frames in flight.
  const bool destroy = ending == Ending::kDestroy;
  std::atomic<int64_t> sent{0};
  std::atomic<bool> stop_sending{false};
  const int frames = 20 + static_cast<int>(rng() % 60);
  std::thread sender([&] {
    const DepthFrame frame = SmallFrame();
    while (sent.load() < frames) {
      auto seq = session->Send(frame, destroy ? SendMode::kNoWait : SendMode::kBlock);
      if (seq.ok()) {
        sent.fetch_add(1);
      } else if (IsWouldBlock(seq.status()) && !stop_sending.load()) {
        std::this_thread::yield();
      } else {
        break;  // the session ended (or, destroying, the caller stopped)
      }
    }
  });
  std::thread taker;
  if (!callback && !destroy) {
    taker = std::thread([&] {
      while (auto r = session->Next()) {
        std::lock_guard<std::mutex> lock(mu);
        results.push_back(std::move(*r));
      }
    });
  }
  std::this_thread::sleep_for(std::chrono::microseconds(rng() % 4000));
  absl::StatusCode code = absl::StatusCode::kCancelled;
  switch (ending) {
    case Ending::kCancel:
      session->Cancel();
      break;
    case Ending::kFail:
      code = absl::StatusCode::kUnavailable;
      session->Fail(absl::UnavailableError("the back end went away"));
      break;
    case Ending::kDestroy:
      stop_sending.store(true);
      break;
  }
  sender.join();
  if (destroy) {
    session.reset();  // answers and (with a callback) deliveries still under way
  } else {
    if (taker.joinable()) taker.join();
    const absl::Status closed = session->Close();
    EXPECT_EQ(closed.code(), code) << closed;
    session.reset();
  }
  std::lock_guard<std::mutex> lock(mu);
  if (destroy && !callback) {
    EXPECT_TRUE(results.empty());
    return 0;
  }
  // Every frame taken by Send is handed back, destruction included: the callback gets the
  // unanswered ones as CANCELLED before the session is gone.
  EXPECT_EQ(results.size(), static_cast<size_t>(sent.load())) << "seed " << seed;
  ExpectInOrder(results, code);
  return static_cast<int>(std::count_if(results.begin(), results.end(), [&](const DepthResult& r) {
    return r.status.code() == code;
  }));
}

// 40 seeds, pull and callback mode alternating.
void RaceFortyTimes(Ending ending) {
  int overtaken = 0;
  for (unsigned seed = 1; seed <= 40; ++seed) {
    overtaken += RaceTheEnding(ending, seed % 2 == 0, seed);
    if (::testing::Test::HasFatalFailure()) return;
  }
  // Otherwise every ending came after the last answer, and nothing was raced.
  EXPECT_GT(overtaken, 0);
  std::printf("%d frames overtaken by the ending over 40 runs\n", overtaken);
}

TEST(OrderedSession, CancelRacingSendsAnswersAndTakers) { RaceFortyTimes(Ending::kCancel); }

TEST(OrderedSession, FailureRacingSendsAnswersAndTakers) { RaceFortyTimes(Ending::kFail); }

TEST(OrderedSession, DestructionRacingSendsAnswersAndTakers) { RaceFortyTimes(Ending::kDestroy); }

TEST(OrderedSession, NoWaitSendsFromTwoThreadsNeverOverfillTheWindow) {
  SessionOptions options;
  options.window = 4;
  ThreadedSession session(options, 2, 3);
  std::atomic<int> taken{0}, refused{0};
  auto send = [&] {
    const DepthFrame frame = SmallFrame();
    for (int i = 0; i < 400; ++i) {
      auto seq = session.Send(frame, SendMode::kNoWait);
      if (seq.ok()) {
        taken.fetch_add(1);
      } else {
        ASSERT_TRUE(IsWouldBlock(seq.status())) << seq.status();
        refused.fetch_add(1);
        std::this_thread::yield();
      }
      ASSERT_LE(session.stats().in_flight, 4);
    }
  };
  std::vector<DepthResult> results;
  std::atomic<bool> done{false};
  std::thread taker([&] {
    while (auto r = session.Next()) results.push_back(std::move(*r));
    done.store(true);
  });
  std::thread a(send), b(send);
  a.join();
  b.join();
  EXPECT_TRUE(session.Close().ok());
  taker.join();
  EXPECT_EQ(taken.load() + refused.load(), 800);
  ASSERT_EQ(results.size(), static_cast<size_t>(taken.load()));
  ExpectInOrder(results, absl::StatusCode::kOk);
}

// From inside its own callback, Close() returns once every frame is answered, and the callbacks
// still due run after that one returns. It waited for that very callback to return, and the
// session (and every other Close) hung for good.
TEST(OrderedSession, CloseFromInsideTheCallbackReturnsAndTheRestAreDelivered) {
  std::mutex mu;
  std::vector<DepthResult> results;
  DepthSession* self = nullptr;
  std::atomic<bool> closed_inside{false};
  SessionOptions options;
  options.window = 4;
  options.on_result = [&](DepthResult r) {
    const uint64_t sequence = r.sequence;
    {
      std::lock_guard<std::mutex> lock(mu);
      results.push_back(std::move(r));
    }
    if (sequence == 1) {
      EXPECT_TRUE(self->Close().ok());
      closed_inside.store(true);
    }
  };
  ThreadedSession session(options, 2, 4);
  self = &session;
  const DepthFrame frame = SmallFrame();
  for (int i = 0; i < 4; ++i) ASSERT_TRUE(session.Send(frame, SendMode::kBlock).ok());
  EXPECT_TRUE(session.Close().ok());
  EXPECT_TRUE(closed_inside.load());
  std::lock_guard<std::mutex> lock(mu);
  ASSERT_EQ(results.size(), 4u);
  ExpectInOrder(results, absl::StatusCode::kOk);
}

// Destroyed from inside its own callback: no callback follows, and nothing touches the freed
// session (ASan and TSan run this). The loop went on after the callback, locking the freed mutex
// and calling back twice more.
TEST(OrderedSession, DestroyedFromInsideTheCallbackCallsBackNoMore) {
  for (int round = 0; round < 20; ++round) {
    std::atomic<int> callbacks{0};
    std::mutex mu;
    std::condition_variable cv;
    bool destroyed = false;
    std::unique_ptr<ThreadedSession> holder;
    std::atomic<bool> all_sent{false};
    SessionOptions options;
    options.window = 4;
    options.on_result = [&](DepthResult r) {
      callbacks.fetch_add(1);
      if (r.sequence == 1) {
        // Not while the test's thread still sends on it (that would be the test's own race).
        while (!all_sent.load()) std::this_thread::sleep_for(std::chrono::milliseconds(1));
        holder.reset();
        std::lock_guard<std::mutex> lock(mu);
        destroyed = true;
        cv.notify_all();
      }
    };
    holder = std::make_unique<ThreadedSession>(options, 2, 5 + round);
    const DepthFrame frame = SmallFrame();
    for (int i = 0; i < 4; ++i) ASSERT_TRUE(holder->Send(frame, SendMode::kBlock).ok());
    all_sent.store(true);
    {
      std::unique_lock<std::mutex> lock(mu);
      ASSERT_TRUE(cv.wait_for(lock, std::chrono::seconds(10), [&] { return destroyed; }));
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
    EXPECT_EQ(callbacks.load(), 2) << "round " << round;
  }
}

// A timeout too large for the clock waits (it overflowed and returned at once).
TEST(OrderedSession, NextWithAHugeTimeoutWaitsForTheResult) {
  SessionOptions options;
  options.window = 2;
  ThreadedSession session(options, 1, 6);
  ASSERT_TRUE(session.Send(SmallFrame(), SendMode::kBlock).ok());
  auto r = session.Next(std::chrono::milliseconds::max() / 2);
  ASSERT_TRUE(r.has_value());
  EXPECT_EQ(r->sequence, 0u);
  EXPECT_TRUE(session.Close().ok());
}

}  // namespace
}  // namespace sm4depth::client_internal
