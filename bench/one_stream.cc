// One stream against the network alone, in one process and in alternation: issue 12's target,
// a single stream's throughput >= 97 % of 1 / (network time per frame).
//   build/bin/bench_one_stream [--rounds 10] [--frames 12] [--precision bf16] [--window 2]
// Each round times, back to back on the same model:
//  - alone: `frames` forwards of the network by themselves (DepthModel::PredictInputs on
//    vtest.avi frames aligned once, beforehand), from the end of a first, untimed one;
//  - stream: `frames` + 1 of the same frames through one in-process session (the embedded
//    backend: the service's pipeline, decode and alignment overlapping the network, window
//    `window`), from the first answer to the last, so `frames` intervals of the steady state.
// share = alone seconds / stream seconds. Rounds of a few seconds each put the two sides in the
// same few seconds of this machine's drift (10-20 % within minutes), which separate processes
// (bench/one_stream_share.sh) cannot. Prints each round, then the median, min and max share;
// --json FILE also writes them.
// TRAP (measurement): the network alone runs on this thread and the stream's on the service's
// device thread; each has its OpenMP team, and the one idle sleeps (libgomp's spin ends in
// well under a millisecond), so neither takes the other's cores.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/videoio.hpp>

#include "CLI/CLI.hpp"
#include "absl/strings/str_format.h"
#include "nlohmann/json.hpp"
#include "sm4depth/client.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/embedded.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/model_input.h"

namespace {

using namespace sm4depth;
using Clock = std::chrono::steady_clock;

double Seconds(Clock::duration d) { return std::chrono::duration<double>(d).count(); }

int Fail(const std::string& what) {
  std::cerr << "bench_one_stream: " << what << "\n";
  return 1;
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : (v[n / 2 - 1] + v[n / 2]) / 2;
}

}  // namespace

int main(int argc, char** argv) {
  RetainFreedMemory();
  CLI::App app("one in-process stream against the network alone, alternated in one process");
  int rounds = 10, frames = 12, window = 2, threads = 0;
  std::string precision = "bf16", variant = "base07";
  std::string video = "/usr/share/doc/opencv-doc/examples/data/vtest.avi", json;
  double f = 700;
  app.add_option("--rounds", rounds)->check(CLI::Range(1, 1000));
  app.add_option("--frames", frames, "frames per side of a round")->check(CLI::Range(2, 10000));
  app.add_option("--window", window, "the stream's frames in flight")->check(CLI::Range(1, 64));
  app.add_option("--precision", precision)->check(CLI::IsMember({"fp32", "bf16"}));
  app.add_option("--random-weights", variant, "VARIANT[:SEED]");
  app.add_option("--threads", threads, "intra-op threads (0: one per core)");
  app.add_option("--video", video);
  app.add_option("--fx", f, "focal length in pixels of the video's frames");
  app.add_option("--json", json, "also write the figures here");
  CLI11_PARSE(app, argc, argv);

  cv::VideoCapture cap(video);
  std::vector<cv::Mat> images;
  for (cv::Mat m; static_cast<int>(images.size()) < 16 && cap.read(m);) images.push_back(m.clone());
  if (images.empty()) return Fail(video + ": no frames");

  ModelOptions mo;
  mo.precision = *ParsePrecision(precision);
  mo.threads = threads;
  auto created = DepthModel::CreateRandom(variant, mo);
  if (!created.ok()) return Fail(std::string(created.status().message()));
  std::shared_ptr<DepthModel> model = std::move(*created);
  const Intrinsics k(f, f);
  auto alignment = ComputeFovAlignment(images[0].cols, images[0].rows, k);
  if (!alignment.ok()) return Fail(std::string(alignment.status().message()));
  // The network alone runs on the same frames, aligned once (the stream aligns them itself).
  std::vector<InputBuffer> inputs;
  for (const cv::Mat& img : images) {
    inputs.push_back(model->inputs().Acquire());
    if (!AlignImageToInput(img, PixelOrder::kBgr, *alignment, inputs.back().data()).ok()) {
      return Fail("alignment failed");
    }
  }
  EmbeddedOptions eo;
  eo.model = mo;
  auto backend = CreateEmbeddedBackend(model, eo);
  if (!backend.ok()) return Fail(std::string(backend.status().message()));

  auto alone = [&]() -> double {
    (void)model->PredictInputs({inputs[0]});  // untimed: the forward before is the stream's
    const Clock::time_point t0 = Clock::now();
    for (int i = 0; i < frames; ++i) {
      auto r = model->PredictInputs({inputs[static_cast<size_t>(i) % inputs.size()]});
      if (!r.ok()) return -1;
    }
    return Seconds(Clock::now() - t0);
  };
  auto stream = [&]() -> double {
    SessionOptions so;
    so.window = window;
    std::vector<Clock::time_point> answered;
    bool failed = false;
    so.on_result = [&](DepthResult r) {
      answered.push_back(Clock::now());
      failed = failed || !r.ok();
    };
    auto session = (*backend)->OpenSession(so);
    if (!session.ok()) return -1;
    for (int i = 0; i <= frames; ++i) {
      DepthFrame frame;
      frame.image = images[static_cast<size_t>(i) % images.size()];
      frame.intrinsics = k;
      if (!(*session)->Send(frame).ok()) return -1;
    }
    if (!(*session)->Close().ok() || failed || static_cast<int>(answered.size()) != frames + 1) {
      return -1;
    }
    return Seconds(answered.back() - answered.front());
  };

  (void)stream();  // the heap grows to its steady size; not counted
  std::vector<double> shares;
  nlohmann::json rows = nlohmann::json::array();
  for (int r = 0; r < rounds; ++r) {
    const double a = alone(), s = stream();
    if (a <= 0 || s <= 0) return Fail("a forward or the stream failed");
    const double share = a / s;
    shares.push_back(share);
    rows.push_back({{"alone_s_per_frame", a / frames}, {"stream_s_per_frame", s / frames},
                    {"share", share}});
    std::cout << absl::StrFormat(
                     "round %d: network alone %.3f s/frame, one stream %.3f s/frame: share %.1f %%",
                     r + 1, a / frames, s / frames, 100 * share)
              << std::endl;
  }
  const double median = Median(shares);
  const double lo = *std::min_element(shares.begin(), shares.end());
  const double hi = *std::max_element(shares.begin(), shares.end());
  std::cout << absl::StrFormat(
      "one stream, %s, window %d, %d frames a side: median share %.1f %% of the network alone "
      "over %d rounds (min %.1f, max %.1f)\n",
      precision, window, frames, 100 * median, rounds, 100 * lo, 100 * hi);
  if (!json.empty()) {
    std::ofstream out(json);
    out << nlohmann::json{{"precision", precision}, {"window", window}, {"frames", frames},
                          {"rounds", rows}, {"median_share", median}, {"min_share", lo},
                          {"max_share", hi}}
               .dump(2)
        << "\n";
    if (!out) return Fail("cannot write " + json);
  }
  return 0;
}
