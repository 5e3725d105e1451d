// Measures stable video depth (docs/STABLE_VIDEO.md) on a static-camera video, in process:
// the same frames through one plain session and one stabilised session, then
//  - flicker F of each (video_stabilizer.h: median over static pixels of the frame-to-frame
//    relative depth change, averaged over frames) and their ratio;
//  - the smear on moving pixels (image change over 10 grey levels): median |S - R| / R;
//  - the network's time per frame in each run (median of the frames' inference time);
//  - the stabiliser's resets.
// Prints one JSON object. With the authors' best_ckpt:
//   bench_stable_video --checkpoint best_ckpt --video clip.mp4 --fx 1000 --fy 1000
#include <algorithm>
#include <iostream>
#include <string>
#include <vector>

#include <opencv2/videoio.hpp>

#include "CLI/CLI.hpp"
#include "absl/strings/str_cat.h"
#include "nlohmann/json.hpp"
#include "sm4depth/client.h"
#include "sm4depth/embedded.h"
#include "sm4depth/video_stabilizer.h"

namespace {

using namespace sm4depth;

struct Run {
  std::vector<cv::Mat> depths;
  std::vector<double> inference_ms;
  std::vector<std::string> resets;  // "frame: reason"
};

absl::StatusOr<Run> RunSession(DepthBackend& backend, const std::vector<cv::Mat>& frames,
                               const Intrinsics& k, std::optional<StabilizerOptions> stabilize) {
  SessionOptions so;
  so.window = 4;
  so.request.stabilize = stabilize;
  std::vector<DepthResult> results;  // filled on the session's delivery thread, in order
  so.on_result = [&results](DepthResult r) { results.push_back(std::move(r)); };
  auto session = backend.OpenSession(so);
  if (!session.ok()) return session.status();
  Run run;
  for (size_t i = 0; i < frames.size(); ++i) {
    DepthFrame f;
    f.image = frames[i];
    f.intrinsics = k;
    f.timestamp_us = static_cast<int64_t>(i) * 100000;  // 10 fps
    auto sent = (*session)->Send(f);
    if (!sent.ok()) return sent.status();
  }
  if (absl::Status st = (*session)->Close(); !st.ok()) return st;  // every callback returned
  for (const DepthResult& r : results) {
    if (!r.ok()) return r.status;
    run.depths.push_back(r.depth);
    run.inference_ms.push_back(r.timings.inference_ms);
    if (r.stabilization && r.stabilization->reset) {
      run.resets.push_back(absl::StrCat(r.sequence, ": ", r.stabilization->reset_reason));
    }
  }
  return run;
}

double Median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
  return v[v.size() / 2];
}

int Fail(const std::string& message) {
  std::cerr << "bench_stable_video: " << message << "\n";
  return 1;
}

}  // namespace

int main(int argc, char** argv) {
  RetainFreedMemory();
  CLI::App app("stable video depth: flicker, smear and network time, plain vs stabilised");
  std::string video, checkpoint, random_weights, parts = "both";
  double fx = 0, fy = 0, half_life = StabilizerOptions().half_life_frames,
         blend = StabilizerOptions().blend;
  int frames = 100, threads = 0;
  app.add_option("--video", video, "a static-camera video")->required();
  auto* c = app.add_option("--checkpoint", checkpoint, "weights (best_ckpt)");
  app.add_option("--random-weights", random_weights, "VARIANT[:SEED] instead")->excludes(c);
  app.add_option("--fx", fx, "focal length in pixels of the frames")->required();
  app.add_option("--fy", fy, "(default: fx)");
  app.add_option("--frames", frames, "frames from the start")->check(CLI::Range(2, 100000));
  app.add_option("--stabilize", parts)->check(CLI::IsMember({"both", "scale", "pixels"}));
  app.add_option("--half-life", half_life)->check(CLI::Range(0.01, 1e6));
  app.add_option("--blend", blend)->check(CLI::Range(0.0, 0.999));
  app.add_option("--threads", threads, "intra-op threads (0: one per core)");
  CLI11_PARSE(app, argc, argv);
  if (checkpoint.empty() == random_weights.empty()) {
    return Fail("give exactly one of --checkpoint and --random-weights");
  }

  cv::VideoCapture cap(video);
  if (!cap.isOpened()) return Fail(video + ": cannot open it");
  std::vector<cv::Mat> images;
  for (cv::Mat m; static_cast<int>(images.size()) < frames && cap.read(m);) images.push_back(m.clone());
  if (images.size() < 2) return Fail(video + ": fewer than 2 frames");

  EmbeddedOptions eo;
  eo.checkpoint = checkpoint;
  eo.random_weights = random_weights;
  eo.model.threads = threads;
  auto backend = CreateEmbeddedBackend(eo);
  if (!backend.ok()) return Fail(std::string(backend.status().message()));
  Intrinsics k;
  k.fx = fx;
  k.fy = fy > 0 ? fy : fx;
  StabilizerOptions so;
  so.scale = parts != "pixels";
  so.pixels = parts != "scale";
  so.half_life_frames = half_life;
  so.blend = blend;
  auto raw = RunSession(**backend, images, k, std::nullopt);
  if (!raw.ok()) return Fail(std::string(raw.status().message()));
  auto stable = RunSession(**backend, images, k, so);
  if (!stable.ok()) return Fail(std::string(stable.status().message()));

  const double f_raw = Flicker(images, raw->depths);
  const double f_stable = Flicker(images, stable->depths);
  nlohmann::json out = {
      {"video", video},
      {"frames", images.size()},
      {"weights", checkpoint.empty() ? "random:" + random_weights : checkpoint},
      {"stabilize", parts},
      {"half_life_frames", half_life},
      {"blend", blend},
      {"flicker_raw", f_raw},
      {"flicker_stabilized", f_stable},
      {"flicker_ratio", f_raw > 0 ? f_stable / f_raw : 0.0},
      {"moving_pixel_change", MovingPixelChange(images, raw->depths, stable->depths)},
      {"inference_ms_raw", Median(raw->inference_ms)},
      {"inference_ms_stabilized", Median(stable->inference_ms)},
      {"resets", stable->resets}};
  std::cout << out.dump() << "\n";
  return 0;
}
