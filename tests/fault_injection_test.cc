// Cancellation races hit on purpose: the service built with its fault-injection points live
// (server/fault_injection.h) holds a frame at decoding, admission, the network's run or the
// stream's write until the test has cancelled the frame's stream. After each race: frame and
// stream states created == released, every image buffer (cv::Mat) allocated since is freed, the
// batch the frame was in still completes for the other stream, and a new stream works.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <limits>
#include <chrono>
#include <condition_variable>
#include <mutex>
#include <thread>

#include <opencv2/core.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_join.h"
#include "fault_injection.h"
#include "frame_processing.h"
#include "service_test_support.h"
#include "spdlog/sinks/ringbuffer_sink.h"
#include "spdlog/spdlog.h"

namespace sm4depth::testing {
namespace {

using namespace std::chrono_literals;
using server::fault::Point;

// Counts the image buffers OpenCV allocates and frees (every cv::Mat the service makes: decoded
// and aligned frames, depth maps, encodings), delegating to OpenCV's own allocator.
class CountingAllocator : public cv::MatAllocator {
 public:
  CountingAllocator() : base_(cv::Mat::getStdAllocator()) {}
  cv::UMatData* allocate(int dims, const int* sizes, int type, void* data, size_t* step,
                         cv::AccessFlag flags, cv::UMatUsageFlags usage) const override {
    cv::UMatData* u = base_->allocate(dims, sizes, type, data, step, flags, usage);
    if (u != nullptr) {
      u->currAllocator = this;  // the last reference's release comes back here (unmap)
      live_.fetch_add(1);
    }
    return u;
  }
  bool allocate(cv::UMatData* u, cv::AccessFlag flags, cv::UMatUsageFlags usage) const override {
    return base_->allocate(u, flags, usage);
  }
  void deallocate(cv::UMatData* u) const override {
    live_.fetch_sub(1);
    base_->deallocate(u);
  }
  // OpenCV frees a buffer through unmap when its last reference goes.
  void unmap(cv::UMatData* u) const override {
    if (u->urefcount == 0 && u->refcount == 0) deallocate(u);
  }
  int64_t live() const { return live_.load(); }

 private:
  const cv::MatAllocator* base_;
  mutable std::atomic<int64_t> live_{0};
};

CountingAllocator& Buffers() {
  static CountingAllocator* a = [] {
    auto* made = new CountingAllocator();
    cv::Mat::setDefaultAllocator(made);
    return made;
  }();
  return *a;
}

// Holds the first frame that reaches `point` until Open(); remembers its stream.
class Gate {
 public:
  explicit Gate(Point point) : point_(point) {
    server::fault::SetHook([this](Point p, uint64_t stream) { Reached(p, stream); });
  }
  ~Gate() {
    Open();
    server::fault::SetHook(nullptr);
  }
  bool WaitReached(std::chrono::milliseconds timeout) {
    std::unique_lock<std::mutex> lock(mu_);
    return cv_.wait_for(lock, timeout, [&] { return reached_; });
  }
  void Open() {
    std::lock_guard<std::mutex> lock(mu_);
    open_ = true;
    cv_.notify_all();
  }

 private:
  void Reached(Point p, uint64_t stream) {
    std::unique_lock<std::mutex> lock(mu_);
    if (p != point_ || reached_) return;
    reached_ = true;
    stream_ = stream;
    cv_.notify_all();
    cv_.wait(lock, [&] { return open_; });
  }
  const Point point_;
  std::mutex mu_;
  std::condition_variable cv_;
  bool reached_ = false;
  bool open_ = false;
  uint64_t stream_ = 0;
};

// One stream on its own thread: sends `frames` frames, reads every answer, finishes.
class StreamCall {
 public:
  StreamCall(const std::shared_ptr<grpc::Channel>& channel, int frames, int seed)
      : stub_(v1::DepthService::NewStub(channel)) {
    thread_ = std::thread([this, frames, seed] {
      auto stream = stub_->StreamDepth(&ctx_);
      for (int i = 0; i < frames; ++i) {
        if (!stream->Write(GoodRequest(i + 1, SyntheticImage(96, 64, seed + i)))) break;
      }
      stream->WritesDone();
      v1::DepthResponse resp;
      while (stream->Read(&resp)) {
        if (resp.status().code() == 0) {
          ++answered_;
          batch_size_ = static_cast<int>(resp.timings().batch_size());
        }
      }
      status_ = stream->Finish();
    });
  }
  ~StreamCall() { Join(); }
  void Cancel() { ctx_.TryCancel(); }
  grpc::Status Join() {
    if (thread_.joinable()) thread_.join();
    return status_;
  }
  int answered() const { return answered_; }
  int batch_size() const { return batch_size_; }

 private:
  std::unique_ptr<v1::DepthService::Stub> stub_;
  grpc::ClientContext ctx_;
  std::thread thread_;
  grpc::Status status_;
  int answered_ = 0;
  int batch_size_ = 0;
};

class CancellationRace : public ::testing::Test {
 protected:
  void SetUp() override {
    Buffers();  // counting from before the server starts
    server::ServerOptions o = TestServerOptions();
    o.max_batch_size = 2;
    o.max_queue_delay_us = 300000;  // two streams' frames share a batch
    server_ = StartTestServer(o);
    ASSERT_NE(server_, nullptr);
    channel_ = Channel(server_->port());
    // Warm: the first frames allocate what stays (thread-local buffers of the pool, OpenCV's).
    StreamCall warm(channel_, 2, 100);
    ASSERT_TRUE(warm.Join().ok());
    ASSERT_TRUE(WaitFor([&] { return NothingLeaked(*server_); }, 10s));
    buffers_before_ = LiveImageBuffers();
  }

  // Live cv::Mat buffers, less the decode buffers the preparation threads keep for their next
  // frames (PrepareFrame: one per thread that has decoded, whichever thread a frame lands on).
  static int64_t LiveImageBuffers() { return Buffers().live() - server::HeldDecodeBuffers(); }

  // The victim was cancelled: CANCELLED for it, nothing left behind, and a new stream works.
  void ExpectCleanAfter(StreamCall& victim) {
    EXPECT_EQ(victim.Join().error_code(), grpc::StatusCode::CANCELLED);
    EXPECT_TRUE(WaitFor([&] { return NothingLeaked(*server_); }, 10s))
        << "frames " << server_->metrics().frame_states_created.value() << " created, "
        << server_->metrics().frame_states_released.value() << " released; streams "
        << server_->metrics().stream_states_created.value() << " created, "
        << server_->metrics().stream_states_released.value() << " released";
    EXPECT_TRUE(WaitFor([&] { return LiveImageBuffers() == buffers_before_; }, 10s))
        << LiveImageBuffers() - buffers_before_ << " image buffers not freed ("
        << server::HeldDecodeBuffers() << " held for decoding, not counted)";
    StreamCall after(channel_, 2, 300);
    EXPECT_TRUE(after.Join().ok());
    EXPECT_EQ(after.answered(), 2);
  }

  std::unique_ptr<server::DepthServer> server_;
  std::shared_ptr<grpc::Channel> channel_;
  int64_t buffers_before_ = 0;
};

TEST(BufferCount, SeesEveryImageBufferComeAndGo) {
  const int64_t before = Buffers().live();
  {
    cv::Mat a(10, 10, CV_8UC3);
    cv::Mat b = a;  // a reference, no buffer
    cv::Mat c = a.clone();
    EXPECT_EQ(Buffers().live(), before + 2);
  }
  EXPECT_EQ(Buffers().live(), before);
}

TEST_F(CancellationRace, CancelWhileDecoding) {
  Gate gate(Point::kDecode);
  StreamCall victim(channel_, 1, 1);
  ASSERT_TRUE(gate.WaitReached(10s));
  victim.Cancel();
  std::this_thread::sleep_for(200ms);  // the cancellation reaches the server first
  gate.Open();
  ExpectCleanAfter(victim);
}

TEST_F(CancellationRace, CancelDuringAdmission) {
  Gate gate(Point::kAdmission);
  StreamCall victim(channel_, 2, 1);
  ASSERT_TRUE(gate.WaitReached(10s));
  victim.Cancel();
  std::this_thread::sleep_for(200ms);
  gate.Open();
  ExpectCleanAfter(victim);
}

TEST_F(CancellationRace, CancelWhileQueuedBehindARunningBatch) {
  Gate gate(Point::kRun);  // holds the other stream's batch on the device
  StreamCall other(channel_, 1, 7);
  ASSERT_TRUE(gate.WaitReached(10s));
  StreamCall victim(channel_, 3, 1);  // decoded, ready, queued: the device is busy
  ASSERT_TRUE(WaitFor([&] { return server_->core().scheduler_stats().ready >= 1; }, 10s));
  victim.Cancel();
  std::this_thread::sleep_for(200ms);
  gate.Open();
  EXPECT_TRUE(other.Join().ok());
  EXPECT_EQ(other.answered(), 1);
  ExpectCleanAfter(victim);
}

TEST_F(CancellationRace, CancelWhileItsBatchRunsWithAnotherStreamsFrame) {
  Gate gate(Point::kRun);
  StreamCall victim(channel_, 1, 1);
  StreamCall other(channel_, 1, 7);
  ASSERT_TRUE(gate.WaitReached(10s));
  victim.Cancel();
  std::this_thread::sleep_for(200ms);
  gate.Open();
  EXPECT_TRUE(other.Join().ok());
  EXPECT_EQ(other.answered(), 1) << "the batch still completes for the other stream";
  EXPECT_EQ(other.batch_size(), 2) << "both frames were in the batch";
  ExpectCleanAfter(victim);
}

TEST_F(CancellationRace, CancelWhileItsAnswerIsBeingWritten) {
  Gate gate(Point::kWrite);
  StreamCall victim(channel_, 3, 1);
  ASSERT_TRUE(gate.WaitReached(20s));
  victim.Cancel();
  std::this_thread::sleep_for(200ms);
  gate.Open();
  ExpectCleanAfter(victim);
}

TEST(ShutdownDrain, TheLargestGraceWaitsForTheBatchThatRuns) {
  // --shutdown-grace-ms takes any int64: in nanoseconds the largest overflowed to a negative
  // wait, so the drain gave up at once and gRPC's own 2 s cut the stream.
  server::ServerOptions o = TestServerOptions();
  o.shutdown_grace_ms = std::numeric_limits<int64_t>::max();
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  Gate gate(Point::kRun);
  StreamCall call(Channel(server->port()), 1, 1);
  ASSERT_TRUE(gate.WaitReached(20s));
  std::thread stopper([&] { server->Shutdown(); });
  std::this_thread::sleep_for(3s);  // past gRPC's 2 s: only the drain keeps the stream open
  gate.Open();
  stopper.join();
  EXPECT_TRUE(call.Join().ok());
  EXPECT_EQ(call.answered(), 1) << "the frame running at SIGTERM was not answered";
}

// A SIGTERM just as the loaded model is about to serve: the server serves before its shutdown or
// never. LoadModel checked for the shutdown, then installed the model without a lock, so one
// between the two left the serving gauge at 1 (and the health SERVING) after Shutdown had set
// NOT_SERVING.
TEST(ShutdownDrain, AShutdownAsTheModelIsInstalledLeavesItNotServing) {
  // The server's log lines, in order: SERVING must never follow "shutting down".
  auto lines = std::make_shared<spdlog::sinks::ringbuffer_sink_mt>(64);
  spdlog::default_logger()->sinks().push_back(lines);
  struct Unhook {
    ~Unhook() { spdlog::default_logger()->sinks().pop_back(); }
  } unhook;
  Gate gate(Point::kInstall);
  auto server = server::DepthServer::Start(TestServerOptions());
  ASSERT_TRUE(server.ok()) << server.status();
  ASSERT_TRUE(gate.WaitReached(120s));
  std::thread stopper([&] { (*server)->Shutdown(); });
  std::this_thread::sleep_for(300ms);  // Shutdown has said NOT_SERVING; it waits for the loader
  gate.Open();
  stopper.join();
  EXPECT_EQ((*server)->metrics().serving.value(), 0);
  EXPECT_TRUE(absl::IsCancelled((*server)->load_status())) << (*server)->load_status();
  EXPECT_EQ((*server)->load_status().message(), "the server shut down before the model served");
  const std::vector<std::string> log = lines->last_formatted();
  const auto shutting_down = std::find_if(log.begin(), log.end(), [](const std::string& l) {
    return absl::StrContains(l, "shutting down: NOT_SERVING");
  });
  ASSERT_NE(shutting_down, log.end()) << absl::StrJoin(log, "");
  EXPECT_TRUE(std::none_of(shutting_down, log.end(), [](const std::string& l) {
    return absl::StrContains(l, "SERVING tiny");
  })) << absl::StrJoin(log, "");
  EXPECT_NE(absl::StrJoin(log, "").find("model loading stopped: the server shut down before the "
                                        "model served"),
            std::string::npos)
      << absl::StrJoin(log, "");
}

}  // namespace
}  // namespace sm4depth::testing
