// sm4depth-server in-process on 127.0.0.1 with seeded tiny weights: ordering and batching
// across streams, parity with offline inference, bad inputs, limits, health, cancellation,
// client death and shutdown without leaks.
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <unistd.h>
#include <sys/wait.h>

#include <atomic>
#include <cerrno>
#include <cmath>
#include <csignal>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <optional>
#include <thread>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <nlohmann/json.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_split.h"

#include "sm4depth/depth_encoding.h"
#include "service_test_support.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "test_support.h"

namespace sm4depth {
namespace {

using namespace ::sm4depth::testing;  // NOLINT
using grpc::ClientContext;

int Code(const v1::DepthResponse& r) { return r.status().code(); }

// Sends every request on one stream (from a writer thread) and reads every answer.
std::vector<v1::DepthResponse> RunStream(
    v1::DepthService::Stub* stub, const std::vector<v1::DepthRequest>& requests,
    grpc::Status* status = nullptr,
    std::optional<std::chrono::system_clock::time_point> deadline = std::nullopt) {
  ClientContext ctx;
  if (deadline) ctx.set_deadline(*deadline);
  auto stream = stub->StreamDepth(&ctx);
  std::thread writer([&] {
    for (const auto& r : requests) {
      if (!stream->Write(r)) break;
    }
    stream->WritesDone();
  });
  std::vector<v1::DepthResponse> out;
  v1::DepthResponse resp;
  while (stream->Read(&resp)) out.push_back(resp);
  writer.join();
  grpc::Status st = stream->Finish();
  if (status) *status = st;
  return out;
}

class ServiceTest : public ::testing::Test {
 protected:
  void SetUp() override { Start(TestServerOptions()); }
  void Start(const server::ServerOptions& o) {
    server_ = StartTestServer(o);
    ASSERT_NE(server_, nullptr);
    stub_ = v1::DepthService::NewStub(Channel(server_->port()));
  }
  void TearDown() override {
    if (server_) {
      EXPECT_TRUE(WaitFor([&] { return NothingLeaked(*server_); }, std::chrono::seconds(20)))
          << "frame states " << server_->metrics().frame_states_created.value() << " created, "
          << server_->metrics().frame_states_released.value() << " released; stream states "
          << server_->metrics().stream_states_created.value() << "/"
          << server_->metrics().stream_states_released.value();
      server_->Shutdown();
    }
  }
  std::unique_ptr<server::DepthServer> server_;
  std::unique_ptr<v1::DepthService::Stub> stub_;
};

TEST_F(ServiceTest, ThreeConcurrentStreamsAnswerInOrderBatchedAcrossStreams) {
  std::vector<std::vector<v1::DepthResponse>> results(3);
  std::vector<std::thread> threads;
  for (int s = 0; s < 3; ++s) {
    threads.emplace_back([&, s] {
      std::vector<v1::DepthRequest> reqs;
      for (int i = 0; i < 8; ++i) reqs.push_back(GoodRequest(s * 100 + i, SyntheticImage(320, 240, s * 10 + i)));
      results[s] = RunStream(stub_.get(), reqs);
    });
  }
  for (auto& t : threads) t.join();
  for (int s = 0; s < 3; ++s) {
    ASSERT_EQ(results[s].size(), 8u) << "stream " << s;
    for (int i = 0; i < 8; ++i) {
      const v1::DepthResponse& r = results[s][i];
      EXPECT_EQ(r.frame_id(), static_cast<uint64_t>(s * 100 + i)) << "order";
      EXPECT_EQ(r.timestamp_us(), (s * 100 + i) * 33333);
      EXPECT_EQ(Code(r), 0) << r.status().message();
      EXPECT_EQ(r.depth().width(), 320u);
      EXPECT_EQ(r.depth().height(), 240u);
      EXPECT_EQ(r.range_domain_probabilities_size(), 4);
      EXPECT_EQ(r.range_domain_upper_bounds_m(3), 80.0f);
      EXPECT_GE(r.timings().batch_size(), 1u);
    }
  }
  // Batches of more than one frame formed across the streams, as the metrics show.
  auto m = ScrapeMetrics(server_->metrics_port());
  const double batches = m["sm4depth_batch_frames_count"];
  const double single = m["sm4depth_batch_frames_bucket{le=\"1\"}"];
  EXPECT_GT(batches, 0);
  EXPECT_LT(single, batches) << "every batch held one frame";
  EXPECT_EQ(m["sm4depth_frames_total{status=\"ok\"}"], 24);
  EXPECT_EQ(m["sm4depth_serving"], 1);

  // Frames that ran in cross-stream batches equal the offline `sm4depth infer` of the frame.
  const std::string dir = MakeTempDir("svc-streams");
  for (auto [s, i] : {std::pair{0, 0}, std::pair{1, 4}, std::pair{2, 7}}) {
    const std::string png = dir + "/f" + std::to_string(s) + std::to_string(i) + ".png";
    cv::imwrite(png, SyntheticImage(320, 240, s * 10 + i));
    std::string output;
    ASSERT_EQ(RunCommand(BinaryDir() + "/sm4depth infer --random-weights " + kTestWeights +
                             " --image " + png + " --fx 500 --fy 500 --out " + png + ".pfm",
                         &output),
              0)
        << output;
    auto offline = ReadDepthFile(png + ".pfm");
    ASSERT_TRUE(offline.ok());
    const v1::DepthResponse& r = results[s][i];
    auto served = DecodeDepth(r.depth().data(), r.depth().width(), r.depth().height(),
                              DepthEncoding::kFloat32);
    ASSERT_TRUE(served.ok());
    std::vector<float> ref(offline->begin<float>(), offline->end<float>());
    auto e = CompareRelative(*served, ref);
    EXPECT_LE(e.mean, 1e-5) << "stream " << s << " frame " << i << " (batch of "
                            << r.timings().batch_size() << ")";
  }
}

TEST(ServiceInputRing, FullBatchesRunOnTheAlignedInputsWithoutACopy) {
  // Frames are aligned into the model's input ring at their queue numbers, so a batch of four
  // is one block the network reads as it lies. One stream, four frames in flight, a queue delay
  // no batch waits out: four batches of four, none gathered.
  server::ServerOptions o = TestServerOptions();
  o.max_queue_delay_us = 60'000'000;
  o.max_inflight_per_stream = 4;
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  auto stub = v1::DepthService::NewStub(Channel(server->port()));
  std::vector<v1::DepthRequest> requests;
  for (int i = 0; i < 16; ++i) requests.push_back(GoodRequest(i, SyntheticImage(320, 240, i)));
  const std::vector<v1::DepthResponse> answers = RunStream(stub.get(), requests);
  ASSERT_EQ(answers.size(), 16u);
  for (int i = 0; i < 16; ++i) {
    EXPECT_EQ(answers[i].frame_id(), static_cast<uint64_t>(i));
    EXPECT_EQ(Code(answers[i]), 0) << answers[i].status().message();
    EXPECT_EQ(answers[i].timings().batch_size(), 4u) << "frame " << i;
  }
  auto m = ScrapeMetrics(server->metrics_port());
  EXPECT_EQ(m["sm4depth_batches_total"], 4);
  ASSERT_EQ(m.count("sm4depth_gathered_batches_total"), 1u);
  EXPECT_EQ(m["sm4depth_gathered_batches_total"], 0) << "a batch's inputs were copied together";
  // The input buffers: no slot of the ring found still out; a second run of the stream
  // allocates none and takes none of those held for reuse (the warm-up's buffers).
  EXPECT_EQ(m.at("sm4depth_input_ring_misses_total"), 0);
  const double allocations = m.at("sm4depth_input_buffer_allocations_total");
  const double cached = m.at("sm4depth_input_cached_bytes");
  EXPECT_GE(allocations, 1);
  EXPECT_EQ(RunStream(stub.get(), requests).size(), 16u);
  m = ScrapeMetrics(server->metrics_port());
  EXPECT_EQ(m.at("sm4depth_input_buffer_allocations_total"), allocations)
      << "a steady stream allocated input buffers";
  EXPECT_EQ(m.at("sm4depth_input_cached_bytes"), cached);
  EXPECT_EQ(m.at("sm4depth_input_ring_misses_total"), 0);
  server->Shutdown();
}

TEST_F(ServiceTest, DepthEqualsOfflineInferForTheSameFrame) {
  const std::string dir = MakeTempDir("svc-parity");
  cv::Mat img = SyntheticImage(400, 300, 5);
  cv::imwrite(dir + "/frame.png", img);
  for (bool aligned : {false, true}) {
    v1::DepthRequest req = GoodRequest(1, img, 420.0);
    if (aligned) req.set_output_frame(v1::ALIGNED);
    auto out = RunStream(stub_.get(), {req});
    ASSERT_EQ(out.size(), 1u);
    ASSERT_EQ(Code(out[0]), 0) << out[0].status().message();
    auto depth = DecodeDepth(out[0].depth().data(), out[0].depth().width(),
                             out[0].depth().height(), DepthEncoding::kFloat32);
    ASSERT_TRUE(depth.ok());
    std::string output;
    const std::string pfm = dir + (aligned ? "/a.pfm" : "/o.pfm");
    int rc = RunCommand(BinaryDir() + "/sm4depth infer --random-weights " + kTestWeights +
                            " --image " + dir + "/frame.png --fx 420 --fy 420 --frame " +
                            (aligned ? "aligned" : "original") + " --out " + pfm,
                        &output);
    ASSERT_EQ(rc, 0) << output;
    auto offline = ReadDepthFile(pfm);
    ASSERT_TRUE(offline.ok());
    ASSERT_EQ(offline->size(), depth->size());
    std::vector<float> ref(offline->begin<float>(), offline->end<float>());
    auto e = CompareRelative(*depth, ref);
    EXPECT_LE(e.mean, 1e-5) << (aligned ? "aligned" : "original");
    EXPECT_LE(e.max, 5e-4);
  }
}

TEST_F(ServiceTest, EveryBadInputFailsAloneAndTheNextFrameSucceeds) {
  cv::Mat img = SyntheticImage(160, 120, 1);
  std::vector<std::pair<v1::DepthRequest, std::pair<int, std::string>>> cases;
  auto bad = [&](std::function<void(v1::DepthRequest*)> mutate, grpc::StatusCode code,
                 std::string text) {
    v1::DepthRequest r = GoodRequest(cases.size(), img);
    mutate(&r);
    cases.push_back({r, {code, text}});
  };
  std::string jpg = EncodeJpeg(img), png = EncodePng(img);
  bad([](auto* r) { r->set_encoded("GIF89a not an image at all"); }, grpc::INVALID_ARGUMENT,
      "neither JPEG nor PNG");
  bad([](auto* r) { r->set_encoded(std::string("BM") + std::string(100, 'x')); },
      grpc::INVALID_ARGUMENT, "neither JPEG nor PNG");
  bad([&](auto* r) { r->set_encoded(jpg.substr(0, jpg.size() / 2)); }, grpc::INVALID_ARGUMENT,
      "truncated JPEG");
  bad([&](auto* r) { r->set_encoded(png.substr(0, png.size() / 2)); }, grpc::INVALID_ARGUMENT,
      "truncated PNG");
  bad([&](auto* r) {
        std::string corrupt = png;
        for (size_t i = 40; i + 20 < corrupt.size(); ++i) corrupt[i] ^= 0x5a;
        r->set_encoded(corrupt);
      },
      grpc::INVALID_ARGUMENT, "PNG");
  bad([&](auto* r) {
        std::string huge = png;  // IHDR claims 50000 x 50000
        huge[16] = 0; huge[17] = 0; huge[18] = static_cast<char>(0xC3); huge[19] = 0x50;
        huge[20] = 0; huge[21] = 0; huge[22] = static_cast<char>(0xC3); huge[23] = 0x50;
        r->set_encoded(huge);
      },
      grpc::RESOURCE_EXHAUSTED, "pixel limit");
  auto raw = [&](uint32_t w, uint32_t h, uint32_t stride, size_t bytes, v1::PixelFormat f) {
    return [=](v1::DepthRequest* r) {
      r->mutable_raw()->set_width(w);
      r->mutable_raw()->set_height(h);
      r->mutable_raw()->set_row_stride(stride);
      r->mutable_raw()->set_format(f);
      r->mutable_raw()->set_data(std::string(bytes, '\x40'));
    };
  };
  bad(raw(160, 120, 0, 160 * 120 * 3 - 1, v1::BGR8), grpc::INVALID_ARGUMENT, "needs 57600");
  bad(raw(160, 120, 400, 400 * 120 - 10, v1::RGB8), grpc::INVALID_ARGUMENT, "row_stride 400");
  bad(raw(160, 120, 100, 100 * 120, v1::RGB8), grpc::INVALID_ARGUMENT, "less than width x 3");
  bad(raw(160, 120, 0, 160 * 120 * 3, v1::PIXEL_FORMAT_UNSPECIFIED), grpc::INVALID_ARGUMENT,
      "pixel format");
  bad(raw(100000, 100000, 0, 10, v1::RGB8), grpc::RESOURCE_EXHAUSTED, "pixel limit");
  // Sides whose product passes int64 (undefined behaviour in the answer-size check).
  bad(raw(0xFFFFFFFFu, 0xFFFFFFFFu, 0, 10, v1::RGB8), grpc::RESOURCE_EXHAUSTED, "pixel limit");
  bad([](auto* r) { r->clear_intrinsics(); }, grpc::INVALID_ARGUMENT, "intrinsics are missing");
  bad([](auto* r) { r->mutable_intrinsics()->set_fx(0); }, grpc::INVALID_ARGUMENT,
      "must be positive");
  bad([](auto* r) { r->mutable_intrinsics()->set_fy(-300); }, grpc::INVALID_ARGUMENT,
      "must be positive");
  bad([](auto* r) { r->mutable_intrinsics()->set_fx(std::nan("")); }, grpc::INVALID_ARGUMENT,
      "finite");
  bad([](auto* r) { r->mutable_intrinsics()->set_fy(std::numeric_limits<double>::infinity()); },
      grpc::INVALID_ARGUMENT, "finite");
  bad([](auto* r) { r->mutable_intrinsics()->set_cx(std::nan("")); r->mutable_intrinsics()->set_cy(3); },
      grpc::INVALID_ARGUMENT, "principal point");
  bad([](auto* r) { r->set_depth_encoding(static_cast<v1::DepthEncoding>(7)); },
      grpc::INVALID_ARGUMENT, "unknown depth_encoding value 7");
  bad([](auto* r) { r->set_output_frame(static_cast<v1::OutputFrame>(-2)); },
      grpc::INVALID_ARGUMENT, "unknown output_frame");
  bad([](auto* r) { r->clear_encoded(); }, grpc::INVALID_ARGUMENT, "no image");
  bad([](auto* r) { r->mutable_intrinsics()->set_fx(1e9); r->mutable_intrinsics()->set_fy(1e9); },
      grpc::INVALID_ARGUMENT, "field-of-view window");
  // A real narrow field of view whose window passes the pixel limit: a limit, not a bad input.
  bad([](auto* r) { r->mutable_intrinsics()->set_fx(9000); r->mutable_intrinsics()->set_fy(9000); },
      grpc::RESOURCE_EXHAUSTED, "field-of-view window, over the 40000000-pixel limit");

  std::vector<v1::DepthRequest> reqs;
  for (const auto& c : cases) {
    reqs.push_back(c.first);
    v1::DepthRequest good = GoodRequest(1000 + reqs.size(), img);
    reqs.push_back(good);
  }
  grpc::Status st;
  auto out = RunStream(stub_.get(), reqs, &st);
  EXPECT_TRUE(st.ok()) << st.error_message();
  ASSERT_EQ(out.size(), reqs.size());
  for (size_t i = 0; i < cases.size(); ++i) {
    const v1::DepthResponse& r = out[2 * i];
    EXPECT_EQ(r.frame_id(), reqs[2 * i].frame_id());
    EXPECT_EQ(Code(r), cases[i].second.first) << i << ": " << r.status().message();
    EXPECT_NE(r.status().message().find(cases[i].second.second), std::string::npos)
        << i << ": '" << r.status().message() << "' lacks '" << cases[i].second.second << "'";
    EXPECT_EQ(r.depth().data().size(), 0u);
    const v1::DepthResponse& next = out[2 * i + 1];
    EXPECT_EQ(Code(next), 0) << "the good frame after case " << i << ": " << next.status().message();
    EXPECT_GT(next.depth().data().size(), 0u);
  }
}

TEST_F(ServiceTest, RawFramesAndEveryEncodingAndFrame) {
  cv::Mat img = SyntheticImage(200, 150, 3);
  // The same pixels as PNG and as raw BGR (with padded rows) give the same depth.
  v1::DepthRequest png = GoodRequest(1, img);
  v1::DepthRequest raw = GoodRequest(2, img);
  raw.clear_encoded();
  const uint32_t stride = 200 * 3 + 8;
  std::string bytes(stride * 150, '\0');
  for (int y = 0; y < 150; ++y) std::memcpy(&bytes[y * stride], img.ptr(y), 600);
  raw.mutable_raw()->set_width(200);
  raw.mutable_raw()->set_height(150);
  raw.mutable_raw()->set_row_stride(stride);
  raw.mutable_raw()->set_format(v1::BGR8);
  raw.mutable_raw()->set_data(bytes);
  v1::DepthRequest half = png, mm = png, aligned = png;
  half.set_frame_id(3);
  half.set_depth_encoding(v1::FLOAT16);
  mm.set_frame_id(4);
  mm.set_depth_encoding(v1::UINT16_MM);
  aligned.set_frame_id(5);
  aligned.set_output_frame(v1::ALIGNED);
  aligned.set_include_bin_centers(true);
  auto out = RunStream(stub_.get(), {png, raw, half, mm, aligned});
  ASSERT_EQ(out.size(), 5u);
  for (const auto& r : out) ASSERT_EQ(Code(r), 0) << r.frame_id() << ": " << r.status().message();
  auto f32 = DecodeDepth(out[0].depth().data(), 200, 150, DepthEncoding::kFloat32);
  auto raw32 = DecodeDepth(out[1].depth().data(), 200, 150, DepthEncoding::kFloat32);
  ASSERT_TRUE(f32.ok() && raw32.ok());
  std::vector<float> png_depth(f32->begin<float>(), f32->end<float>());
  // The same pixels; only the batch they ran in may differ (float summation order).
  EXPECT_LE(CompareRelative(*raw32, png_depth).mean, 1e-5) << "raw and PNG differ";
  auto f16 = DecodeDepth(out[2].depth().data(), 200, 150, DepthEncoding::kFloat16);
  auto u16 = DecodeDepth(out[3].depth().data(), 200, 150, DepthEncoding::kUint16Mm);
  ASSERT_TRUE(f32.ok() && f16.ok() && u16.ok());
  EXPECT_EQ(out[2].depth().data().size(), 200u * 150 * 2);
  EXPECT_LT(cv::norm(*f32, *f16, cv::NORM_INF), 0.05);
  EXPECT_LT(cv::norm(*f32, *u16, cv::NORM_INF), 0.0006);
  EXPECT_EQ(out[4].depth().width(), 564u);
  EXPECT_EQ(out[4].depth().height(), 424u);
  EXPECT_EQ(out[4].depth().frame(), v1::ALIGNED);
  EXPECT_EQ(out[4].bin_centers_m_size(), 64);
  EXPECT_EQ(out[0].bin_centers_m_size(), 0);
  EXPECT_NEAR(out[4].depth().intrinsics().fx(), 574.6, 2.0);
  // The valid rectangle of the original frame is the window's part of the image.
  const v1::Rect& v = out[0].depth().valid_rect();
  EXPECT_GE(v.x(), 0);
  EXPECT_LE(v.x() + v.width(), 200);
}

TEST_F(ServiceTest, UnaryCallAndModelInfo) {
  v1::DepthResponse resp;
  ClientContext ctx;
  grpc::Status st = stub_->EstimateDepth(&ctx, GoodRequest(9, SyntheticImage(128, 96, 2)), &resp);
  ASSERT_TRUE(st.ok()) << st.error_message();
  EXPECT_EQ(Code(resp), 0);
  EXPECT_EQ(resp.frame_id(), 9u);
  EXPECT_EQ(resp.depth().width(), 128u);

  v1::ModelInfo info;
  ClientContext ctx2;
  ASSERT_TRUE(stub_->GetModelInfo(&ctx2, v1::GetModelInfoRequest(), &info).ok());
  EXPECT_EQ(info.variant(), "tiny");
  EXPECT_EQ(info.range_domains(), 4u);
  EXPECT_EQ(info.bins(), 64u);
  EXPECT_EQ(info.input_width(), 564u);
  EXPECT_EQ(info.input_height(), 424u);
  EXPECT_EQ(info.max_batch_size(), 4u);
  EXPECT_TRUE(info.random_weights());
  EXPECT_EQ(info.limits().max_message_bytes(), 64u << 20);
  EXPECT_EQ(info.server_version(), server::kServerVersion);
  EXPECT_EQ(info.drop_policy(), "block");
}

TEST_F(ServiceTest, FrameTimeoutIsAnsweredDeadlineExceededAndNotComputed) {
  v1::DepthRequest late = GoodRequest(1, SyntheticImage(640, 480, 4));
  late.set_timeout_us(1);  // certain to pass during decoding
  auto out = RunStream(stub_.get(), {late, GoodRequest(2, SyntheticImage(64, 48, 4))});
  ASSERT_EQ(out.size(), 2u);
  EXPECT_EQ(Code(out[0]), grpc::DEADLINE_EXCEEDED) << out[0].status().message();
  EXPECT_EQ(Code(out[1]), 0);
  auto m = ScrapeMetrics(server_->metrics_port());
  EXPECT_EQ(m["sm4depth_frames_total{status=\"deadline_exceeded\"}"], 1);
  // The largest timeout is no limit (it overflowed the clock and expired the frame at once).
  v1::DepthRequest forever = GoodRequest(3, SyntheticImage(64, 48, 4));
  forever.set_timeout_us(std::numeric_limits<int64_t>::max());
  out = RunStream(stub_.get(), {forever});
  ASSERT_EQ(out.size(), 1u);
  EXPECT_EQ(Code(out[0]), 0) << out[0].status().message();
}

TEST_F(ServiceTest, OversizedMessageIsRefusedByGrpcAndTheServerKeepsServing) {
  server_->Shutdown();
  server::ServerOptions o = TestServerOptions();
  o.max_message_bytes = 1 << 20;
  Start(o);
  v1::DepthRequest big = GoodRequest(1, SyntheticImage(64, 48, 1));
  big.set_encoded(big.encoded() + std::string(2 << 20, '\0'));
  v1::DepthResponse resp;
  ClientContext ctx;
  grpc::Status st = stub_->EstimateDepth(&ctx, big, &resp);
  EXPECT_EQ(st.error_code(), grpc::RESOURCE_EXHAUSTED) << st.error_message();
  ClientContext ctx2;
  st = stub_->EstimateDepth(&ctx2, GoodRequest(2, SyntheticImage(64, 48, 1)), &resp);
  ASSERT_TRUE(st.ok()) << st.error_message();
  EXPECT_EQ(Code(resp), 0);
}

TEST_F(ServiceTest, LatestOnlyAnswersEveryFrameInOrderAndDropsStaleOnes) {
  server_->Shutdown();
  server::ServerOptions o = TestServerOptions();
  o.drop_policy = "latest-only";
  o.max_queue_delay_us = 0;
  Start(o);
  std::vector<v1::DepthRequest> reqs;
  for (int i = 0; i < 12; ++i) reqs.push_back(GoodRequest(i, SyntheticImage(480, 360, i)));
  auto out = RunStream(stub_.get(), reqs);
  ASSERT_EQ(out.size(), 12u) << "every frame is answered";
  int ok = 0, dropped = 0;
  for (int i = 0; i < 12; ++i) {
    EXPECT_EQ(out[i].frame_id(), static_cast<uint64_t>(i));
    ok += Code(out[i]) == 0;
    dropped += Code(out[i]) == grpc::RESOURCE_EXHAUSTED;
  }
  EXPECT_EQ(ok + dropped, 12);
  EXPECT_GT(ok, 0);
  EXPECT_EQ(Code(out.back()), 0) << "the latest frame always runs";
  EXPECT_EQ(server_->core().scheduler_stats().superseded, dropped);
  auto m = ScrapeMetrics(server_->metrics_port());
  EXPECT_EQ(m["sm4depth_frames_dropped_total{reason=\"superseded\"}"], dropped);
  EXPECT_EQ(m["sm4depth_frames_total{status=\"resource_exhausted\"}"], dropped);
}

TEST_F(ServiceTest, BlockPolicyBoundsFramesInFlightPerStream) {
  // With block the server stops reading: in flight never exceeds the limit.
  std::atomic<bool> done{false};
  double max_in_flight = 0;
  std::thread sampler([&] {
    while (!done.load()) {
      max_in_flight = std::max(max_in_flight, server_->metrics().frames_in_flight.value());
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
    }
  });
  std::vector<v1::DepthRequest> reqs;
  for (int i = 0; i < 16; ++i) reqs.push_back(GoodRequest(i, SyntheticImage(320, 240, i)));
  auto out = RunStream(stub_.get(), reqs);
  done.store(true);
  sampler.join();
  ASSERT_EQ(out.size(), 16u);
  for (const auto& r : out) EXPECT_EQ(Code(r), 0);
  EXPECT_LE(max_in_flight, 4 + 1);  // the limit, plus the frame being read
}

// Under block a frame beyond the stream's limit is held and the stream stops reading until it
// is admitted. A held frame that ends otherwise (its deadline passes while held) must let the
// stream read on: it stopped reading for good, and the stream hung with its later frames and
// its half-close unread.
TEST_F(ServiceTest, AHeldFrameThatExpiresLetsTheStreamReadOn) {
  std::vector<v1::DepthRequest> reqs;
  for (int i = 0; i < 4; ++i) reqs.push_back(GoodRequest(i, SyntheticImage(640, 480, i)));
  reqs.push_back(GoodRequest(4, SyntheticImage(64, 48, 4)));
  reqs.back().set_timeout_us(1000);  // passes while the four before it fill the stream's limit
  reqs.push_back(GoodRequest(5, SyntheticImage(64, 48, 5)));
  grpc::Status st;
  auto out = RunStream(stub_.get(), reqs, &st,
                       std::chrono::system_clock::now() + std::chrono::seconds(30));
  ASSERT_TRUE(st.ok()) << st.error_code() << ": " << st.error_message();
  ASSERT_EQ(out.size(), 6u);
  for (int i = 0; i < 6; ++i) {
    EXPECT_EQ(out[i].frame_id(), static_cast<uint64_t>(i));
    EXPECT_EQ(Code(out[i]), i == 4 ? grpc::DEADLINE_EXCEEDED : 0) << i << ": "
                                                                 << out[i].status().message();
  }
  EXPECT_GE(server_->core().scheduler_stats().held, 1) << "frame 4 was held";
}

TEST_F(ServiceTest, CancellingAStreamMidFlightReleasesEverything) {
  ClientContext ctx;
  auto stream = stub_->StreamDepth(&ctx);
  for (int i = 0; i < 4; ++i) ASSERT_TRUE(stream->Write(GoodRequest(i, SyntheticImage(640, 480, i))));
  ASSERT_TRUE(WaitFor([&] { return server_->metrics().frames_in_flight.value() >= 2; },
                      std::chrono::seconds(10)));
  ctx.TryCancel();
  v1::DepthResponse r;
  while (stream->Read(&r)) {
  }
  EXPECT_EQ(stream->Finish().error_code(), grpc::CANCELLED);
  EXPECT_TRUE(WaitFor([&] { return NothingLeaked(*server_); }, std::chrono::seconds(20)));
  // A new stream works.
  auto out = RunStream(stub_.get(), {GoodRequest(7, SyntheticImage(64, 48, 7))});
  ASSERT_EQ(out.size(), 1u);
  EXPECT_EQ(Code(out[0]), 0);
}

TEST_F(ServiceTest, KilledClientProcessLeavesNothingBehind) {
  const std::string cmd = BinaryDir() + "/stream_client_for_tests 127.0.0.1:" +
                          std::to_string(server_->port());
  FILE* child = ::popen(("exec " + cmd + " & echo $!").c_str(), "r");
  ASSERT_NE(child, nullptr);
  int pid = 0;
  ASSERT_EQ(std::fscanf(child, "%d", &pid), 1);
  ::pclose(child);
  ASSERT_TRUE(WaitFor([&] { return server_->metrics().frames.With("ok").value() >= 2; },
                      std::chrono::seconds(30)))
      << "the client never got answers";
  ASSERT_TRUE(WaitFor([&] { return server_->metrics().frames_in_flight.value() >= 1; },
                      std::chrono::seconds(10)));
  ::kill(pid, SIGKILL);
  EXPECT_TRUE(WaitFor([&] { return NothingLeaked(*server_) &&
                                   server_->metrics().streams_active.value() == 0; },
                      std::chrono::seconds(30)))
      << server_->metrics().frame_states_created.value() << " vs "
      << server_->metrics().frame_states_released.value();
  auto out = RunStream(stub_.get(), {GoodRequest(7, SyntheticImage(64, 48, 7))});
  ASSERT_EQ(out.size(), 1u);
  EXPECT_EQ(Code(out[0]), 0);
}

// grpcurl's view: the reflection service lists the depth service and serves its descriptor.
class ReflectionCall : public grpc::ClientBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer> {
 public:
  ReflectionCall(grpc::GenericStub* stub, const std::string& request) {
    grpc::Slice slice(request);
    request_ = grpc::ByteBuffer(&slice, 1);
    stub->PrepareBidiStreamingCall(
        &ctx_, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
        grpc::StubOptions(), this);
    StartWrite(&request_);
    StartRead(&response_);
    StartCall();
  }
  void OnWriteDone(bool) override { StartWritesDone(); }
  void OnReadDone(bool ok) override {
    if (!ok) return;
    std::vector<grpc::Slice> slices;
    response_.Dump(&slices);
    for (const auto& s : slices) received_.append(reinterpret_cast<const char*>(s.begin()), s.size());
    StartRead(&response_);
  }
  void OnDone(const grpc::Status& s) override {
    std::lock_guard<std::mutex> l(mu_);
    status_ = s;
    done_ = true;
    cv_.notify_all();
  }
  std::string Wait(grpc::Status* status) {
    std::unique_lock<std::mutex> l(mu_);
    cv_.wait(l, [&] { return done_; });
    *status = status_;
    return received_;
  }

 private:
  grpc::ClientContext ctx_;
  grpc::ByteBuffer request_, response_;
  std::string received_;
  std::mutex mu_;
  std::condition_variable cv_;
  bool done_ = false;
  grpc::Status status_;
};

TEST(ServiceReflection, ListsTheServicesAndServesTheirDescriptors) {
  server::ServerOptions o = TestServerOptions();
  o.reflection = true;
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  grpc::GenericStub stub(Channel(server->port()));
  grpc::Status st;
  // ServerReflectionRequest{list_services: ""}: field 7, empty string.
  ReflectionCall list(&stub, std::string("\x3a\x00", 2));
  std::string services = list.Wait(&st);
  ASSERT_TRUE(st.ok()) << st.error_message();
  EXPECT_NE(services.find("sm4depth.v1.DepthService"), std::string::npos);
  EXPECT_NE(services.find("grpc.health.v1.Health"), std::string::npos);
  // ServerReflectionRequest{file_containing_symbol: "sm4depth.v1.DepthService"}: field 4.
  const std::string symbol = "sm4depth.v1.DepthService";
  ReflectionCall file(&stub, std::string("\x22") + static_cast<char>(symbol.size()) + symbol);
  std::string descriptor = file.Wait(&st);
  ASSERT_TRUE(st.ok()) << st.error_message();
  EXPECT_NE(descriptor.find("sm4depth/v1/depth_service.proto"), std::string::npos);
  EXPECT_NE(descriptor.find("StreamDepth"), std::string::npos);
  server->Shutdown();
}

grpc::health::v1::HealthCheckResponse::ServingStatus Health(grpc::Channel* channel,
                                                            const std::string& service,
                                                            grpc::Status* st) {
  auto stub = grpc::health::v1::Health::NewStub(std::shared_ptr<grpc::Channel>(
      channel, [](grpc::Channel*) {}));
  grpc::health::v1::HealthCheckRequest req;
  req.set_service(service);
  grpc::health::v1::HealthCheckResponse resp;
  ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(5));
  *st = stub->Check(&ctx, req, &resp);
  return resp.status();
}

// Tried as a new user would, the hand-written endpoint served one connection at a time: one
// client that never finished its request delayed every scrape by a second, 18 made /metrics
// time out. With 300 idle or half-sent connections held, scrapes stay fast; idle ones are
// closed by the server; an oversized request, another path or method are refused.
TEST(MetricsEndpoint, ScrapesStayFastWithHundredsOfIdleAndSlowConnectionsHeld) {
  auto server = StartTestServer(TestServerOptions());
  ASSERT_NE(server, nullptr);
  const int port = server->metrics_port();
  std::vector<int> held;
  for (int i = 0; i < 300; ++i) {
    const int fd =
        ConnectLoopback(port, i % 2 == 0 ? "" : "GET /metrics HTTP/1.1\r\nHost: slow\r\n");
    ASSERT_GE(fd, 0) << "connection " << i;
    held.push_back(fd);
  }
  for (int i = 0; i < 5; ++i) {
    const auto start = std::chrono::steady_clock::now();
    int code = 0;
    const std::string body = HttpGet(port, "/metrics", &code);
    const auto took = std::chrono::steady_clock::now() - start;
    EXPECT_EQ(code, 200);
    EXPECT_NE(body.find("sm4depth_frames_in_flight"), std::string::npos);
    EXPECT_LT(took, std::chrono::milliseconds(500)) << "scrape " << i << " with 300 held";
  }
  int code = 0;
  HttpGet(port, "/healthz", &code);
  EXPECT_EQ(code, 200);
  HttpGet(port, "/etc/passwd", &code);
  EXPECT_EQ(code, 404);
  HttpGet(port, "/metrics?x=1", &code);
  EXPECT_EQ(code, 200) << "a query string is not part of the path";
  {
    const int fd = ConnectLoopback(port, "POST /metrics HTTP/1.1\r\nHost: x\r\n"
                                        "Content-Length: 4\r\n\r\nabcd");
    char buf[64] = {0};
    ASSERT_GT(::recv(fd, buf, sizeof(buf) - 1, 0), 12);
    EXPECT_EQ(std::string(buf).substr(9, 3), "405");
    ::close(fd);
  }
  {
    // 64 KiB of headers: refused (4xx) or cut off, never buffered without bound.
    const int fd = ConnectLoopback(port, "GET /metrics HTTP/1.1\r\nX-Big: " +
                                            std::string(64 * 1024, 'a') + "\r\n\r\n");
    char buf[64] = {0};
    const ssize_t n = ::recv(fd, buf, sizeof(buf) - 1, 0);
    if (n > 12) {
      EXPECT_EQ(buf[9], '4') << buf;
    }
    ::close(fd);
  }
  // The server closes an idle connection itself (5 s), so held sockets cannot pile up forever.
  pollfd p{held[0], POLLIN, 0};
  ASSERT_EQ(::poll(&p, 1, 9000), 1) << "an idle connection was never closed";
  char c;
  EXPECT_EQ(::recv(held[0], &c, 1, 0), 0);
  for (int fd : held) ::close(fd);
  HttpGet(port, "/metrics", &code);
  EXPECT_EQ(code, 200);
}

// sm4depth_model_info{} 1 was reported while no model was loaded: a dashboard counting
// loaded models counted it.
TEST(MetricsEndpoint, ModelInfoOnlyOnceAModelServes) {
  server::ServiceMetrics m;
  EXPECT_EQ(m.RenderPrometheus().find("sm4depth_model_info{"), std::string::npos);
  m.model_labels = {{"variant", "tiny"}};
  EXPECT_NE(m.RenderPrometheus().find("sm4depth_model_info{variant=\"tiny\"} 1\n"),
            std::string::npos);
}

// --metrics-listen [::]:P listened on IPv6 only (libmicrohttpd's MHD_USE_IPv6), while --listen
// [::] takes both families: a scrape of 127.0.0.1 was refused. Both families now.
TEST(MetricsEndpoint, TheWildcardIPv6AddressTakesIPv4ScrapesToo) {
  server::ServerOptions o = TestServerOptions();
  o.metrics_listen = "[::]:0";
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  int code = 0;
  HttpGet(server->metrics_port(), "/healthz", &code);  // over 127.0.0.1
  EXPECT_EQ(code, 200);
}

// Tried as a new user would: a 7680 x 4320 JPEG (33 Mpx, under the pixel limit) asking for
// FLOAT32 depth on its own grid would be a 132 MB answer, over the 64 MiB message limit; gRPC
// failed the whole stream and the good frames behind it were lost. Now it fails alone, before
// the network runs, saying what would fit; and what it says fits does.
TEST(Limits, AFrameWhoseAnswerCannotFitFailsAloneAndSaysWhatFits) {
  auto server = StartTestServer(TestServerOptions());
  ASSERT_NE(server, nullptr);
  auto stub = v1::DepthService::NewStub(Channel(server->port()));
  cv::Mat huge(4320, 7680, CV_8UC3);
  cv::randu(huge, 0, 255);
  cv::GaussianBlur(huge, huge, cv::Size(0, 0), 25);  // a JPEG of a few MB, not of noise
  std::vector<uint8_t> jpeg;
  ASSERT_TRUE(cv::imencode(".jpg", huge, jpeg));
  v1::DepthRequest big = GoodRequest(1, SyntheticImage(64, 48, 1), 4000);
  big.set_encoded(std::string(jpeg.begin(), jpeg.end()));
  auto frames_run = [&] { return server->metrics().batch_frames.snapshot().sum; };
  const double ran_before = frames_run();
  std::vector<v1::DepthRequest> reqs = {GoodRequest(0, SyntheticImage(320, 240, 0)), big,
                                        GoodRequest(2, SyntheticImage(320, 240, 2))};
  grpc::Status st;
  auto out = RunStream(stub.get(), reqs, &st);
  ASSERT_TRUE(st.ok()) << st.error_message();
  ASSERT_EQ(out.size(), 3u);
  EXPECT_EQ(Code(out[0]), 0) << out[0].status().message();
  EXPECT_EQ(Code(out[1]), grpc::RESOURCE_EXHAUSTED);
  const std::string why = out[1].status().message();
  EXPECT_NE(why.find("7680 x 4320 FLOAT32"), std::string::npos) << why;
  EXPECT_NE(why.find("FLOAT16 or UINT16_MM"), std::string::npos) << why;
  EXPECT_NE(why.find("ALIGNED"), std::string::npos) << why;
  EXPECT_EQ(Code(out[2]), 0) << "the stream goes on: " << out[2].status().message();
  EXPECT_EQ(frames_run(), ran_before + 2) << "the big frame must not run";
  // The two ways out it names: FLOAT16 on the original grid (66 MB, under 64 MiB), and ALIGNED.
  v1::DepthRequest half = big;
  half.set_depth_encoding(v1::FLOAT16);
  v1::DepthRequest aligned = big;
  aligned.set_output_frame(v1::ALIGNED);
  out = RunStream(stub.get(), {half, aligned}, &st);
  ASSERT_TRUE(st.ok()) << st.error_message();
  ASSERT_EQ(out.size(), 2u);
  EXPECT_EQ(Code(out[0]), 0) << out[0].status().message();
  EXPECT_EQ(out[0].depth().width(), 7680u);
  EXPECT_LE(out[0].ByteSizeLong(), static_cast<size_t>(kDefaultMaxMessageBytes));
  EXPECT_EQ(Code(out[1]), 0) << out[1].status().message();
  EXPECT_EQ(out[1].depth().width(), 564u);
  EXPECT_TRUE(WaitFor([&] { return NothingLeaked(*server); }, std::chrono::seconds(10)));
}

TEST(ServiceLifecycle, HealthGoesNotServingToServingAndNotServingAtShutdown) {
  using grpc::health::v1::HealthCheckResponse;
  server::ServerOptions o = TestServerOptions();
  o.max_batch_size = 12;  // a longer warm-up to observe
  auto started = server::DepthServer::Start(o);
  ASSERT_TRUE(started.ok()) << started.status();
  std::unique_ptr<server::DepthServer> server = std::move(*started);
  auto channel = Channel(server->port());
  grpc::Status st;
  EXPECT_EQ(Health(channel.get(), "", &st), HealthCheckResponse::NOT_SERVING);
  ASSERT_TRUE(st.ok()) << st.error_message();
  EXPECT_EQ(Health(channel.get(), server::kHealthServiceName, &st),
            HealthCheckResponse::NOT_SERVING);
  // Depth requests before SERVING are answered UNAVAILABLE at once.
  auto stub = v1::DepthService::NewStub(channel);
  auto early = RunStream(stub.get(), {GoodRequest(1, SyntheticImage(64, 48, 1))});
  ASSERT_EQ(early.size(), 1u);
  EXPECT_EQ(Code(early[0]), grpc::UNAVAILABLE) << early[0].status().message();
  int code = 0;
  HttpGet(server->metrics_port(), "/healthz", &code);
  EXPECT_EQ(code, 503);

  ASSERT_TRUE(server->WaitUntilServing(std::chrono::seconds(120)).ok());
  EXPECT_EQ(Health(channel.get(), "", &st), HealthCheckResponse::SERVING);
  EXPECT_EQ(Health(channel.get(), server::kHealthServiceName, &st), HealthCheckResponse::SERVING);
  HttpGet(server->metrics_port(), "/healthz", &code);
  EXPECT_EQ(code, 200);

  // Shut down while a stream has frames in flight: health turns NOT_SERVING first, in-flight
  // frames are answered, and nothing leaks.
  ClientContext ctx;
  const double before = server->metrics().frame_states_created.value();
  auto stream = stub->StreamDepth(&ctx);
  for (int i = 0; i < 4; ++i) ASSERT_TRUE(stream->Write(GoodRequest(i, SyntheticImage(640, 480, i))));
  // All four received (a frame still on the wire at shutdown is answered UNAVAILABLE, rightly).
  ASSERT_TRUE(WaitFor([&] { return server->metrics().frame_states_created.value() >= before + 4; },
                      std::chrono::seconds(10)));
  std::thread stopper([&] { server->Shutdown(); });
  bool saw_not_serving = false;
  WaitFor([&] {
    grpc::Status hs;
    auto s = Health(channel.get(), "", &hs);
    saw_not_serving = saw_not_serving || (hs.ok() && s == HealthCheckResponse::NOT_SERVING);
    return saw_not_serving || !hs.ok();
  }, std::chrono::seconds(10));
  int answered = 0;
  v1::DepthResponse r;
  while (stream->Read(&r)) answered += Code(r) == 0;
  stream->Finish();
  stopper.join();
  EXPECT_TRUE(saw_not_serving);
  EXPECT_EQ(answered, 4) << "frames in flight at shutdown are finished";
  EXPECT_TRUE(NothingLeaked(*server));
  // A new server on a new port serves a new stream.
  auto again = StartTestServer(TestServerOptions());
  ASSERT_NE(again, nullptr);
  auto stub2 = v1::DepthService::NewStub(Channel(again->port()));
  auto out = RunStream(stub2.get(), {GoodRequest(1, SyntheticImage(64, 48, 1))});
  ASSERT_EQ(out.size(), 1u);
  EXPECT_EQ(Code(out[0]), 0);
}

TEST(ServiceLifecycle, SigtermStopsTheServerProcessGracefullyWithExitZero) {
  const std::string dir = MakeTempDir("sigterm");
  const std::string log = dir + "/server.log";
  // Flags from a config file, with the same keys.
  WriteFileBytes(dir + "/server.toml", "random-weights = \"tiny\"\nmax-batch-size = 3\n");
  const std::string binary = BinaryDir() + "/sm4depth-server";
  const pid_t pid =
      SpawnLogging({binary, "--config", dir + "/server.toml", "--listen", "127.0.0.1:0"}, log);
  ASSERT_GT(pid, 0);
  ASSERT_TRUE(WaitFor([&] { return ReadFileBytes(log).find("SERVING") != std::string::npos; },
                      std::chrono::seconds(60)))
      << ReadFileBytes(log);
  ::kill(pid, SIGTERM);
  int status = 0;
  ASSERT_EQ(::waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 0);
  const std::string text = ReadFileBytes(log);
  EXPECT_NE(text.find("received SIGTERM"), std::string::npos) << text;
  EXPECT_NE(text.find("stopped"), std::string::npos) << text;
  EXPECT_NE(text.find("warming up batch sizes 1..3"), std::string::npos) << text;
}

TEST(ServiceLifecycle, SigtermDuringTheWarmUpStopsItWithExitZero) {
  // Batch sizes 1..64 of the tiny network take over a minute on two cores; the server used to
  // run them all before it heard SIGTERM (Kubernetes kills it after 30 s).
  const std::string dir = MakeTempDir("sigterm-warmup");
  const std::string log = dir + "/server.log";
  const std::string binary = BinaryDir() + "/sm4depth-server";
  const pid_t pid = SpawnLogging(
      {binary, "--random-weights", "tiny", "--max-batch-size", "64", "--listen", "127.0.0.1:0"},
      log);
  ASSERT_GT(pid, 0);
  ASSERT_TRUE(WaitFor([&] { return ReadFileBytes(log).find("warming up") != std::string::npos; },
                      std::chrono::seconds(60)))
      << ReadFileBytes(log);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  ::kill(pid, SIGTERM);
  int status = 0;
  const bool exited = WaitFor([&] { return ::waitpid(pid, &status, WNOHANG) == pid; },
                              std::chrono::seconds(30));
  if (!exited) {
    ::kill(pid, SIGKILL);
    ::waitpid(pid, &status, 0);
  }
  const std::string text = ReadFileBytes(log);
  ASSERT_TRUE(exited) << "still warming up 30 s after SIGTERM:\n" << text;
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 0) << text;
  EXPECT_NE(text.find("model loading stopped: warm-up stopped before batch size"),
            std::string::npos)
      << text;
  EXPECT_EQ(text.find("SERVING tiny"), std::string::npos) << text;
  EXPECT_EQ(text.find("error"), std::string::npos) << text;
  EXPECT_NE(text.find("stopped"), std::string::npos) << text;
}

TEST(ServiceLifecycle, ThreadsThatCannotStartAreOneLineNotAnAbort) {
#if defined(__SANITIZE_ADDRESS__)
  GTEST_SKIP() << "AddressSanitizer reserves terabytes of address space: no limit on it (ulimit "
                  "-v) can be set here; the Release build runs this";
#endif
  // Under a 4 GB address space (the server alone takes under 2), 1000 threads' stacks do not
  // fit: the server said "terminate called after throwing an instance of 'std::system_error'"
  // and aborted (a container's limit on processes does the same).
  std::string out;
  const int rc = RunCommand("ulimit -v 4000000 && " + BinaryDir() +
                                "/sm4depth-server --listen 127.0.0.1:0 --random-weights tiny "
                                "--preprocess-threads 1000",
                            &out);
  EXPECT_EQ(rc, 2) << out;
  EXPECT_EQ(out, "sm4depth-server: cannot start 1000 preprocessing threads: Resource temporarily "
                 "unavailable\n");
}

TEST(ServiceLifecycle, TheLargestQueueDelayAndGraceMeanWaitingNotNone) {
  // Both flags take any int64; in nanoseconds the largest overflowed to a negative delay: the
  // frame left at once, and the drain gave up at once and cancelled it.
  server::ServerOptions o = TestServerOptions();
  o.max_batch_size = 4;
  o.max_queue_delay_us = std::numeric_limits<int64_t>::max();
  o.shutdown_grace_ms = std::numeric_limits<int64_t>::max();
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  auto stub = v1::DepthService::NewStub(Channel(server->port()));
  grpc::ClientContext ctx;
  auto stream = stub->StreamDepth(&ctx);
  ASSERT_TRUE(stream->Write(GoodRequest(1, SyntheticImage(64, 48, 1))));
  stream->WritesDone();
  // One frame of a batch of four waits for three more...
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));
  EXPECT_EQ(server->metrics().frames_in_flight.value(), 1) << "the frame left without waiting";
  // ...until the drain sends the partial batch, and waits for it.
  std::thread stopper([&] { server->Shutdown(); });
  v1::DepthResponse r;
  ASSERT_TRUE(stream->Read(&r));
  EXPECT_EQ(Code(r), 0) << r.status().message();
  stopper.join();
  stream->Finish();
}

TEST(ServiceLifecycle, BadFlagsAndCheckpointsExitTwoWithOneLine) {
  // "tiny:abc": refused before listening (after it, with the listening line before it).
  for (const std::string args : {"--random-weights huge07", "--random-weights tiny:abc",
                                 "--checkpoint /etc/hostname",
                                 "--random-weights tiny --drop-policy sometimes",
                                 "--random-weights tiny --max-batch-size 0", "",
                                 "--random-weights tiny --precision fp16",
                                 "--random-weights tiny --precision fp8",
                                 "--random-weights tiny --cuda-graphs",
                                 "--random-weights tiny --threads 100000",
                                 "--random-weights tiny --preprocess-threads 100000",
                                 "--config /nonexistent.toml"}) {
    std::string out;
    int rc = RunCommand(BinaryDir() + "/sm4depth-server --listen 127.0.0.1:0 " + args, &out);
    EXPECT_EQ(rc, 2) << args << ": " << out;
    EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << args << ": " << out;
  }
  {
    // bf16 on a CPU without AVX512-BF16 or AMX: refused at start-up, saying why.
    std::string out;
    int rc = RunCommand("env SM4DEPTH_DISABLE_CPU_BF16=1 " + BinaryDir() +
                            "/sm4depth-server --listen 127.0.0.1:0 --random-weights tiny "
                            "--precision bf16",
                        &out);
    EXPECT_EQ(rc, 2) << out;
    EXPECT_NE(out.find("needs a CPU with AVX512-BF16 or AMX"), std::string::npos) << out;
    EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
  }
  {
    // A config key that is no flag names the key, and the flag it was probably meant to be.
    const std::string dir = MakeTempDir("bad-config");
    WriteFileBytes(dir + "/a.toml", "random-weights = \"tiny\"\nmax_batch_size = 3\n");
    WriteFileBytes(dir + "/b.toml", "[server]\nrandom-weights = \"tiny\"\n");
    std::string out;
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --listen 127.0.0.1:0 --config " + dir +
                             "/a.toml",
                         &out),
              2);
    EXPECT_EQ(out, "sm4depth-server: --config " + dir + "/a.toml: 'max_batch_size' is not a flag "
                   "(did you mean max-batch-size?); the keys are the flags without '--' "
                   "(max-batch-size = 4), no [sections]\n");
    out.clear();
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --listen 127.0.0.1:0 --config " + dir +
                             "/b.toml",
                         &out),
              2);
    EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
    EXPECT_NE(out.find("'[server]' is not a flag"), std::string::npos) << out;
    out.clear();
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --listen 127.0.0.1:0 --config " + dir +
                             "/absent.toml",
                         &out),
              2);
    EXPECT_EQ(out, "sm4depth-server: cannot read --config " + dir +
                       "/absent.toml: No such file or directory\n");
    out.clear();
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --listen 127.0.0.1:0 --config " + dir,
                         &out),
              2);
    EXPECT_EQ(out, "sm4depth-server: cannot read --config " + dir + ": Is a directory\n");
  }
  {
    // CLI11's own sentences, said plainly: a flag given twice, a value of the wrong type.
    std::string out;
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --random-weights tiny --listen "
                         "127.0.0.1:0 --listen 127.0.0.1:1",
                         &out),
              2);
    EXPECT_EQ(out, "sm4depth-server: --listen is given 2 times; give it once (see --help)\n");
    out.clear();
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --random-weights tiny --listen "
                         "127.0.0.1:0 --max-batch-size abc",
                         &out),
              2);
    EXPECT_EQ(out, "sm4depth-server: --max-batch-size: must be a whole number, got 'abc' (see "
                   "--help)\n");
    // Decimal only: "065" was octal 53 and served; "0x10" was 16; past 64 bits was INT64_MAX.
    // (Bounded: a server that took the value would serve until killed.)
    const std::string server = "timeout 60 " + BinaryDir() +
                               "/sm4depth-server --random-weights tiny --listen 127.0.0.1:0 ";
    out.clear();
    EXPECT_EQ(RunCommand(server + "--max-batch-size 065", &out), 2);
    EXPECT_EQ(out, "sm4depth-server: --max-batch-size must be in 1..64, got 65\n");
    out.clear();
    EXPECT_EQ(RunCommand(server + "--max-batch-size 0x10", &out), 2);
    EXPECT_EQ(out, "sm4depth-server: --max-batch-size: must be a whole number, got '0x10' (see "
                   "--help)\n");
    out.clear();
    EXPECT_EQ(RunCommand(server + "--max-batch-size 99999999999", &out), 2);
    EXPECT_EQ(out, "sm4depth-server: --max-batch-size: 99999999999 is out of range (see "
                   "--help)\n");
    out.clear();
    EXPECT_EQ(RunCommand(server + "--max-frame-pixels 99999999999999999999", &out), 2);
    EXPECT_EQ(out, "sm4depth-server: --max-frame-pixels: 99999999999999999999 is out of range "
                   "(see --help)\n");
  }
  for (const std::string metrics : {"127.0.0.1:50123", "0.0.0.0:50123", "localhost:50123"}) {
    // The same port twice: said before anything listens, not after gRPC has started.
    std::string out;
    EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --random-weights tiny --listen "
                         "127.0.0.1:50123 --metrics-listen " + metrics,
                         &out),
              2)
        << out;
    EXPECT_EQ(out, "sm4depth-server: --metrics-listen " + metrics +
                       " and --listen 127.0.0.1:50123 are the same port: give the metrics "
                       "another one\n");
  }
  for (const std::string listen : {"127.0.0.1:99999", "127.0.0.1", "[::1]:5x"}) {
    // gRPC itself would listen on 99999 - 65536 without a word.
    std::string out;
    int rc = RunCommand(BinaryDir() + "/sm4depth-server --random-weights tiny --listen " + listen,
                        &out);
    EXPECT_EQ(rc, 2) << listen << ": " << out;
    EXPECT_EQ(out, "sm4depth-server: --listen must be HOST:PORT with a port in 0..65535 (0: any "
                   "free port), got '" + listen + "'\n");
  }
  {
    // A port in use: exit 1 with the system's reason. With --log-format json every line is
    // JSON, gRPC's own error too (it wrote "E1217 13:11:42.07 ... chttp2_server.cc]"), and so
    // is the reason itself (it was the one plain line).
    const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in addr{};
    addr.sin_family = AF_INET;
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    socklen_t len = sizeof(addr);
    ASSERT_EQ(::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
    ASSERT_EQ(::listen(fd, 1), 0);
    ASSERT_EQ(::getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len), 0);
    const std::string listen = "127.0.0.1:" + std::to_string(ntohs(addr.sin_port));
    std::string out;
    int rc = RunCommand(BinaryDir() + "/sm4depth-server --random-weights tiny --log-format json "
                        "--listen " + listen,
                        &out);
    ::close(fd);
    EXPECT_EQ(rc, 1) << out;
    std::vector<std::string> lines = absl::StrSplit(out, '\n', absl::SkipEmpty());
    ASSERT_FALSE(lines.empty());
    auto last = nlohmann::json::parse(lines.back(), nullptr, /*allow_exceptions=*/false);
    ASSERT_TRUE(last.is_object()) << lines.back();
    EXPECT_EQ(last["level"], "critical") << lines.back();
    EXPECT_EQ(last["msg"], "cannot listen on " + listen + ": " + std::strerror(EADDRINUSE));
    bool grpc_line = false;
    for (const std::string& line : lines) {
      auto j = nlohmann::json::parse(line, nullptr, /*allow_exceptions=*/false);
      ASSERT_TRUE(j.is_object() && j["msg"].is_string()) << line;
      grpc_line = grpc_line || absl::StartsWith(j["msg"].get<std::string>(), "grpc: ");
    }
    EXPECT_TRUE(grpc_line) << out;
  }
  std::string help;
  EXPECT_EQ(RunCommand(BinaryDir() + "/sm4depth-server --help", &help), 0);
  for (const char* flag : {"--listen", "--checkpoint", "--random-weights", "--device",
                           "--max-batch-size", "--max-queue-delay-us", "--max-queue-frames",
                           "--max-inflight-per-stream", "--drop-policy", "--threads",
                           "--metrics-listen", "--max-frame-pixels", "--max-message-bytes",
                           "--reflection", "--log-format", "--config", "--cuda-graphs"}) {
    EXPECT_NE(help.find(flag), std::string::npos) << flag;
  }
}

}  // namespace
}  // namespace sm4depth
