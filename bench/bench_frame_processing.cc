// The work around the network for one frame, as the service does it: decode-free preparation
// of a raw frame (validation and FOV alignment into the network's input) and the answer
// (mapping the depth back to the original grid and encoding it as FLOAT16).
//   build/bin/bench_frame_processing --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
// BM_PrepareEncoded: the same frame sent as JPEG (decoding included). BM_Stabilise: what a
// stabilised stream adds per frame (vtest's frame).
// Cases: opencv-doc's aloe at fx = 3740 (a narrow field of view: the window is padded far past
// the image), a 1920 x 1080 frame at fx = 1000, and vtest.avi's 768 x 576 at fx = 700.
#include <benchmark/benchmark.h>

#include <cstring>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "frame_processing.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/video_stabilizer.h"

namespace {

using sm4depth::server::FillDepthResponse;
using sm4depth::server::PrepareFrame;

struct Case {
  const char* name;
  int width, height;
  double f;
};
constexpr Case kCases[] = {{"aloe_fx3740", 1282, 1110, 3740},
                           {"fhd_fx1000", 1920, 1080, 1000},
                           {"vtest_fx700", 768, 576, 700}};

cv::Mat Image(const Case& c) {
  if (std::strcmp(c.name, "aloe_fx3740") == 0) {
    cv::Mat aloe = cv::imread("/usr/share/doc/opencv-doc/examples/data/aloeL.jpg");
    if (aloe.size() == cv::Size(c.width, c.height)) return aloe;
  }
  cv::Mat m(c.height, c.width, CV_8UC3);
  cv::randu(m, 0, 255);
  return m;
}

sm4depth::InputPool& Inputs() {
  static sm4depth::InputPool pool(sm4depth::kAlignedWidth, sm4depth::kAlignedHeight);
  return pool;
}

sm4depth::v1::DepthRequest Request(const Case& c) {
  cv::Mat img = Image(c);
  sm4depth::v1::DepthRequest r;
  auto* raw = r.mutable_raw();
  raw->set_width(img.cols);
  raw->set_height(img.rows);
  raw->set_format(sm4depth::v1::BGR8);
  raw->set_data(std::string(reinterpret_cast<const char*>(img.data), img.total() * 3));
  r.mutable_intrinsics()->set_fx(c.f);
  r.mutable_intrinsics()->set_fy(c.f);
  r.set_depth_encoding(sm4depth::v1::FLOAT16);
  return r;
}

void BM_Prepare(benchmark::State& state) {
  const Case& c = kCases[state.range(0)];
  const sm4depth::v1::DepthRequest request = Request(c);
  for (auto _ : state) {
    auto p = PrepareFrame(request, sm4depth::kDefaultMaxFramePixels, Inputs());
    benchmark::DoNotOptimize(p);
  }
  state.SetLabel(c.name);
}

// The same, for the frame sent as its JPEG file (decoding included).
void BM_PrepareEncoded(benchmark::State& state) {
  const Case& c = kCases[state.range(0)];
  sm4depth::v1::DepthRequest request = Request(c);
  std::vector<uchar> jpeg;
  cv::Mat img(static_cast<int>(request.raw().height()), static_cast<int>(request.raw().width()),
              CV_8UC3, const_cast<char*>(request.raw().data().data()));
  cv::imencode(".jpg", img, jpeg);
  request.set_encoded(std::string(jpeg.begin(), jpeg.end()));
  for (auto _ : state) {
    auto p = PrepareFrame(request, sm4depth::kDefaultMaxFramePixels, Inputs());
    benchmark::DoNotOptimize(p);
  }
  state.SetLabel(c.name);
}

void BM_Answer(benchmark::State& state) {
  const Case& c = kCases[state.range(0)];
  const sm4depth::v1::DepthRequest request = Request(c);
  auto prepared = PrepareFrame(request, sm4depth::kDefaultMaxFramePixels, Inputs());
  sm4depth::DepthPrediction p;
  p.depth = cv::Mat(sm4depth::kAlignedHeight, sm4depth::kAlignedWidth, CV_32F);
  cv::randu(p.depth, 0.5f, 80.0f);
  p.range_domain_probabilities = {0.25f, 0.25f, 0.25f, 0.25f};
  const std::vector<double> bounds = {8, 24, 48, 80};
  for (auto _ : state) {
    sm4depth::v1::DepthResponse response;
    FillDepthResponse(p, *prepared, request, bounds, &response);
    benchmark::DoNotOptimize(response);
  }
  state.SetLabel(c.name);
}

// A stabilised stream's work beside the network, per frame, at the input size (DepthModel::
// PredictInputs does it between the encoder and the decoder and after the decoder): the grey
// of the input into a reused buffer, the centres, and the depth filtered in place (a static
// scene: the filter runs on every pixel). Its preparation is BM_Prepare's.
void BM_Stabilise(benchmark::State& state) {
  const Case& c = kCases[2];
  auto prepared = PrepareFrame(Request(c), sm4depth::kDefaultMaxFramePixels, Inputs());
  const int h = sm4depth::kAlignedHeight, w = sm4depth::kAlignedWidth;
  cv::Mat network_depth(h, w, CV_32F), depth;
  cv::randu(network_depth, 2.0f, 3.0f);
  std::vector<float> centers(64);
  for (size_t i = 0; i < centers.size(); ++i) centers[i] = 0.5f + 0.3f * static_cast<float>(i);
  const std::vector<float> domains = {0.7f, 0.2f, 0.07f, 0.03f};
  sm4depth::VideoStabilizer stabilizer{sm4depth::StabilizerOptions{}};
  for (auto _ : state) {
    state.PauseTiming();
    network_depth.copyTo(depth);  // the network's output, which the filter writes into
    state.ResumeTiming();
    sm4depth::StabilizerReport report;
    cv::Mat grey = stabilizer.GreyBuffer(h, w);
    sm4depth::GreyFromInput(prepared->input.data(), h, w, &grey);
    benchmark::DoNotOptimize(stabilizer.StabilizeCentersOnGrey(centers, domains, grey, 0, &report));
    stabilizer.FilterDepth(depth, &report);
    benchmark::DoNotOptimize(depth.data);
  }
  state.SetLabel(c.name);
}

BENCHMARK(BM_Prepare)->DenseRange(0, 2)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_PrepareEncoded)->DenseRange(0, 2)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_Answer)->DenseRange(0, 2)->Unit(benchmark::kMillisecond)->UseRealTime();
BENCHMARK(BM_Stabilise)->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace

BENCHMARK_MAIN();
