// One steady-state base07 forward under LibTorch's (legacy) profiler: operators by inclusive
// time, the top-level ones (called by our code, not by another operator) marked with '*'.
//   build/bin/profile_forward [fp32|bf16] [batch]
//   SM4DEPTH_PROFILE_SHAPES=1 ...   one row per operator and input shapes
//   SM4DEPTH_PROFILE_ROWS=N ...     the N longest rows (default 40)
//   SM4DEPTH_PROFILE_EACH=PREFIX    also every single call of the rows starting with PREFIX
// TRAP: this profiler distorts allocation-heavy operators; confirm with bench_forward.
#include <torch/csrc/autograd/profiler_legacy.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <map>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "sm4depth/depth_model.h"

int main(int argc, char** argv) {
  namespace prof = torch::autograd::profiler;
  sm4depth::ModelOptions options;
  auto precision = sm4depth::ParsePrecision(argc > 1 ? argv[1] : "fp32");
  if (!precision.ok()) {
    std::fprintf(stderr, "%s\n", std::string(precision.status().message()).c_str());
    return 2;
  }
  options.precision = *precision;
  const int batch = argc > 2 ? std::atoi(argv[2]) : 1;
  const char* spec = std::getenv("SM4DEPTH_BENCH_VARIANT");
  auto model = sm4depth::DepthModel::CreateRandom(spec ? spec : "base07:0", options);
  if (!model.ok()) {
    std::fprintf(stderr, "%s\n", std::string(model.status().message()).c_str());
    return 1;
  }
  cv::Mat image(sm4depth::kAlignedHeight, sm4depth::kAlignedWidth, CV_32FC3);
  cv::randu(image, 0.0f, 1.0f);
  std::vector<cv::Mat> images(batch, image);
  for (int i = 0; i < 2; ++i) (void)(*model)->Predict(images);
  const bool by_shape = std::getenv("SM4DEPTH_PROFILE_SHAPES") != nullptr;
  prof::enableProfilerLegacy(prof::ProfilerConfig(prof::ProfilerState::CPU, by_shape));
  (void)(*model)->Predict(images);
  auto lists = prof::disableProfilerLegacy();
  struct Row {
    double ms = 0;
    int calls = 0;
    bool top = false;
  };
  std::map<std::string, Row> rows;
  const char* each = std::getenv("SM4DEPTH_PROFILE_EACH");
  double total = 0;
  for (auto& list : lists) {
    std::vector<const prof::LegacyEvent*> stack;
    for (auto& e : list) {
      if (e.kind() == prof::EventKind::PushRange) {
        stack.push_back(&e);
      } else if (e.kind() == prof::EventKind::PopRange && !stack.empty()) {
        const prof::LegacyEvent* start = stack.back();
        stack.pop_back();
        std::string key = start->name();
        if (by_shape) {
          for (const auto& shape : start->shapes()) {
            key += " [";
            for (size_t d = 0; d < shape.size(); ++d) {
              key += (d ? "," : "") + std::to_string(shape[d]);
            }
            key += "]";
          }
        }
        Row& r = rows[key];
        const double ms = start->cpuElapsedUs(e) / 1000.0;
        if (each != nullptr && key.rfind(each, 0) == 0) {
          std::printf("  call %-60s %9.3f ms (depth %zu)\n", key.c_str(), ms, stack.size());
        }
        r.ms += ms;
        ++r.calls;
        if (stack.empty()) {
          r.top = true;
          total += ms;
        }
      }
    }
  }
  std::vector<std::pair<std::string, Row>> sorted(rows.begin(), rows.end());
  std::sort(sorted.begin(), sorted.end(),
            [](const auto& a, const auto& b) { return a.second.ms > b.second.ms; });
  std::printf("%s, batch %d: %.1f ms in top-level operators\n", argv[1] ? argv[1] : "fp32", batch,
              total);
  const char* rows_env = std::getenv("SM4DEPTH_PROFILE_ROWS");
  const size_t max_rows = rows_env && std::atoi(rows_env) > 0 ? std::atoi(rows_env) : 40;
  for (size_t i = 0; i < sorted.size() && i < max_rows; ++i) {
    std::printf("%c %-60s %9.1f ms %6d calls\n", sorted[i].second.top ? '*' : ' ',
                sorted[i].first.c_str(), sorted[i].second.ms, sorted[i].second.calls);
  }
  return 0;
}
