// The base07 forward at 424 x 564, random weights built in memory, all cores.
//   build/bin/bench_forward --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
// One network pass per repetition; reports the median, min and max of seconds per frame as
// "s_per_frame", for batch 1 and 2 in fp32 and (on CPUs with AVX512-BF16 or AMX) bf16.
// --benchmark_filter='bf16' runs bf16 alone. The environment picks other cases:
//   SM4DEPTH_BENCH_VARIANT     another variant or seed (e.g. tiny, base07:3)
//   SM4DEPTH_BENCH_DEVICE      cpu (default), cuda, cuda:N
//   SM4DEPTH_BENCH_BATCHES     batch sizes, e.g. 1,4,8,16 (default 1,2)
//   SM4DEPTH_BENCH_PRECISIONS  e.g. fp32,fp16,bf16 (default fp32,bf16)
//   SM4DEPTH_BENCH_IMAGE       an image file to align (fx = fy = 700) and run instead of noise
//   SM4DEPTH_BENCH_CUDA_GRAPHS eager,graphs: CUDA only, each case also with CUDA graphs
//                              (ModelOptions::cuda_graphs; default eager)
#include <benchmark/benchmark.h>

#include <algorithm>
#include <cstdlib>
#include <iostream>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include <opencv2/core.hpp>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/image_decode.h"

namespace {

std::string Env(const char* name, const char* fallback) {
  const char* v = std::getenv(name);
  return v && *v ? v : fallback;
}

// One model per precision and graph mode, built on first use (they share the process's heap
// settings).
sm4depth::DepthModel* Model(sm4depth::Precision precision, bool graphs) {
  static std::map<std::pair<sm4depth::Precision, bool>, std::unique_ptr<sm4depth::DepthModel>>
      models;
  auto& model = models[{precision, graphs}];
  if (!model) {
    sm4depth::ModelOptions options;
    options.device = Env("SM4DEPTH_BENCH_DEVICE", "cpu");
    options.precision = precision;
    options.cuda_graphs = graphs;
    auto m = sm4depth::DepthModel::CreateRandom(Env("SM4DEPTH_BENCH_VARIANT", "base07:0"), options);
    if (!m.ok()) {
      std::cerr << m.status() << "\n";
      std::exit(1);
    }
    model = std::move(*m);
  }
  return model.get();
}

void Forward(benchmark::State& state, sm4depth::Precision precision, int batch, bool graphs) {
  sm4depth::DepthModel* model = Model(precision, graphs);
  cv::Mat image(sm4depth::kAlignedHeight, sm4depth::kAlignedWidth, CV_32FC3);
  cv::randu(image, 0.0f, 1.0f);
  if (const std::string path = Env("SM4DEPTH_BENCH_IMAGE", ""); !path.empty()) {
    auto raw = sm4depth::ReadImageFile(path, sm4depth::kDefaultMaxFramePixels);
    auto alignment = raw.ok() ? sm4depth::ComputeFovAlignment(raw->cols, raw->rows, {700, 700})
                              : absl::StatusOr<sm4depth::FovAlignment>(raw.status());
    auto aligned = alignment.ok()
                       ? sm4depth::AlignImage(*raw, sm4depth::PixelOrder::kBgr, *alignment)
                       : absl::StatusOr<cv::Mat>(alignment.status());
    if (!aligned.ok()) {
      state.SkipWithError(std::string(aligned.status().message()).c_str());
      return;
    }
    image = *aligned;
  }
  std::vector<cv::Mat> batch_images(batch, image);
  // The first runs grow the heap (page faults cost milliseconds per MiB on these machines):
  // not the steady state a service runs in.
  for (int i = 0; i < 2; ++i) {
    auto warm = model->Predict(batch_images);
    if (!warm.ok()) state.SkipWithError(std::string(warm.status().message()).c_str());
  }
  for (auto _ : state) {
    auto r = model->Predict(batch_images);  // copies the depth back: synchronous on CUDA too
    benchmark::DoNotOptimize(r);
  }
  state.counters["s_per_frame"] = benchmark::Counter(
      static_cast<double>(batch), benchmark::Counter::kIsIterationInvariantRate |
                                      benchmark::Counter::kInvert);
  state.counters["threads"] = model->info().threads;
  if (graphs) state.counters["cuda_graphs"] = model->captured_cuda_graphs();
}

}  // namespace

int main(int argc, char** argv) {
  const bool cpu = Env("SM4DEPTH_BENCH_DEVICE", "cpu") == "cpu";
  std::vector<int> batches;
  for (absl::string_view b : absl::StrSplit(Env("SM4DEPTH_BENCH_BATCHES", "1,2"), ',')) {
    int n = 0;
    if (!absl::SimpleAtoi(b, &n) || n < 1) {
      std::cerr << "SM4DEPTH_BENCH_BATCHES: bad batch size '" << b << "'\n";
      return 2;
    }
    batches.push_back(n);
  }
  std::vector<bool> graph_modes;
  for (absl::string_view m : absl::StrSplit(Env("SM4DEPTH_BENCH_CUDA_GRAPHS", "eager"), ',')) {
    if (m != "eager" && m != "graphs") {
      std::cerr << "SM4DEPTH_BENCH_CUDA_GRAPHS: eager or graphs, not '" << m << "'\n";
      return 2;
    }
    if (m == "graphs" && cpu) {
      std::cerr << "SM4DEPTH_BENCH_CUDA_GRAPHS: graphs need SM4DEPTH_BENCH_DEVICE=cuda\n";
      return 2;
    }
    graph_modes.push_back(m == "graphs");
  }
  for (absl::string_view name :
       absl::StrSplit(Env("SM4DEPTH_BENCH_PRECISIONS", "fp32,bf16"), ',')) {
    auto precision = sm4depth::ParsePrecision(name);
    if (!precision.ok()) {
      std::cerr << "SM4DEPTH_BENCH_PRECISIONS: " << precision.status().message() << "\n";
      return 2;
    }
    if (cpu && *precision == sm4depth::Precision::kBFloat16 && !sm4depth::CpuSupportsBf16()) {
      std::cerr << "bench_forward: this CPU has neither AVX512-BF16 nor AMX: bf16 left out\n";
      continue;
    }
    for (bool graphs : graph_modes) for (int batch : batches) {
      auto* b = benchmark::RegisterBenchmark(
          absl::StrCat("BM_Forward/", name, graphs ? "/graphs" : "", "/batch:", batch).c_str(),
          [p = *precision, batch, graphs](benchmark::State& s) { Forward(s, p, batch, graphs); });
      b->Unit(benchmark::kSecond)
          ->UseRealTime()
          ->Iterations(1)
          ->ComputeStatistics("min",
                              [](const std::vector<double>& v) {
                                return *std::min_element(v.begin(), v.end());
                              })
          ->ComputeStatistics("max", [](const std::vector<double>& v) {
            return *std::max_element(v.begin(), v.end());
          });
    }
  }
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
