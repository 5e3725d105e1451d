// The base07 forward at 424 x 564 on the CPU, random weights built in memory, all cores.
//   build/bin/bench_forward --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
// One network pass per repetition; reports the median, min and max of seconds per frame
// (batch 1 and 2, fp32 and bf16) as "s_per_frame". SM4DEPTH_BENCH_VARIANT picks another
// variant (e.g. tiny); --benchmark_filter='bf16:1' runs bf16 alone.
#include <benchmark/benchmark.h>

#include <algorithm>
#include <cstdlib>
#include <iostream>
#include <map>
#include <memory>
#include <string>

#include <opencv2/core.hpp>

#include "sm4depth/depth_model.h"

namespace {

// One model per precision, built on first use (both share the process's heap settings).
sm4depth::DepthModel* Model(sm4depth::Precision precision) {
  static std::map<sm4depth::Precision, std::unique_ptr<sm4depth::DepthModel>> models;
  auto& model = models[precision];
  if (!model) {
    const char* spec = std::getenv("SM4DEPTH_BENCH_VARIANT");
    sm4depth::ModelOptions options;
    options.precision = precision;
    auto m = sm4depth::DepthModel::CreateRandom(spec ? spec : "base07:0", options);
    if (!m.ok()) {
      std::cerr << m.status() << "\n";
      std::exit(1);
    }
    model = std::move(*m);
  }
  return model.get();
}

void BM_Forward(benchmark::State& state) {
  const int batch = static_cast<int>(state.range(0));
  const bool bf16 = state.range(1) != 0;
  if (bf16 && !sm4depth::CpuSupportsBf16()) {
    state.SkipWithError("this CPU has neither AVX512-BF16 nor AMX");
    return;
  }
  sm4depth::DepthModel* model =
      Model(bf16 ? sm4depth::Precision::kBFloat16 : sm4depth::Precision::kFloat32);
  cv::Mat image(sm4depth::kAlignedHeight, sm4depth::kAlignedWidth, CV_32FC3);
  cv::randu(image, 0.0f, 1.0f);
  std::vector<cv::Mat> batch_images(batch, image);
  // The first runs grow the heap (page faults cost milliseconds per MiB on these machines):
  // not the steady state a service runs in.
  for (int i = 0; i < 2; ++i) {
    auto warm = model->Predict(batch_images);
    if (!warm.ok()) state.SkipWithError(std::string(warm.status().message()).c_str());
  }
  for (auto _ : state) {
    auto r = model->Predict(batch_images);
    benchmark::DoNotOptimize(r);
  }
  state.counters["s_per_frame"] = benchmark::Counter(
      static_cast<double>(batch), benchmark::Counter::kIsIterationInvariantRate |
                                      benchmark::Counter::kInvert);
  state.counters["threads"] = model->info().threads;
}
BENCHMARK(BM_Forward)
    ->ArgNames({"batch", "bf16"})
    ->Args({1, 0})
    ->Args({2, 0})
    ->Args({1, 1})
    ->Args({2, 1})
    ->Unit(benchmark::kSecond)
    ->UseRealTime()
    ->Iterations(1)
    ->ComputeStatistics("min",
                        [](const std::vector<double>& v) {
                          return *std::min_element(v.begin(), v.end());
                        })
    ->ComputeStatistics("max", [](const std::vector<double>& v) {
      return *std::max_element(v.begin(), v.end());
    });

}  // namespace

BENCHMARK_MAIN();
