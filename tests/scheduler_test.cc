// The scheduler with a fake model and a fake clock: batch formation and its delay bound,
// queue overflow, the three drop policies, deadlines and cancellation.
#include "scheduler.h"

#include <gtest/gtest.h>

#include <atomic>
#include <limits>
#include <mutex>
#include <set>
#include <thread>

namespace sm4depth::server {
namespace {

using std::chrono::milliseconds;

struct TestFrame : ScheduledFrame {
  TestFrame(uint64_t stream, int n, SteadyTime t, std::optional<SteadyTime> deadline)
      : ScheduledFrame(stream, t, deadline), number(n) {}
  int number;
};

class RecordingSink : public FrameSink {
 public:
  void OnFrameEnded(const FramePtr& f, const absl::Status& s) override {
    std::lock_guard<std::mutex> l(mu);
    ended.emplace_back(static_cast<TestFrame*>(f.get())->number, s);
  }
  void OnFrameQueued(const FramePtr& f) override {
    std::lock_guard<std::mutex> l(mu);
    queued.push_back(static_cast<TestFrame*>(f.get())->number);
  }
  int CountEnded(absl::StatusCode code) {
    std::lock_guard<std::mutex> l(mu);
    int n = 0;
    for (auto& [num, s] : ended) n += s.code() == code;
    return n;
  }
  std::mutex mu;
  std::vector<std::pair<int, absl::Status>> ended;
  std::vector<int> queued;
};

class SchedulerTest : public ::testing::Test {
 protected:
  void Make(SchedulerOptions o) { scheduler = std::make_unique<Scheduler>(o, &clock, &sink); }

  FramePtr Frame(uint64_t stream, std::optional<Duration> timeout = std::nullopt) {
    std::optional<SteadyTime> deadline;
    if (timeout) deadline = clock.Now() + *timeout;
    return std::make_shared<TestFrame>(stream, next++, clock.Now(), deadline);
  }
  // Admits and (when queued) marks ready, as the service does after preprocessing.
  FramePtr Ready(uint64_t stream, std::optional<Duration> timeout = std::nullopt) {
    FramePtr f = Frame(stream, timeout);
    last_admission = scheduler->Admit(f);
    if (last_admission == Admission::kQueued) scheduler->MarkReady(f);
    return f;
  }
  static std::vector<int> Numbers(const Batch& b) {
    std::vector<int> v;
    for (const auto& f : b.frames) v.push_back(static_cast<TestFrame*>(f.get())->number);
    return v;
  }

  FakeClock clock;
  RecordingSink sink;
  std::unique_ptr<Scheduler> scheduler;
  Admission last_admission = Admission::kQueued;
  int next = 0;
};

SchedulerOptions Options(int batch, int delay_ms, int queue, int inflight, DropPolicy p) {
  SchedulerOptions o;
  o.max_batch_size = batch;
  o.max_queue_delay = milliseconds(delay_ms);
  o.max_queue_frames = queue;
  o.max_inflight_per_stream = inflight;
  o.drop_policy = p;
  return o;
}

TEST_F(SchedulerTest, PartialBatchWaitsExactlyTheQueueDelay) {
  Make(Options(4, 10, 64, 4, DropPolicy::kBlock));
  Ready(1);
  clock.Advance(milliseconds(3));
  Ready(2);
  EXPECT_FALSE(scheduler->Poll());
  ASSERT_TRUE(scheduler->NextWakeup());
  EXPECT_EQ(*scheduler->NextWakeup(), clock.Now() + milliseconds(7));  // first frame's bound
  clock.Advance(milliseconds(6));
  EXPECT_FALSE(scheduler->Poll());
  clock.Advance(milliseconds(1));
  auto batch = scheduler->Poll();
  ASSERT_TRUE(batch);
  EXPECT_EQ(Numbers(*batch), (std::vector<int>{0, 1}));
}

TEST_F(SchedulerTest, FullBatchLeavesAtOnceAndFormsAcrossStreams) {
  Make(Options(3, 1000, 64, 4, DropPolicy::kBlock));
  Ready(10);
  Ready(20);
  EXPECT_FALSE(scheduler->Poll());
  Ready(30);
  Ready(10);
  auto batch = scheduler->Poll();
  ASSERT_TRUE(batch);
  std::set<uint64_t> streams;
  for (const auto& f : batch->frames) streams.insert(f->stream_id());
  EXPECT_EQ(Numbers(*batch), (std::vector<int>{0, 1, 2}));
  EXPECT_EQ(streams, (std::set<uint64_t>{10, 20, 30}));
  EXPECT_EQ(scheduler->stats().batches_by_size[3], 1);
}

TEST_F(SchedulerTest, FramesAccumulateWhileTheExecutorIsBusy) {
  Make(Options(4, 0, 64, 8, DropPolicy::kBlock));
  Ready(1);
  auto first = scheduler->Poll();
  ASSERT_TRUE(first);
  EXPECT_EQ(first->frames.size(), 1u);
  for (int i = 0; i < 3; ++i) Ready(1 + i);
  clock.Advance(milliseconds(50));
  EXPECT_FALSE(scheduler->Poll()) << "no second batch while the first runs";
  scheduler->BatchDone();
  auto second = scheduler->Poll();
  ASSERT_TRUE(second);
  EXPECT_EQ(second->frames.size(), 3u);
}

TEST_F(SchedulerTest, BatchesTakeConsecutiveSequenceNumbersStartingAtMultiplesOfTheBatch) {
  // The numbers pick the frames' slots in the model's input ring: a batch whose numbers follow
  // one another (and start at a multiple of the batch size, so it never passes the ring's end)
  // runs on the ring's memory as it lies.
  Make(Options(4, 10, 64, 16, DropPolicy::kBlock));
  auto sequences = [](const Batch& b) {
    std::vector<uint64_t> v;
    for (const auto& f : b.frames) v.push_back(f->sequence());
    return v;
  };
  for (int i = 0; i < 8; ++i) Ready(1 + i % 3);  // three streams, queue order 0..7
  auto first = scheduler->Poll();
  ASSERT_TRUE(first);
  EXPECT_EQ(sequences(*first), (std::vector<uint64_t>{0, 1, 2, 3}));
  scheduler->BatchDone();
  auto second = scheduler->Poll();
  ASSERT_TRUE(second);
  EXPECT_EQ(sequences(*second), (std::vector<uint64_t>{4, 5, 6, 7}));
  scheduler->BatchDone();
  // A partial batch (the delay passed with two frames) that empties the queue: the next frame
  // starts at the next multiple of four.
  Ready(1);
  Ready(2);
  clock.Advance(milliseconds(10));
  auto partial = scheduler->Poll();
  ASSERT_TRUE(partial);
  EXPECT_EQ(sequences(*partial), (std::vector<uint64_t>{8, 9}));
  scheduler->BatchDone();
  for (int i = 0; i < 4; ++i) Ready(3);
  auto realigned = scheduler->Poll();
  ASSERT_TRUE(realigned);
  EXPECT_EQ(sequences(*realigned), (std::vector<uint64_t>{12, 13, 14, 15}));
  scheduler->BatchDone();
  // A partial batch that leaves frames queued does not renumber them.
  for (int i = 0; i < 3; ++i) Ready(4);
  FramePtr preparing = Frame(5);
  ASSERT_EQ(scheduler->Admit(preparing), Admission::kQueued);  // not ready yet
  Ready(6);
  clock.Advance(milliseconds(10));
  auto skipped = scheduler->Poll();
  ASSERT_TRUE(skipped);
  EXPECT_EQ(sequences(*skipped), (std::vector<uint64_t>{16, 17, 18, 20}));
  EXPECT_EQ(preparing->sequence(), 19u);
}

TEST_F(SchedulerTest, PreparingFramesAreNotBatchedButCountTowardTheQueue) {
  Make(Options(4, 0, 2, 8, DropPolicy::kBlock));
  FramePtr a = Frame(1);
  ASSERT_EQ(scheduler->Admit(a), Admission::kQueued);
  EXPECT_FALSE(scheduler->Poll());
  FramePtr b = Frame(2);
  ASSERT_EQ(scheduler->Admit(b), Admission::kQueued);
  EXPECT_EQ(scheduler->Admit(Frame(3)), Admission::kHeld);  // two preparing fill the queue
  scheduler->MarkReady(a);
  auto batch = scheduler->Poll();
  ASSERT_TRUE(batch);
  EXPECT_EQ(Numbers(*batch), (std::vector<int>{0}));
  EXPECT_EQ(sink.queued, (std::vector<int>{2}));  // dispatch made room for the held frame
}

TEST_F(SchedulerTest, AStreamsFramesAreDispatchedInArrivalOrder) {
  // Decoding finishes out of order on the pool: a ready frame waits for its stream's earlier
  // frame still being prepared (video stabilisation sees a stream's frames in order); other
  // streams' frames are not held up by it.
  Make(Options(4, 5, 64, 8, DropPolicy::kBlock));
  FramePtr a0 = Frame(1);
  ASSERT_EQ(scheduler->Admit(a0), Admission::kQueued);
  Ready(1);  // a1, ready first
  Ready(2);  // b0
  clock.Advance(milliseconds(5));
  auto first = scheduler->Poll();
  ASSERT_TRUE(first);
  EXPECT_EQ(Numbers(*first), (std::vector<int>{2})) << "a1 must not overtake a0";
  scheduler->BatchDone();
  clock.Advance(milliseconds(50));
  EXPECT_FALSE(scheduler->Poll());
  EXPECT_FALSE(scheduler->NextWakeup()) << "a1 alone must not wake the batcher";
  scheduler->MarkReady(a0);
  auto second = scheduler->Poll();  // a1 has waited long enough: at once
  ASSERT_TRUE(second);
  EXPECT_EQ(Numbers(*second), (std::vector<int>{0, 1}));
  scheduler->BatchDone();
  // A frame withdrawn (its preprocessing failed) no longer holds its stream back.
  FramePtr a2 = Frame(1);
  ASSERT_EQ(scheduler->Admit(a2), Admission::kQueued);
  Ready(1);  // a3
  clock.Advance(milliseconds(5));
  EXPECT_FALSE(scheduler->Poll());
  scheduler->Withdraw(a2);
  auto third = scheduler->Poll();
  ASSERT_TRUE(third);
  EXPECT_EQ(Numbers(*third), (std::vector<int>{4}));
}

TEST_F(SchedulerTest, QueueOverflowDropsExactlyTheOldestFramesUnderDropOldest) {
  Make(Options(4, 1000, 5, 4, DropPolicy::kDropOldest));
  for (int s = 0; s < 8; ++s) Ready(100 + s);  // eight streams, one frame each
  EXPECT_EQ(sink.CountEnded(absl::StatusCode::kResourceExhausted), 3);
  std::vector<int> dropped;
  for (auto& [n, st] : sink.ended) dropped.push_back(n);
  EXPECT_EQ(dropped, (std::vector<int>{0, 1, 2}));
  EXPECT_EQ(scheduler->stats().dropped_queue_full, 3);
  EXPECT_EQ(scheduler->stats().queued, 5);
}

TEST_F(SchedulerTest, QueueOverflowHoldsUnderBlockAndAdmitsWhenRoomAppears) {
  Make(Options(4, 0, 5, 4, DropPolicy::kBlock));
  int held = 0;
  for (int s = 0; s < 8; ++s) {
    Ready(100 + s);
    held += last_admission == Admission::kHeld;
  }
  EXPECT_EQ(held, 3);
  EXPECT_TRUE(sink.ended.empty()) << "block never drops";
  auto batch = scheduler->Poll();  // takes 4 of the 5 queued
  ASSERT_TRUE(batch);
  EXPECT_EQ(sink.queued, (std::vector<int>{5, 6, 7}));
  EXPECT_EQ(scheduler->stats().queued, 4);
}

TEST_F(SchedulerTest, PerStreamLimitHoldsTheNextFrameUntilOneIsReleased) {
  Make(Options(4, 0, 64, 2, DropPolicy::kBlock));
  FramePtr a = Ready(7);
  Ready(7);
  Ready(7);
  EXPECT_EQ(last_admission, Admission::kHeld);
  Ready(8);  // another stream is not blocked by stream 7's limit
  EXPECT_EQ(last_admission, Admission::kQueued);
  auto batch = scheduler->Poll();
  ASSERT_TRUE(batch);
  scheduler->BatchDone();
  EXPECT_TRUE(sink.queued.empty()) << "still unreleased: answers not yet delivered";
  scheduler->Release(a);
  EXPECT_EQ(sink.queued, (std::vector<int>{2}));
}

TEST_F(SchedulerTest, DropOldestEvictsTheStreamsOldestQueuedFrameAtItsLimit) {
  Make(Options(4, 1000, 64, 2, DropPolicy::kDropOldest));
  Ready(7);
  Ready(7);
  Ready(9);
  Ready(7);  // stream 7 at its limit: its oldest queued frame (0) goes
  ASSERT_EQ(sink.ended.size(), 1u);
  EXPECT_EQ(sink.ended[0].first, 0);
  EXPECT_EQ(sink.ended[0].second.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(sink.ended[0].second.message().find("2 frames in flight"), std::string::npos);
  EXPECT_EQ(scheduler->stats().dropped_stream_limit, 1);
}

TEST_F(SchedulerTest, TheLargestPerStreamLimitAdmitsUnderEveryPolicy) {
  // --max-inflight-per-stream takes any positive int: the writer's backlog bound, 4 x the
  // limit, overflowed above 2^29 and held every frame under drop-oldest and latest-only.
  for (DropPolicy p : {DropPolicy::kBlock, DropPolicy::kDropOldest, DropPolicy::kLatestOnly}) {
    Make(Options(4, 1000, 64, std::numeric_limits<int>::max(), p));
    Ready(7);
    EXPECT_EQ(last_admission, Admission::kQueued) << DropPolicyName(p);
    EXPECT_EQ(scheduler->stats().held_now, 0) << DropPolicyName(p);
    scheduler.reset();
  }
}

TEST_F(SchedulerTest, LatestOnlyKeepsOneQueuedFramePerStream) {
  Make(Options(1, 0, 64, 4, DropPolicy::kLatestOnly));
  Ready(5);
  auto running = scheduler->Poll();  // frame 0 runs
  ASSERT_TRUE(running);
  for (int i = 0; i < 5; ++i) Ready(5);  // frames 1..5 arrive while it runs
  Ready(6);                              // another stream is untouched
  EXPECT_EQ(scheduler->stats().superseded, 4);
  std::vector<int> superseded;
  for (auto& [n, s] : sink.ended) superseded.push_back(n);
  EXPECT_EQ(superseded, (std::vector<int>{1, 2, 3, 4}));
  scheduler->BatchDone();
  auto next_batch = scheduler->Poll();
  ASSERT_TRUE(next_batch);
  EXPECT_EQ(Numbers(*next_batch), (std::vector<int>{5}));  // the latest of stream 5
}

TEST_F(SchedulerTest, ExpiredFrameIsAnsweredAndNeverRuns) {
  Make(Options(4, 0, 64, 4, DropPolicy::kBlock));
  Ready(1);
  ASSERT_TRUE(scheduler->Poll());  // busy
  Ready(2, milliseconds(5));
  Ready(3);
  clock.Advance(milliseconds(6));
  EXPECT_FALSE(scheduler->Poll());
  ASSERT_EQ(sink.ended.size(), 1u);
  EXPECT_EQ(sink.ended[0].first, 1);
  EXPECT_EQ(sink.ended[0].second.code(), absl::StatusCode::kDeadlineExceeded);
  scheduler->BatchDone();
  auto batch = scheduler->Poll();
  ASSERT_TRUE(batch);
  EXPECT_EQ(Numbers(*batch), (std::vector<int>{2}));
  EXPECT_EQ(scheduler->stats().expired, 1);
}

TEST_F(SchedulerTest, CancellingAStreamPurgesItsQueuedFramesWhileTheBatchCompletes) {
  Make(Options(2, 0, 64, 8, DropPolicy::kBlock));
  FramePtr a1 = Ready(1);
  FramePtr b1 = Ready(2);
  auto running = scheduler->Poll();
  ASSERT_TRUE(running);
  ASSERT_EQ(running->frames.size(), 2u);
  Ready(1);  // a2
  Ready(1);  // a3
  Ready(2);  // b2
  scheduler->CancelStream(1);
  EXPECT_EQ(sink.CountEnded(absl::StatusCode::kCancelled), 2);
  EXPECT_EQ(scheduler->stats().queued, 1);
  // The running batch (with a1) completes normally.
  scheduler->BatchDone();
  auto next_batch = scheduler->Poll();
  ASSERT_TRUE(next_batch);
  EXPECT_EQ(Numbers(*next_batch), (std::vector<int>{4}));  // b2 only
}

TEST_F(SchedulerTest, WithdrawAndReleaseFreeRoom) {
  Make(Options(4, 0, 1, 4, DropPolicy::kBlock));
  FramePtr a = Frame(1);
  ASSERT_EQ(scheduler->Admit(a), Admission::kQueued);
  FramePtr b = Frame(2);
  ASSERT_EQ(scheduler->Admit(b), Admission::kHeld);
  scheduler->Withdraw(a);  // preprocessing failed
  EXPECT_EQ(sink.queued, (std::vector<int>{1}));
  scheduler->Release(a);
  EXPECT_EQ(scheduler->stats().unreleased, 1);
}

TEST_F(SchedulerTest, StopAdmittingRefusesNewFramesWithUnavailable) {
  Make(Options(4, 0, 64, 4, DropPolicy::kBlock));
  scheduler->StopAdmitting();
  EXPECT_EQ(scheduler->Admit(Frame(1)), Admission::kRejected);
  ASSERT_EQ(sink.ended.size(), 1u);
  EXPECT_EQ(sink.ended[0].second.code(), absl::StatusCode::kUnavailable);
}

TEST_F(SchedulerTest, DrainingSendsAPartialBatchWithoutWaitingTheQueueDelay) {
  Make(Options(4, 10000, 64, 4, DropPolicy::kBlock));
  Ready(1);
  Ready(2);
  EXPECT_FALSE(scheduler->Poll());
  scheduler->StopAdmitting();
  auto batch = scheduler->Poll();
  ASSERT_TRUE(batch) << "a draining server waited for a fuller batch";
  EXPECT_EQ(Numbers(*batch), (std::vector<int>{0, 1}));
}

// Held frames are queued by the sink callback; like the service, it marks them ready there.
struct ReadyingSink : FrameSink {
  void OnFrameEnded(const FramePtr&, const absl::Status&) override { ended++; }
  void OnFrameQueued(const FramePtr& f) override { scheduler->MarkReady(f); }
  Scheduler* scheduler = nullptr;
  std::atomic<int> ended{0};
};

struct ReleasingExecutor : BatchExecutor {
  void Execute(Batch b) override {
    std::this_thread::sleep_for(milliseconds(1));
    for (auto& f : b.frames) {
      ran.fetch_add(1);
      scheduler->Release(f);
    }
  }
  Scheduler* scheduler = nullptr;
  std::atomic<int> ran{0};
};

TEST(SchedulerThreads, EveryFrameRunsOnceUnderConcurrentStreams) {
  SteadyClock clock;
  ReadyingSink sink;
  ReleasingExecutor executor;
  Scheduler scheduler(Options(4, 2, 16, 3, DropPolicy::kBlock), &clock, &sink);
  sink.scheduler = &scheduler;
  executor.scheduler = &scheduler;
  scheduler.Start(&executor);
  std::vector<std::thread> streams;
  for (int s = 0; s < 4; ++s) {
    streams.emplace_back([&, s] {
      for (int i = 0; i < 50; ++i) {
        auto f = std::make_shared<TestFrame>(s, i, clock.Now(), std::nullopt);
        if (scheduler.Admit(f) == Admission::kQueued) scheduler.MarkReady(f);
      }
    });
  }
  for (auto& t : streams) t.join();
  EXPECT_TRUE(scheduler.WaitIdle(std::chrono::seconds(20)));
  EXPECT_EQ(executor.ran.load(), 200);
  EXPECT_EQ(sink.ended.load(), 0);
  SchedulerStats st = scheduler.stats();
  EXPECT_EQ(st.batched_frames, 200);
  EXPECT_EQ(st.unreleased, 0);
  EXPECT_GT(st.batches_by_size[2] + st.batches_by_size[3] + st.batches_by_size[4], 0);
  scheduler.Stop();
}

}  // namespace
}  // namespace sm4depth::server
