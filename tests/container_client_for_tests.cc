// The client side of deploy/test-image.sh: real frames (vtest.avi) through the client library
// into a server running in a container, from outside it.
//   container_client_for_tests ADDR METRICS_PORT VIDEO 'STOP COMMAND'
// 1. One session, window 4: 12 frames with a bad one (a PNG cut in half) at index 5. Every frame
//    is answered once, in send order; the bad one alone fails (INVALID_ARGUMENT).
// 2. Drain: two frames sent and held by the server (it must run with a long
//    --max-queue-delay-us and --max-batch-size > 2, so they wait there for a fuller batch: the
//    server's sm4depth_frames_in_flight says 2), then STOP COMMAND (docker/podman stop: SIGTERM)
//    runs. Both frames must be answered with depth, nothing is answered CANCELLED, and frames
//    sent after the server went away fail with a status of their own.
// Exit 0 when every check holds; each failure is one line on stderr.
#include <cstdlib>
#include <iostream>
#include <thread>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "service_test_support.h"
#include "sm4depth/client.h"

namespace {

using sm4depth::DepthFrame;
using sm4depth::DepthResult;

int failures = 0;
void Check(bool ok, const std::string& what) {
  if (!ok) {
    std::cerr << "container client: " << what << "\n";
    ++failures;
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 5) {
    std::cerr << "usage: container_client_for_tests ADDR METRICS_PORT VIDEO 'STOP COMMAND'\n";
    return 2;
  }
  const std::string address = argv[1];
  const int metrics_port = std::atoi(argv[2]);
  cv::VideoCapture video(argv[3]);
  std::vector<cv::Mat> frames;
  for (cv::Mat f; frames.size() < 16 && video.read(f);) frames.push_back(f.clone());
  if (frames.size() < 16) {
    std::cerr << "container client: cannot read 16 frames of " << argv[3] << "\n";
    return 2;
  }
  sm4depth::ClientOptions co;
  co.targets = address;
  co.connect_timeout = std::chrono::seconds(10);
  co.retry.max_attempts = 2;
  auto client = sm4depth::DepthClient::Create(co);
  if (!client.ok()) {
    std::cerr << "container client: " << client.status() << "\n";
    return 2;
  }
  auto frame = [&](int i) {
    DepthFrame f;
    f.image = frames[i % frames.size()];
    f.intrinsics = sm4depth::Intrinsics(700, 700);
    f.index = i;
    return f;
  };

  // 1. Ordered answers; a bad frame answered alone.
  {
    sm4depth::SessionOptions so;
    so.window = 4;
    auto session = (*client)->OpenSession(so);
    if (!session.ok()) {
      std::cerr << "container client: " << session.status() << "\n";
      return 1;
    }
    constexpr int kFrames = 12;
    constexpr int kBad = 5;
    std::vector<DepthResult> results;
    std::thread reader([&] {
      while (auto r = (*session)->Next()) results.push_back(std::move(*r));
    });
    for (int i = 0; i < kFrames; ++i) {
      DepthFrame f = frame(i);
      if (i == kBad) {
        // A PNG whose header is whole (the client reads the size from it) and whose data stops
        // half way: only the server's decoder can tell.
        std::vector<uint8_t> png;
        cv::imencode(".png", f.image, png);
        f.image = cv::Mat();
        f.encoded.assign(png.begin(), png.begin() + png.size() / 2);
      }
      auto sent = (*session)->Send(f);
      Check(sent.ok(), "send " + std::to_string(i) + ": " + sent.status().ToString());
    }
    absl::Status closed = (*session)->Close();
    reader.join();
    Check(closed.ok(), "close: " + closed.ToString());
    Check(results.size() == kFrames, "answers: " + std::to_string(results.size()));
    for (size_t i = 0; i < results.size(); ++i) {
      const DepthResult& r = results[i];
      Check(r.sequence == i && r.index == static_cast<int64_t>(i),
            "answer " + std::to_string(i) + " out of order");
      if (static_cast<int>(i) == kBad) {
        Check(absl::IsInvalidArgument(r.status),
              "the bad frame: " + r.status.ToString() + " (want INVALID_ARGUMENT)");
      } else {
        Check(r.ok() && r.depth.cols == 768 && r.depth.rows == 576 && r.MedianDepth() > 0,
              "frame " + std::to_string(i) + ": " + r.status.ToString());
      }
    }
    std::cout << "ordered: " << results.size() << " answers in order, the bad frame alone failed"
              << std::endl;
  }

  // 2. SIGTERM with two frames held by the server.
  sm4depth::SessionOptions so;
  so.window = 2;
  auto session = (*client)->OpenSession(so);
  if (!session.ok()) {
    std::cerr << "container client: " << session.status() << "\n";
    return 1;
  }
  std::vector<DepthResult> results;
  std::thread reader([&] {
    while (auto r = (*session)->Next()) results.push_back(std::move(*r));
  });
  for (int i = 0; i < 2; ++i) Check((*session)->Send(frame(i)).ok(), "drain send");
  bool held = false;
  for (int tries = 0; tries < 250 && !held; ++tries) {
    auto m = sm4depth::testing::ScrapeMetrics(metrics_port);
    held = m.count("sm4depth_frames_in_flight") && m["sm4depth_frames_in_flight"] == 2;
    if (!held) std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  Check(held, "the server never held both frames (sm4depth_frames_in_flight != 2)");
  const auto stop_start = std::chrono::steady_clock::now();
  const int stop_rc = std::system(argv[4]);
  const double stop_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - stop_start).count();
  Check(stop_rc == 0, std::string("'") + argv[4] + "' failed");
  // After the server is gone: each later frame gets a status of its own.
  for (int i = 2; i < 4; ++i) (void)(*session)->Send(frame(i));
  (void)(*session)->Close();
  reader.join();
  int after = 0;
  for (size_t i = 0; i < results.size(); ++i) {
    const DepthResult& r = results[i];
    Check(r.sequence == i, "drain answer " + std::to_string(i) + " out of order");
    Check(!absl::IsCancelled(r.status), "frame " + std::to_string(i) + " was cancelled");
    if (i < 2) {
      Check(r.ok(), "frame " + std::to_string(i) + " in flight at SIGTERM: " + r.status.ToString());
    } else {
      after += !r.ok();
    }
  }
  Check(results.size() == 4 || results.size() == 2,
        "drain answers: " + std::to_string(results.size()));
  Check(after == static_cast<int>(results.size()) - 2, "a frame after the stop had depth");
  std::cout << "drain: both frames in flight answered with depth; the stop took " << stop_s
            << " s" << std::endl;
  return failures == 0 ? 0 : 1;
}
