// The client library against real servers (child processes, seeded tiny weights): 200 frames
// with a window of 8, answered once and in order, while the server carrying the stream is killed
// (SIGKILL) or drains (SIGTERM); and the same frames in process and through a server give the
// same results.
#include <gtest/gtest.h>
#include <signal.h>

#include <atomic>
#include <mutex>
#include <limits>
#include <thread>

#include <opencv2/imgproc.hpp>

#include "server_process.h"
#include "service_test_support.h"
#include "sm4depth/client.h"
#include "sm4depth/embedded.h"
#include "test_support.h"

namespace sm4depth {
namespace {

using testing::ServerProcess;

constexpr char kWeights[] = "tiny:11";

DepthFrame Frame(int64_t i, int width = 160, int height = 120) {
  DepthFrame f;
  f.image = testing::SyntheticImage(width, height, static_cast<int>(i % 13));
  f.intrinsics = Intrinsics(150, 150);
  f.index = i;
  f.timestamp_us = i * 33333;
  return f;
}

std::unique_ptr<DepthClient> Client(const std::string& targets) {
  ClientOptions o;
  o.targets = targets;
  o.connect_timeout = std::chrono::seconds(20);
  auto c = DepthClient::Create(o);
  EXPECT_TRUE(c.ok()) << c.status();
  return c.ok() ? std::move(*c) : nullptr;
}

double Metric(const ServerProcess& s, const std::string& name) {
  auto m = testing::ScrapeMetrics(s.metrics_port());
  return m.count(name) ? m[name] : 0;
}

struct Collected {
  std::mutex mu;
  std::vector<DepthResult> results;
  size_t size() {
    std::lock_guard<std::mutex> lock(mu);
    return results.size();
  }
};

// 200 frames, window 8, on servers a and b; `disrupt` runs once 60 frames are answered, with
// the server that carries the stream.
void RunWithDisruption(ServerProcess& a, ServerProcess& b,
                       const std::function<void(ServerProcess&)>& disrupt,
                       ServerProcess** disrupted) {
  auto client = Client(a.address() + "," + b.address());
  Collected c;
  SessionOptions so;
  so.window = 8;
  so.on_result = [&](DepthResult r) {
    std::lock_guard<std::mutex> lock(c.mu);
    c.results.push_back(std::move(r));
  };
  auto session = client->OpenSession(so);
  ASSERT_TRUE(session.ok());
  constexpr int kFrames = 200;
  for (int i = 0; i < kFrames; ++i) {
    ASSERT_TRUE((*session)->Send(Frame(i)).ok()) << i;
    if (i == 70) {
      ASSERT_TRUE(testing::WaitForCondition([&] { return c.size() >= 60; }));
      ServerProcess* active = Metric(a, "sm4depth_streams_active") >= 1 ? &a : &b;
      ASSERT_GE(Metric(*active, "sm4depth_streams_active"), 1);
      *disrupted = active;
      disrupt(*active);
    }
  }
  absl::Status st = (*session)->Close();
  ASSERT_TRUE(st.ok()) << st;
  ASSERT_EQ(c.results.size(), static_cast<size_t>(kFrames));
  int resent = 0;
  for (int i = 0; i < kFrames; ++i) {
    const DepthResult& r = c.results[i];
    EXPECT_EQ(r.sequence, static_cast<uint64_t>(i)) << "order";
    EXPECT_EQ(r.index, i);
    ASSERT_TRUE(r.ok()) << i << ": " << r.status;
    EXPECT_EQ(r.depth.size(), cv::Size(160, 120));
    resent += r.attempts > 1;
  }
  EXPECT_GE((*session)->stats().reconnects, 1);
  EXPECT_EQ((*session)->stats().resent, resent);
}

TEST(Failover, SigkillOfTheServingServerMidStreamLosesNoFrame) {
  ServerProcess a({"--random-weights", kWeights, "--threads", "1"}, "a");
  ServerProcess b({"--random-weights", kWeights, "--threads", "1"}, "b");
  ASSERT_TRUE(a.ok() && b.ok()) << a.log() << b.log();
  ServerProcess* killed = nullptr;
  RunWithDisruption(a, b, [](ServerProcess& s) { EXPECT_EQ(s.Stop(SIGKILL), 128 + SIGKILL); },
                    &killed);
  ASSERT_NE(killed, nullptr);
  ServerProcess& survivor = killed == &a ? b : a;
  EXPECT_GT(Metric(survivor, "sm4depth_frames_total{status=\"ok\"}"), 0);
}

TEST(Failover, SigtermOfTheServingServerMidStreamLosesNoFrame) {
  ServerProcess a({"--random-weights", kWeights, "--threads", "1"}, "a");
  ServerProcess b({"--random-weights", kWeights, "--threads", "1"}, "b");
  ASSERT_TRUE(a.ok() && b.ok()) << a.log() << b.log();
  std::thread stopper;
  std::atomic<int> exit_code{-1};
  ServerProcess* drained = nullptr;
  RunWithDisruption(
      a, b,
      [&](ServerProcess& s) {
        stopper = std::thread([&s, &exit_code] { exit_code = s.Stop(SIGTERM); });
      },
      &drained);
  if (stopper.joinable()) stopper.join();
  EXPECT_EQ(exit_code.load(), 0) << "a drained server exits 0";
  ASSERT_NE(drained, nullptr);
  EXPECT_NE(drained->log().find("received SIGTERM"), std::string::npos);
}

// Frames answered from the worker pool in any order (batches of up to 4) still come back in
// send order, once each.
TEST(InProcess, TwoHundredFramesWindowEightInOrderOnce) {
  EmbeddedOptions eo;
  eo.random_weights = kWeights;
  eo.max_batch_size = 4;
  auto backend = CreateEmbeddedBackend(eo);
  ASSERT_TRUE(backend.ok()) << backend.status();
  SessionOptions so;
  so.window = 8;
  auto session = (*backend)->OpenSession(so);
  ASSERT_TRUE(session.ok());
  std::thread sender([&] {
    for (int i = 0; i < 200; ++i) ASSERT_TRUE((*session)->Send(Frame(i, 64, 48)).ok());
    ASSERT_TRUE((*session)->Close().ok());
  });
  int n = 0;
  while (auto r = (*session)->Next()) {
    EXPECT_EQ(r->sequence, static_cast<uint64_t>(n));
    EXPECT_EQ(r->index, n);
    EXPECT_TRUE(r->ok()) << r->status;
    EXPECT_EQ(r->attempts, 1);
    ++n;
  }
  sender.join();
  EXPECT_EQ(n, 200);
}

TEST(InProcess, TheLargestFrameTimeoutIsNoLimit) {
  // In microseconds on the clock's nanoseconds the largest timeout overflowed into the past:
  // every frame was answered DEADLINE_EXCEEDED (the server had the same trap, fixed before).
  EmbeddedOptions eo;
  eo.random_weights = kWeights;
  auto backend = CreateEmbeddedBackend(eo);
  ASSERT_TRUE(backend.ok()) << backend.status();
  SessionOptions so;
  so.request.frame_timeout_us = std::numeric_limits<int64_t>::max();
  auto session = (*backend)->OpenSession(so);
  ASSERT_TRUE(session.ok());
  ASSERT_TRUE((*session)->Send(Frame(0, 64, 48)).ok());
  ASSERT_TRUE((*session)->Close().ok());
  auto r = (*session)->Next();
  ASSERT_TRUE(r.has_value());
  EXPECT_TRUE(r->ok()) << r->status;
}

TEST(Backends, InProcessAndThroughAServerGiveTheSameResults) {
  ServerProcess server({"--random-weights", kWeights, "--max-batch-size", "1"}, "same");
  ASSERT_TRUE(server.ok()) << server.log();
  auto remote = Client(server.address());
  EmbeddedOptions eo;
  eo.random_weights = kWeights;
  auto local = CreateEmbeddedBackend(eo);
  ASSERT_TRUE(local.ok());
  for (OutputFrame frame : {OutputFrame::kOriginal, OutputFrame::kAligned}) {
    SessionOptions so;
    so.window = 4;  // pull mode: results are only read after Close, so all four must fit
    so.request.output_frame = frame;
    so.request.include_bin_centers = true;
    std::vector<std::vector<DepthResult>> got(2);
    DepthBackend* backends[2] = {remote.get(), local->get()};
    for (int k = 0; k < 2; ++k) {
      auto session = backends[k]->OpenSession(so);
      ASSERT_TRUE(session.ok());
      for (int i = 0; i < 4; ++i) ASSERT_TRUE((*session)->Send(Frame(i, 320, 240)).ok());
      ASSERT_TRUE((*session)->Close().ok());
      while (auto r = (*session)->Next()) got[k].push_back(std::move(*r));
    }
    ASSERT_EQ(got[0].size(), 4u);
    ASSERT_EQ(got[1].size(), 4u);
    for (int i = 0; i < 4; ++i) {
      const DepthResult &r = got[0][i], &l = got[1][i];
      ASSERT_TRUE(r.ok() && l.ok()) << r.status << l.status;
      ASSERT_EQ(r.depth.size(), l.depth.size());
      EXPECT_EQ(r.depth.size(), frame == OutputFrame::kOriginal ? cv::Size(320, 240)
                                                                : cv::Size(564, 424));
      std::vector<float> ref(l.depth.begin<float>(), l.depth.end<float>());
      auto e = testing::CompareRelative(r.depth, ref);
      EXPECT_LE(e.mean, 1e-5) << "frame " << i;
      EXPECT_EQ(cv::countNonZero(r.valid_mask != l.valid_mask), 0);
      EXPECT_EQ(r.alignment.source, l.alignment.source);
      EXPECT_DOUBLE_EQ(r.intrinsics.fx, l.intrinsics.fx);
      EXPECT_DOUBLE_EQ(r.intrinsics.cx, l.intrinsics.cx);
      ASSERT_EQ(r.range_domain_probabilities.size(), 4u);
      for (int k = 0; k < 4; ++k) {
        EXPECT_NEAR(r.range_domain_probabilities[k], l.range_domain_probabilities[k], 1e-5);
      }
      EXPECT_EQ(r.bin_centers_m.size(), l.bin_centers_m.size());
      EXPECT_FALSE(r.bin_centers_m.empty());
    }
  }
  auto r = remote->Estimate(Frame(5, 200, 150));
  auto l = (*local)->Estimate(Frame(5, 200, 150));
  ASSERT_TRUE(r.ok() && l.ok()) << r.status() << l.status();
  std::vector<float> ref(l->depth.begin<float>(), l->depth.end<float>());
  EXPECT_LE(testing::CompareRelative(r->depth, ref).mean, 1e-5);
}

}  // namespace
}  // namespace sm4depth
