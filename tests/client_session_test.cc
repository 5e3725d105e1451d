// The client library against a fake server (no model): ordering, the in-flight window, re-send
// after a broken or draining stream, giving up, cancellation, round_robin over several targets
// with health checking, waiting for SERVING, and the wire conversions.
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstring>
#include <thread>

#include <opencv2/core.hpp>

#include <grpcpp/security/credentials.h>

#include "fake_depth_server.h"
#include "sm4depth/client.h"
#include "test_support.h"
#include "wire_conversion.h"

namespace sm4depth {
namespace {

using testing::FakeBehaviour;
using testing::FakeDepthServer;

DepthFrame SmallFrame(int64_t index) {
  DepthFrame f;
  f.image = cv::Mat(24, 32, CV_8UC3, cv::Scalar(index % 255, 10, 20));
  f.intrinsics = Intrinsics(30, 30);
  f.index = index;
  f.timestamp_us = index * 1000;
  return f;
}

std::unique_ptr<DepthClient> Client(const std::string& targets, int connect_timeout_ms = 5000) {
  ClientOptions o;
  o.targets = targets;
  o.connect_timeout = std::chrono::milliseconds(connect_timeout_ms);
  o.retry.initial_backoff = std::chrono::milliseconds(20);
  auto c = DepthClient::Create(o);
  EXPECT_TRUE(c.ok()) << c.status();
  return c.ok() ? std::move(*c) : nullptr;
}

// Sends n frames on a pull-mode session from a thread, reads every result; checks order.
std::vector<DepthResult> RunPull(DepthBackend& backend, int n, int window,
                                 absl::Status* close_status = nullptr) {
  SessionOptions so;
  so.window = window;
  auto session = backend.OpenSession(so);
  EXPECT_TRUE(session.ok()) << session.status();
  std::thread sender([&] {
    for (int i = 0; i < n; ++i) {
      if (!(*session)->Send(SmallFrame(i)).ok()) break;
    }
    absl::Status st = (*session)->Close();
    if (close_status) *close_status = st;
  });
  std::vector<DepthResult> out;
  while (auto r = (*session)->Next()) out.push_back(std::move(*r));
  sender.join();
  return out;
}

void ExpectEveryFrameOnceInOrder(const std::vector<DepthResult>& results, int n) {
  ASSERT_EQ(results.size(), static_cast<size_t>(n));
  for (int i = 0; i < n; ++i) {
    EXPECT_EQ(results[i].sequence, static_cast<uint64_t>(i));
    EXPECT_EQ(results[i].index, i);
    EXPECT_EQ(results[i].timestamp_us, i * 1000);
  }
}

TEST(RemoteSession, AnswersEveryFrameOnceInOrderWithTheServersDepth) {
  FakeDepthServer server;
  auto client = Client(server.address());
  auto results = RunPull(*client, 200, 8);
  ExpectEveryFrameOnceInOrder(results, 200);
  for (const DepthResult& r : results) {
    ASSERT_TRUE(r.ok()) << r.status;
    ASSERT_EQ(r.depth.type(), CV_32F);
    ASSERT_EQ(r.depth.size(), cv::Size(32, 24));
    EXPECT_EQ(r.depth.at<float>(5, 5), static_cast<float>(r.sequence + 1));
    EXPECT_EQ(cv::countNonZero(r.valid_mask), 32 * 24);
    EXPECT_EQ(r.range_domain_probabilities.size(), 4u);
    EXPECT_EQ(r.attempts, 1);
    EXPECT_FALSE(r.image.empty());
  }
  ASSERT_EQ(server.streams(), 1);
  EXPECT_EQ(server.received()[0].size(), 200u);
}

TEST(RemoteSession, WindowBoundsFramesInFlightAndNoWaitSaysWouldBlock) {
  FakeBehaviour b;
  b.hold = true;
  FakeDepthServer server(b);
  auto client = Client(server.address());
  SessionOptions so;
  so.window = 3;
  auto session = client->OpenSession(so);
  ASSERT_TRUE(session.ok());
  for (int i = 0; i < 3; ++i) ASSERT_TRUE((*session)->Send(SmallFrame(i), SendMode::kNoWait).ok());
  auto blocked = (*session)->Send(SmallFrame(3), SendMode::kNoWait);
  ASSERT_FALSE(blocked.ok());
  EXPECT_TRUE(IsWouldBlock(blocked.status())) << blocked.status();
  EXPECT_EQ((*session)->stats().in_flight, 3);
  // A blocking Send waits until a result has been taken.
  std::atomic<bool> sent{false};
  std::thread t([&] {
    EXPECT_TRUE((*session)->Send(SmallFrame(3)).ok());
    sent = true;
  });
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  EXPECT_FALSE(sent.load()) << "Send did not block on a full window";
  server.Release(1);
  auto first = (*session)->Next();
  ASSERT_TRUE(first.has_value());
  EXPECT_EQ(first->sequence, 0u);
  t.join();
  EXPECT_TRUE(sent.load());
  EXPECT_LE(server.received()[0].size(), 4u) << "more frames on the wire than the window allows";
  server.Release(100);
  ASSERT_TRUE((*session)->Close().ok());
  int n = 1;
  while (auto r = (*session)->Next()) EXPECT_EQ(r->sequence, static_cast<uint64_t>(n++));
  EXPECT_EQ(n, 4);
}

TEST(RemoteSession, ResendsEveryUnansweredFrameWhenTheStreamBreaks) {
  FakeBehaviour b;
  b.break_first_stream_after = 5;
  FakeDepthServer server(b);
  auto client = Client(server.address());
  SessionOptions so;
  so.window = 6;
  auto session = client->OpenSession(so);
  ASSERT_TRUE(session.ok());
  std::vector<DepthResult> results;
  std::thread reader([&] {
    while (auto r = (*session)->Next()) results.push_back(std::move(*r));
  });
  for (int i = 0; i < 40; ++i) ASSERT_TRUE((*session)->Send(SmallFrame(i)).ok());
  ASSERT_TRUE((*session)->Close().ok());
  reader.join();
  ExpectEveryFrameOnceInOrder(results, 40);
  const auto received = server.received();
  ASSERT_GE(received.size(), 2u);
  // The second stream starts again at the first frame without an answer (answers the first
  // stream wrote just before it broke may be lost with it); what the first stream was sent from
  // there on is sent again, once.
  const uint64_t resumed = received[1].front();
  EXPECT_GE(resumed, 1u);
  EXPECT_LE(resumed, 5u);
  int64_t twice = 0;
  for (const DepthResult& r : results) {
    ASSERT_TRUE(r.ok()) << r.sequence << ": " << r.status;
    EXPECT_EQ(r.depth.at<float>(0, 0), static_cast<float>(r.sequence + 1));
    if (r.sequence < resumed) {
      EXPECT_EQ(r.attempts, 1) << r.sequence;
    }
    if (r.sequence >= resumed && r.sequence <= received[0].back()) {
      EXPECT_EQ(r.attempts, 2) << r.sequence;
    }
    EXPECT_LE(r.attempts, 2);
    twice += r.attempts == 2;
  }
  EXPECT_GE((*session)->stats().reconnects, 1);
  EXPECT_EQ((*session)->stats().resent, twice);
  EXPECT_LE(twice, 6) << "no more than the window was in flight";
}

TEST(RemoteSession, FramesADrainingServerRefusesAreResentNotDelivered) {
  FakeBehaviour b;
  b.drain_first_stream_after = 7;
  FakeDepthServer server(b);
  auto client = Client(server.address());
  auto results = RunPull(*client, 30, 4);
  ExpectEveryFrameOnceInOrder(results, 30);
  for (const DepthResult& r : results) EXPECT_TRUE(r.ok()) << r.sequence << ": " << r.status;
  const auto received = server.received();
  ASSERT_GE(received.size(), 2u);
  EXPECT_EQ(received[1].front(), 7u);
}

TEST(RemoteSession, GivesUpWhenNoServerComesBackAndStillAnswersEveryFrame) {
  FakeBehaviour b;
  b.hold = true;
  auto server = std::make_unique<FakeDepthServer>(b);
  auto client = Client(server->address(), /*connect_timeout_ms=*/1000);
  SessionOptions so;
  so.window = 4;
  auto session = client->OpenSession(so);
  ASSERT_TRUE(session.ok());
  for (int i = 0; i < 4; ++i) ASSERT_TRUE((*session)->Send(SmallFrame(i)).ok());
  server->Release(2);
  auto first = (*session)->Next();
  ASSERT_TRUE(first && first->ok());
  server.reset();  // gone for good
  const auto t0 = std::chrono::steady_clock::now();
  absl::Status st = (*session)->Close();
  EXPECT_TRUE(absl::IsUnavailable(st)) << st;
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(30));
  std::vector<DepthResult> rest;
  while (auto r = (*session)->Next()) rest.push_back(std::move(*r));
  ASSERT_EQ(rest.size(), 3u);
  for (size_t i = 0; i < rest.size(); ++i) EXPECT_EQ(rest[i].sequence, i + 1);
  EXPECT_FALSE(rest.back().ok());
  EXPECT_TRUE(absl::IsUnavailable(rest.back().status));
  // The session refuses new frames with the reason.
  auto again = (*session)->Send(SmallFrame(9));
  EXPECT_TRUE(absl::IsUnavailable(again.status())) << again.status();
}

TEST(RemoteSession, CancelAnswersEveryOutstandingFrameCancelledOnTheCallback) {
  FakeBehaviour b;
  b.hold = true;
  FakeDepthServer server(b);
  auto client = Client(server.address());
  std::mutex mu;
  std::vector<DepthResult> results;
  SessionOptions so;
  so.window = 5;
  so.on_result = [&](DepthResult r) {
    std::lock_guard<std::mutex> lock(mu);
    results.push_back(std::move(r));
  };
  auto session = client->OpenSession(so);
  ASSERT_TRUE(session.ok());
  for (int i = 0; i < 5; ++i) ASSERT_TRUE((*session)->Send(SmallFrame(i)).ok());
  server.Release(2);
  ASSERT_TRUE(testing::WaitForCondition([&] {
    std::lock_guard<std::mutex> lock(mu);
    return results.size() >= 2;
  }));
  (*session)->Cancel();
  EXPECT_TRUE(absl::IsCancelled((*session)->Close()));
  session->reset();
  ASSERT_EQ(results.size(), 5u);
  for (int i = 0; i < 5; ++i) {
    EXPECT_EQ(results[i].sequence, static_cast<uint64_t>(i));
    EXPECT_EQ(results[i].ok(), i < 2) << i << ": " << results[i].status;
  }
  EXPECT_TRUE(absl::IsCancelled(results[4].status));
}

// With no limit of its own (the default), a session checks frames against the limit the
// server advertises, asked before the first frame is sent (no Describe needed): a frame over
// it fails alone at Send, naming the server's limit, instead of the server ending the stream.
TEST(RemoteSession, WithoutALimitOfItsOwnTheServersAdvertisedLimitHolds) {
  FakeBehaviour b;
  b.max_message_bytes = 2 << 20;
  FakeDepthServer server(b);
  ClientOptions o;
  o.targets = server.address();
  auto client = DepthClient::Create(o);
  ASSERT_TRUE(client.ok());
  auto session = (*client)->OpenSession(SessionOptions());
  ASSERT_TRUE(session.ok());
  DepthFrame big = SmallFrame(0);
  big.image = cv::Mat(1000, 1000, CV_8UC3, cv::Scalar(1, 2, 3));  // 3 MB raw
  auto sent = (*session)->Send(big);
  ASSERT_FALSE(sent.ok());
  EXPECT_TRUE(absl::IsResourceExhausted(sent.status())) << sent.status();
  EXPECT_NE(sent.status().message().find("is over the server's 2097152-byte message limit"),
            std::string::npos)
      << sent.status();
  DepthFrame fits = SmallFrame(1);
  fits.image = cv::Mat(700, 900, CV_8UC3, cv::Scalar(1, 2, 3));  // 1.9 MB: over 1 MiB, fits
  ASSERT_TRUE((*session)->Send(fits).ok());
  std::optional<DepthResult> answer = (*session)->Next();
  ASSERT_TRUE(answer.has_value());
  EXPECT_TRUE(answer->ok()) << answer->status;
  EXPECT_EQ(answer->index, 1);
  EXPECT_TRUE((*session)->Close().ok());
}

// A raw frame over the server's advertised pixel limit is refused at Send, naming that limit
// (it was told to go PNG-encoded, and PNG then met the pixel limit); Estimate checks a frame as
// Send does (a 144 MB frame was uploaded and then refused).
TEST(RemoteSession, TheServersPixelLimitIsNamedAndEstimateChecksAsSendDoes) {
  FakeBehaviour b;
  b.max_message_bytes = 2 << 20;
  b.max_frame_pixels = 1000000;
  FakeDepthServer server(b);
  auto client = Client(server.address());
  auto session = client->OpenSession(SessionOptions());
  ASSERT_TRUE(session.ok());
  DepthFrame big = SmallFrame(0);
  big.image = cv::Mat(1000, 1200, CV_8UC3, cv::Scalar(1, 2, 3));  // 1.2 MP, 3.6 MB raw
  auto sent = (*session)->Send(big);
  EXPECT_TRUE(absl::IsResourceExhausted(sent.status())) << sent.status();
  EXPECT_EQ(sent.status().message(),
            "frame of 1200x1000 = 1200000 pixels is over the server's 1000000-pixel limit "
            "(raise --max-frame-pixels on the server, or send it smaller)");
  EXPECT_TRUE((*session)->Close().ok());
  DepthFrame wide = SmallFrame(1);
  wide.image = cv::Mat(600, 1600, CV_8UC3, cv::Scalar(1, 2, 3));  // 0.96 MP, 2.9 MB raw
  auto one = client->Estimate(wide);
  EXPECT_TRUE(absl::IsResourceExhausted(one.status())) << one.status();
  EXPECT_NE(one.status().message().find("is over the server's 2097152-byte message limit (send "
                                        "it PNG-encoded"),
            std::string::npos)
      << one.status();
}

// An answer over this client's own message limit fails its frame alone; the frames after it
// are answered on a new stream. The whole session failed, and every frame with it.
TEST(RemoteSession, AnAnswerOverThisClientsLimitFailsItsFrameAlone) {
  FakeDepthServer server;
  ClientOptions o;
  o.targets = server.address();
  o.max_message_bytes = 1 << 20;
  auto client = DepthClient::Create(o);
  ASSERT_TRUE(client.ok());
  auto session = (*client)->OpenSession(SessionOptions());
  ASSERT_TRUE(session.ok());
  DepthFrame large_answer = SmallFrame(1);
  // 960 KB of pixels in, a 1.2 MB float depth map out (the fake answers FLOAT32).
  large_answer.image = cv::Mat(500, 640, CV_8UC3, cv::Scalar(1, 2, 3));
  ASSERT_TRUE((*session)->Send(SmallFrame(0)).ok());
  ASSERT_TRUE((*session)->Send(large_answer).ok());
  ASSERT_TRUE((*session)->Send(SmallFrame(2)).ok());
  std::vector<DepthResult> results;
  for (int i = 0; i < 3; ++i) {
    auto r = (*session)->Next();
    ASSERT_TRUE(r.has_value());
    results.push_back(std::move(*r));
  }
  EXPECT_TRUE(results[0].ok()) << results[0].status;
  EXPECT_TRUE(absl::IsResourceExhausted(results[1].status)) << results[1].status;
  EXPECT_NE(results[1].status.message().find("is over this client's message limit"),
            std::string::npos)
      << results[1].status;
  EXPECT_TRUE(results[2].ok()) << results[2].status;
  EXPECT_EQ(results[2].index, 2);
  EXPECT_TRUE((*session)->Close().ok());
}

// A frame over the server's limit that this client sent (its own limit larger) fails alone, and
// says whose limit it is; the frames before and after it are answered on a new stream. The
// session failed, every frame with it, blaming this client's limit.
TEST(RemoteSession, AFrameOverTheServersLimitFailsAloneAndTheOthersGoOn) {
  FakeBehaviour b;
  b.max_message_bytes = 2 << 20;
  FakeDepthServer server(b);
  ClientOptions o;
  o.targets = server.address();
  o.max_message_bytes = 64 << 20;
  auto client = DepthClient::Create(o);
  ASSERT_TRUE(client.ok());
  SessionOptions so;
  so.window = 3;
  auto session = (*client)->OpenSession(so);
  ASSERT_TRUE(session.ok());
  DepthFrame big = SmallFrame(1);
  big.image = cv::Mat(1000, 1000, CV_8UC3, cv::Scalar(1, 2, 3));  // 3 MB raw
  ASSERT_TRUE((*session)->Send(SmallFrame(0)).ok());
  ASSERT_TRUE((*session)->Send(big).ok());
  ASSERT_TRUE((*session)->Send(SmallFrame(2)).ok());
  std::vector<DepthResult> results;
  for (int i = 0; i < 3; ++i) {
    std::optional<DepthResult> r = (*session)->Next();
    ASSERT_TRUE(r.has_value()) << i;
    results.push_back(std::move(*r));
  }
  EXPECT_TRUE((*session)->Close().ok());
  EXPECT_TRUE(results[0].ok()) << results[0].status;
  EXPECT_TRUE(results[2].ok()) << results[2].status;
  EXPECT_EQ(results[2].index, 2);
  EXPECT_TRUE(absl::IsResourceExhausted(results[1].status)) << results[1].status;
  EXPECT_NE(results[1].status.message().find(
                "bytes is over the server's 2097152-byte message limit (send it PNG-encoded, or "
                "raise --max-message-bytes on the server; this client's --max-message-bytes "
                "(67108864) is over the server's"),
            std::string::npos)
      << results[1].status;
}

// Asking the server for its limit never holds up a frame that fits any server's (1 MiB), and
// with no server to ask, a larger frame waits at most the connect timeout, once: the next one
// is checked against the default at once rather than waiting again.
TEST(RemoteSession, AskingForTheServersLimitWaitsOnlyForLargeFramesAndOnlyOnce) {
  ClientOptions o;
  o.targets = "127.0.0.1:1";  // nothing listens
  o.connect_timeout = std::chrono::milliseconds(3000);
  auto client = DepthClient::Create(o);
  ASSERT_TRUE(client.ok());
  auto session = (*client)->OpenSession(SessionOptions());
  ASSERT_TRUE(session.ok());
  using Clock = std::chrono::steady_clock;
  auto seconds = [](Clock::time_point t) {
    return std::chrono::duration<double>(Clock::now() - t).count();
  };
  auto t = Clock::now();
  (void)(*session)->Send(SmallFrame(0));
  EXPECT_LT(seconds(t), 1.0) << "a small frame is not held up";
  DepthFrame big = SmallFrame(1);
  big.image = cv::Mat(1000, 1000, CV_8UC3, cv::Scalar(1, 2, 3));  // 3 MB raw
  t = Clock::now();
  (void)(*session)->Send(big);
  EXPECT_LT(seconds(t), 6.0) << "bounded by the connect timeout";
  auto again = (*client)->OpenSession(SessionOptions());
  ASSERT_TRUE(again.ok());
  big.index = 0;
  t = Clock::now();
  (void)(*again)->Send(big);
  EXPECT_LT(seconds(t), 1.0) << "not asked again within a connect timeout";
  (*session)->Cancel();
  (*again)->Cancel();
}

// With no server, a large frame's Send waits one connect timeout to learn the message limit,
// and the session ends there (its status came after a second connect timeout); an ended
// session's Send, and a no-wait Send into a full window, answer at once (each waited a connect
// timeout asking again).
TEST(RemoteSession, WithNoServerASendWaitsAtMostOnceAndNoWaitNeverWaits) {
  using Clock = std::chrono::steady_clock;
  auto seconds = [](Clock::time_point t) {
    return std::chrono::duration<double>(Clock::now() - t).count();
  };
  DepthFrame big = SmallFrame(1);
  big.image = cv::Mat(1000, 1000, CV_8UC3, cv::Scalar(1, 2, 3));  // 3 MB raw
  {
    auto client = Client("127.0.0.1:1", 1500);  // nothing listens
    SessionOptions so;
    so.window = 1;
    auto session = client->OpenSession(so);
    ASSERT_TRUE(session.ok());
    ASSERT_TRUE((*session)->Send(SmallFrame(0)).ok());
    auto t = Clock::now();
    auto blocked = (*session)->Send(big, SendMode::kNoWait);
    EXPECT_TRUE(IsWouldBlock(blocked.status())) << blocked.status();
    EXPECT_LT(seconds(t), 0.5);
    (*session)->Cancel();
  }
  auto client = Client("127.0.0.1:1", 1500);
  auto session = client->OpenSession(SessionOptions());
  ASSERT_TRUE(session.ok());
  auto t = Clock::now();
  auto sent = (*session)->Send(big);
  EXPECT_TRUE(absl::IsUnavailable(sent.status())) << sent.status();
  EXPECT_NE(sent.status().message().find("no sm4depth-server at 127.0.0.1:1"), std::string::npos)
      << sent.status();
  EXPECT_LT(seconds(t), 2.8) << "one connect timeout";
  t = Clock::now();
  auto again = (*session)->Send(big);
  EXPECT_TRUE(absl::IsUnavailable(again.status())) << again.status();
  EXPECT_LT(seconds(t), 0.5) << "an ended session answers at once";
  EXPECT_TRUE(absl::IsUnavailable((*session)->Close()));
  // Ended so, then cancelled and destroyed without Close, as the frei0r filter drops it: the
  // destructor returns (it waited for ever on the session's driver).
  auto other = Client("127.0.0.1:1", 1500);
  auto dropped = other->OpenSession(SessionOptions());
  ASSERT_TRUE(dropped.ok());
  EXPECT_TRUE(absl::IsUnavailable((*dropped)->Send(big).status()));
  (*dropped)->Cancel();
  auto destroyed = std::make_shared<std::atomic<bool>>(false);
  std::thread([session = std::move(*dropped), destroyed]() mutable {
    session.reset();
    destroyed->store(true);
  }).detach();
  t = Clock::now();
  while (!destroyed->load() && seconds(t) < 10) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  EXPECT_TRUE(destroyed->load()) << "the destructor hung";
}

TEST(RemoteSession, FrameOverTheMessageLimitIsRefusedAtSend) {
  FakeDepthServer server;
  ClientOptions o;
  o.targets = server.address();
  o.max_message_bytes = 1 << 20;
  auto client = DepthClient::Create(o);
  ASSERT_TRUE(client.ok());
  auto session = (*client)->OpenSession(SessionOptions());
  DepthFrame big = SmallFrame(0);
  big.image = cv::Mat(1000, 1000, CV_8UC3, cv::Scalar(1, 2, 3));  // 3 MB raw
  auto sent = (*session)->Send(big);
  ASSERT_FALSE(sent.ok());
  EXPECT_TRUE(absl::IsResourceExhausted(sent.status()));
  EXPECT_NE(sent.status().message().find("message limit"), std::string::npos);
  // As PNG it fits.
  SessionOptions png;
  png.request.transport = FrameTransport::kPng;
  auto s2 = (*client)->OpenSession(png);
  ASSERT_TRUE((*s2)->Send(big).ok());
  ASSERT_TRUE((*s2)->Close().ok());
}

TEST(RemoteSession, BadFramesAreRefusedAtSendWithTheReason) {
  FakeDepthServer server;
  auto client = Client(server.address());
  auto session = client->OpenSession(SessionOptions());
  DepthFrame none;
  none.intrinsics = Intrinsics(30, 30);
  EXPECT_NE((*session)->Send(none).status().message().find("no pixels"), std::string::npos);
  DepthFrame bad_k = SmallFrame(0);
  bad_k.intrinsics = Intrinsics(-1, 30);
  EXPECT_TRUE(absl::IsInvalidArgument((*session)->Send(bad_k).status()));
  DepthFrame grey = SmallFrame(1);
  grey.image = cv::Mat(24, 32, CV_8UC1, cv::Scalar(9));
  ASSERT_TRUE((*session)->Send(grey).ok());  // converted to BGR
  ASSERT_TRUE((*session)->Close().ok());
  auto r = (*session)->Next();
  ASSERT_TRUE(r && r->ok());
  EXPECT_EQ(r->sequence, 0u) << "refused frames take no sequence number";
  EXPECT_EQ(r->image.type(), CV_8UC3);
}

// A session outlives its client: the channels are shared (client.h says so).
TEST(DepthClient, ASessionGoesOnAfterItsClientIsDestroyed) {
  FakeDepthServer server;
  auto client = Client(server.address());
  auto session = client->OpenSession(SessionOptions());
  ASSERT_TRUE(session.ok());
  client.reset();
  for (int i = 0; i < 3; ++i) ASSERT_TRUE((*session)->Send(SmallFrame(i)).ok());
  for (int i = 0; i < 3; ++i) {
    auto r = (*session)->Next();
    ASSERT_TRUE(r.has_value());
    EXPECT_TRUE(r->ok()) << r->status;
    EXPECT_EQ(r->index, i);
  }
  EXPECT_TRUE((*session)->Close().ok());
}

TEST(DepthClient, EstimateAndDescribe) {
  FakeDepthServer server;
  auto client = Client(server.address());
  auto r = client->Estimate(SmallFrame(41));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->depth.at<float>(0, 0), 1.0f);  // the unary call's frame_id is 0
  EXPECT_EQ(r->index, 41);
  auto info = client->Describe();
  ASSERT_TRUE(info.ok());
  EXPECT_EQ(info->variant, "fake");
  EXPECT_EQ(info->range_domain_upper_bounds_m.size(), 4u);
}

TEST(DepthClient, UnreachableServerFailsWithinTheConnectTimeout) {
  auto client = Client("127.0.0.1:1", 800);
  const auto t0 = std::chrono::steady_clock::now();
  absl::Status st = client->WaitForServing(std::chrono::milliseconds(800));
  EXPECT_TRUE(absl::IsUnavailable(st)) << st;
  EXPECT_NE(st.message().find("127.0.0.1:1"), std::string::npos);
  // And why: a last check that does not wait for the connection reports its error.
  EXPECT_NE(st.message().find("Connection refused"), std::string::npos) << st;
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(5));
  // A session reports the same through its frames and Close.
  auto results = RunPull(*client, 3, 2);
  ASSERT_FALSE(results.empty());
  for (const auto& r : results) EXPECT_TRUE(absl::IsUnavailable(r.status)) << r.status;
}

TEST(DepthClient, WaitsForServingBeforeTheFirstFrame) {
  FakeDepthServer server;
  server.SetServing(false);
  auto client = Client(server.address(), 10000);
  std::thread later([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(700));
    server.SetServing(true);
  });
  const auto t0 = std::chrono::steady_clock::now();
  auto results = RunPull(*client, 3, 2);
  later.join();
  ExpectEveryFrameOnceInOrder(results, 3);
  EXPECT_GE(std::chrono::steady_clock::now() - t0, std::chrono::milliseconds(600));
  EXPECT_EQ(server.received().size(), 1u);
}

TEST(DepthClient, SeveralTargetsSpreadStreamsAndSkipServersNotServing) {
  FakeDepthServer a, b;
  auto client = Client(a.address() + "," + b.address());
  ASSERT_TRUE(client->WaitForServing(std::chrono::seconds(5)).ok());
  for (int i = 0; i < 12; ++i) ExpectEveryFrameOnceInOrder(RunPull(*client, 2, 2), 2);
  EXPECT_GE(a.streams(), 3) << "round_robin should spread streams";
  EXPECT_GE(b.streams(), 3);
  // A server whose health turns NOT_SERVING gets no new streams.
  a.SetServing(false);
  // The client learns it through its health watch on a's connection.
  std::this_thread::sleep_for(std::chrono::milliseconds(1000));
  const int a_before = a.streams();
  for (int i = 0; i < 6; ++i) ExpectEveryFrameOnceInOrder(RunPull(*client, 2, 2), 2);
  EXPECT_EQ(a.streams(), a_before);
}

// Separate clients with the same list (CLI runs, one stream each) spread over it: each started
// its ties at the first server, and every run went there.
TEST(DepthClient, SeparateClientsWithTheSameListSpreadOverIt) {
  FakeDepthServer a, b;
  for (int i = 0; i < 16; ++i) {
    auto client = Client(a.address() + "," + b.address());
    ASSERT_TRUE(client->WaitForServing(std::chrono::seconds(5)).ok());
    ExpectEveryFrameOnceInOrder(RunPull(*client, 1, 1), 1);
  }
  EXPECT_EQ(a.streams() + b.streams(), 16);
  // All 16 on one server by chance: 2 in 65536.
  EXPECT_GE(a.streams(), 1);
  EXPECT_GE(b.streams(), 1);
}

TEST(ClientOptions, CredentialsHookAndMetadataReachTheServer) {
  FakeDepthServer server;
  ClientOptions o;
  o.targets = server.address();
  int made = 0;
  o.credentials = [&made] {
    ++made;
    return grpc::InsecureChannelCredentials();
  };
  o.metadata = {{"authorization", "Bearer test-token"}};
  auto client = DepthClient::Create(o);
  ASSERT_TRUE(client.ok());
  EXPECT_EQ(made, 1);
  ExpectEveryFrameOnceInOrder(RunPull(**client, 2, 2), 2);
  ASSERT_EQ(server.authorizations().size(), 1u);
  EXPECT_EQ(server.authorizations()[0], "Bearer test-token");
  ClientOptions none = o;
  none.credentials = [] { return std::shared_ptr<grpc::ChannelCredentials>(); };
  EXPECT_FALSE(DepthClient::Create(none).ok());
}

TEST(ClientOptions, BadTargetsAreRefusedAtCreate) {
  for (const char* t : {"", "localhost", "host:port", "127.0.0.1:99999", "a:1,b"}) {
    ClientOptions o;
    o.targets = t;
    auto c = DepthClient::Create(o);
    EXPECT_FALSE(c.ok()) << t;
  }
}

TEST(WireConversion, EveryWireEncodingBecomesMetres) {
  FrameRequestOptions options;
  client_internal::FrameContext context;
  auto request = client_internal::BuildDepthRequest(SmallFrame(0), options, 7, &context);
  ASSERT_TRUE(request.ok());
  EXPECT_EQ(request->frame_id(), 7u);
  EXPECT_EQ(request->raw().data().size(), 32u * 24 * 3);
  v1::DepthResponse response = FakeDepthServer::Answer(*request);
  cv::Mat metres(24, 32, CV_32F, cv::Scalar(3.25f));
  for (auto [wire, encoding] : {std::pair{v1::FLOAT16, DepthEncoding::kFloat16},
                                std::pair{v1::UINT16_MM, DepthEncoding::kUint16Mm}}) {
    v1::DepthResponse r = response;
    r.mutable_depth()->set_encoding(wire);
    r.mutable_depth()->set_data(EncodeDepth(metres, encoding));
    DepthResult out = client_internal::ResultFromResponse(r, context, 1);
    ASSERT_TRUE(out.ok()) << out.status;
    EXPECT_FLOAT_EQ(out.depth.at<float>(3, 3), 3.25f);
  }
  v1::DepthResponse broken = response;
  broken.mutable_depth()->set_data("short");
  EXPECT_FALSE(client_internal::ResultFromResponse(broken, context, 1).ok());
  // JPEG and PNG transports carry encoded bytes.
  options.transport = FrameTransport::kPng;
  auto png = client_internal::BuildDepthRequest(SmallFrame(0), options, 0, &context);
  ASSERT_TRUE(png.ok());
  EXPECT_EQ(png->encoded().substr(1, 3), "PNG");
}

}  // namespace
}  // namespace sm4depth
