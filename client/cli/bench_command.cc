#include "bench_command.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <iostream>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "backend_flags.h"
#include "exit_codes.h"
#include "flag_checks.h"
#include "frame_source.h"
#include "interrupt.h"
#include "json_output.h"
#include "sm4depth/atomic_file.h"
#include "sm4depth/client.h"

namespace sm4depth::cli {
namespace {

using Clock = std::chrono::steady_clock;

constexpr char kDefaultVideo[] = "/usr/share/doc/opencv-doc/examples/data/vtest.avi";

struct BenchFlags {
  std::string video = kDefaultVideo;
  double fx = 700, fy = 700;
  int streams = 1;
  double fps = 0;  // per stream; 0: as fast as the window allows (--max)
  bool max = false;
  double seconds = 10;
  int max_windows = 10;
  double stability_percent = 10;
  int frames = 16;
  std::string json;
  BackendFlags backend;
};

// One answered frame, as the measurement needs it.
struct Completion {
  Clock::time_point at;
  int stream = 0;
  bool ok = false;
  DepthTimings timings;
};

class Recorder {
 public:
  void Add(Completion c) {
    std::lock_guard<std::mutex> lock(mu_);
    all_.push_back(std::move(c));
  }
  // Completions in [from, to).
  std::vector<Completion> Between(Clock::time_point from, Clock::time_point to) {
    std::lock_guard<std::mutex> lock(mu_);
    std::vector<Completion> out;
    for (const Completion& c : all_) {
      if (c.at >= from && c.at < to) out.push_back(c);
    }
    return out;
  }
  std::vector<Completion> All() {
    std::lock_guard<std::mutex> lock(mu_);
    return all_;
  }
  bool AnyAtOrAfter(Clock::time_point t) {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto it = all_.rbegin(); it != all_.rend(); ++it) {
      if (it->at >= t) return true;
    }
    return false;
  }
  double MaxInferenceMs() {
    std::lock_guard<std::mutex> lock(mu_);
    double m = 0;
    for (const Completion& c : all_) m = std::max(m, c.timings.inference_ms);
    return m;
  }
  std::string FirstError() {
    std::lock_guard<std::mutex> lock(mu_);
    return first_error_;
  }
  void NoteError(const std::string& e) {
    std::lock_guard<std::mutex> lock(mu_);
    if (first_error_.empty()) first_error_ = e;
  }

 private:
  std::mutex mu_;
  std::vector<Completion> all_;
  std::string first_error_;
};

struct WindowStats {
  Clock::time_point from, to;
  double seconds = 0;
  int64_t frames = 0, errors = 0;
  double throughput = 0;  // answered frames per second, all streams
  std::vector<double> per_stream;
  double p50 = 0, p90 = 0, p99 = 0, mean_latency = 0;  // round trip, ms
  double queue = 0, preprocess = 0, inference = 0, postprocess = 0, server = 0;  // means, ms
  double batch = 0;
  double device_busy = 0;  // share of the time the network ran (from the frames' own timings)
  double network_fps = 0;  // frames per second while the network runs
};

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  // Nearest rank, as perf_analyzer reports them.
  size_t rank = static_cast<size_t>(std::ceil(p / 100.0 * v.size()));
  return v[std::clamp<size_t>(rank, 1, v.size()) - 1];
}

// The share of [from, to) in which the network ran: the union of the batches' runs, each placed
// from its frames' own timings as ending when the frame's postprocessing began (its answer's
// arrival less the postprocessing: the answer's way back, a few ms, is not known apart from
// the time the frame waited before the server read it) and lasting its inference. TRAP: it was the sum of inference / batch of the frames answered in the window, so
// a batch that ran mostly before the window and was answered in it counted whole: a window could
// read over 100 % busy, and one whose last batch was answered after it read too little.
double NetworkBusy(const std::vector<Completion>& runs, Clock::time_point from,
                   Clock::time_point to) {
  using Ms = std::chrono::duration<double, std::milli>;
  std::vector<std::pair<double, double>> spans;  // ms after `from`
  const double length = Ms(to - from).count();
  for (const Completion& c : runs) {
    if (!c.ok || c.timings.inference_ms <= 0) continue;
    const DepthTimings& t = c.timings;
    const double end = Ms(c.at - from).count() - t.postprocess_ms;
    const double begin = end - t.inference_ms;
    if (end <= 0 || begin >= length) continue;
    spans.emplace_back(std::max(0.0, begin), std::min(length, end));
  }
  std::sort(spans.begin(), spans.end());
  double busy = 0, reach = 0;
  for (const auto& [b, e] : spans) {
    const double start = std::max(b, reach);
    if (e > start) busy += e - start;
    reach = std::max(reach, e);
  }
  return length > 0 ? busy / length : 0;
}

// runs: the answers whose network runs may overlap [from, to), those answered after it
// included (all of them, once the run is over).
WindowStats Summarize(const std::vector<Completion>& done, Clock::time_point from,
                      Clock::time_point to, int streams, const std::vector<Completion>& runs) {
  WindowStats w;
  const double seconds = std::chrono::duration<double>(to - from).count();
  w.from = from;
  w.to = to;
  w.seconds = seconds;
  w.per_stream.assign(streams, 0.0);
  std::vector<double> latencies;
  double device_ms = 0;
  for (const Completion& c : done) {
    if (!c.ok) {
      ++w.errors;
      continue;
    }
    ++w.frames;
    w.per_stream[c.stream] += 1;
    latencies.push_back(c.timings.round_trip_ms);
    w.queue += c.timings.queue_ms;
    w.preprocess += c.timings.preprocess_ms;
    w.inference += c.timings.inference_ms;
    w.postprocess += c.timings.postprocess_ms;
    w.server += c.timings.server_ms;
    w.batch += c.timings.batch_size;
    // A batch's run is shared by its frames: each carries 1 / batch of it.
    if (c.timings.batch_size > 0) device_ms += c.timings.inference_ms / c.timings.batch_size;
  }
  if (w.frames > 0) {
    const double n = static_cast<double>(w.frames);
    for (double* m : {&w.queue, &w.preprocess, &w.inference, &w.postprocess, &w.server, &w.batch}) {
      *m /= n;
    }
    double sum = 0;
    for (double l : latencies) sum += l;
    w.mean_latency = sum / n;
  }
  w.p50 = Percentile(latencies, 50);
  w.p90 = Percentile(latencies, 90);
  w.p99 = Percentile(latencies, 99);
  w.throughput = w.frames / seconds;
  for (double& s : w.per_stream) s /= seconds;
  w.device_busy = NetworkBusy(runs, from, to);
  w.network_fps = device_ms > 0 ? w.frames / (device_ms / 1000.0) : 0;
  return w;
}

// perf_analyzer's rule: the last three windows agree (throughput and p50 latency each within
// the stability band of their mean).
bool Stable(const std::vector<WindowStats>& w, double percent) {
  if (w.size() < 3) return false;
  auto within = [&](auto get) {
    double mean = 0;
    for (size_t i = w.size() - 3; i < w.size(); ++i) mean += get(w[i]) / 3.0;
    if (mean <= 0) return false;
    for (size_t i = w.size() - 3; i < w.size(); ++i) {
      if (std::abs(get(w[i]) - mean) > percent / 100.0 * mean) return false;
    }
    return true;
  };
  return within([](const WindowStats& s) { return s.throughput; }) &&
         within([](const WindowStats& s) { return s.p50; });
}

Json ToJson(const WindowStats& w) {
  Json j;
  j["seconds"] = w.seconds;
  j["frames"] = w.frames;
  j["errors"] = w.errors;
  j["throughput_fps"] = w.throughput;
  j["per_stream_fps"] = w.per_stream;
  const auto [lo, hi] = std::minmax_element(w.per_stream.begin(), w.per_stream.end());
  j["slowest_over_fastest"] = *hi > 0 ? *lo / *hi : 0.0;
  Json lat;
  lat["p50"] = w.p50;
  lat["p90"] = w.p90;
  lat["p99"] = w.p99;
  lat["mean"] = w.mean_latency;
  j["latency_ms"] = std::move(lat);
  Json server;
  server["queue"] = w.queue;
  server["preprocess"] = w.preprocess;
  server["inference"] = w.inference;
  server["postprocess"] = w.postprocess;
  server["total"] = w.server;
  j["server_ms"] = std::move(server);
  j["mean_batch_size"] = w.batch;
  j["network_busy"] = w.device_busy;
  j["network_fps"] = w.network_fps;
  return j;
}

void PrintReport(const WindowStats& w, std::ostream& os) {
  const auto [lo, hi] = std::minmax_element(w.per_stream.begin(), w.per_stream.end());
  std::vector<std::string> per;
  for (double s : w.per_stream) per.push_back(absl::StrFormat("%.3f", s));
  os << absl::StrFormat("throughput  %.3f frames/s (per stream %s; slowest/fastest %.3f)\n",
                        w.throughput, absl::StrJoin(per, " "), *hi > 0 ? *lo / *hi : 0.0);
  os << absl::StrFormat("latency     p50 %.1f ms, p90 %.1f ms, p99 %.1f ms (round trip)\n", w.p50,
                        w.p90, w.p99);
  os << absl::StrFormat(
      "server      queue %.1f ms, preprocess %.1f ms, inference %.1f ms (batch %.2f), "
      "postprocess %.1f ms\n",
      w.queue, w.preprocess, w.inference, w.batch, w.postprocess);
  os << absl::StrFormat(
      "network     busy %.1f %% of the time; %.3f frames/s while it runs\n", 100 * w.device_busy,
      w.network_fps);
  if (w.errors > 0) os << "errors      " << w.errors << " frames answered with an error\n";
}

int RunBench(const BenchFlags& f) {
  if (absl::Status st = f.backend.Validate(); !st.ok()) return Fail(st);
  if (f.fps > 0 && f.max) {
    return Fail(absl::InvalidArgumentError("--fps and --max exclude each other"));
  }
  // TRAP: a rate so low that a frame's send time (n / fps) overflowed the clock sent every
  // frame at once, so --fps 1e-300 measured the closed loop. Each stream sends at least one
  // frame a window, or no window could be measured.
  if (f.fps > 0 && f.fps * f.seconds < 1) {
    return Fail(absl::InvalidArgumentError(absl::StrFormat(
        "--fps %g with --seconds %g sends less than one frame per stream in a window: raise "
        "--fps or --seconds",
        f.fps, f.seconds)));
  }
  Intrinsics k(f.fx, f.fy);
  if (absl::Status st = ValidateIntrinsics(k); !st.ok()) return Fail(st);
  if (!f.json.empty() && f.json != "-") {
    // Before the frames are read and a server is waited for: a result with nowhere to go.
    if (absl::Status st = DistinctFiles({{"--json", f.json}}, {{"the input video", f.video}});
        !st.ok()) {
      return Fail(st);
    }
    if (absl::Status st = CheckWritable(f.json); !st.ok()) return Fail(st);
  }
  // Real frames, decoded once up front so the client's decoding never limits the load.
  auto source = FrameSource::Open(f.video);
  if (!source.ok()) return Fail(source.status());
  std::vector<cv::Mat> frames;
  while (static_cast<int>(frames.size()) < f.frames) {
    auto frame = (*source)->Read();
    if (!frame.ok()) return Fail(frame.status());
    if (!frame->has_value()) break;
    if (!(*frame)->status.ok()) return Fail((*frame)->status);
    frames.push_back((*frame)->image);
  }
  if (frames.empty()) return Fail(absl::InvalidArgumentError(f.video + ": no frames"));

  auto backend = StartBackend(f.backend);
  if (!backend.ok()) return Fail(backend.status());
  InstallInterruptHandlers();

  Recorder recorder;
  std::vector<std::unique_ptr<DepthSession>> sessions;
  for (int s = 0; s < f.streams; ++s) {
    SessionOptions options = f.backend.Session();
    options.on_result = [&recorder, s](DepthResult r) {
      Completion c;
      c.at = Clock::now();
      c.stream = s;
      c.ok = r.ok();
      c.timings = r.timings;
      if (!r.ok()) recorder.NoteError(std::string(r.status.message()));
      recorder.Add(std::move(c));
    };
    auto session = backend->first->OpenSession(options);
    if (!session.ok()) return Fail(session.status());
    sessions.push_back(std::move(*session));
  }

  std::atomic<bool> stop{false};
  std::vector<std::thread> senders;
  const Clock::time_point start = Clock::now();
  for (int s = 0; s < f.streams; ++s) {
    senders.emplace_back([&, s] {
      // Streams start at different frames, so batches mix different images.
      size_t next = static_cast<size_t>(s) * frames.size() / f.streams;
      for (int64_t n = 0; !stop.load(); ++n) {
        if (f.fps > 0) {
          const auto due = start + std::chrono::duration_cast<Clock::duration>(
                                       std::chrono::duration<double>(n / f.fps));
          while (!stop.load() && Clock::now() < due) {
            std::this_thread::sleep_for(
                std::min<Clock::duration>(due - Clock::now(), std::chrono::milliseconds(50)));
          }
          if (stop.load()) break;
        }
        DepthFrame frame;
        frame.image = frames[next++ % frames.size()];
        frame.intrinsics = k;
        auto sent = sessions[s]->Send(frame);
        if (!sent.ok()) {
          if (!stop.load()) recorder.NoteError(std::string(sent.status().message()));
          break;
        }
      }
    });
  }

  // Warm-up: the first window is not measured (first batches, the heap growing).
  const auto window = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(f.seconds));
  std::vector<WindowStats> windows;
  Clock::time_point window_start = start + window;
  bool stable = false, interrupted = false;
  std::string failure;
  int empty_in_a_row = 0;
  while (static_cast<int>(windows.size()) < f.max_windows) {
    const Clock::time_point window_end = window_start + window;
    while (Clock::now() < window_end) {
      if (InterruptCount() > 0) {
        interrupted = true;
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    if (interrupted) break;
    {
      std::vector<Completion> done = recorder.Between(window_start, window_end);
      windows.push_back(Summarize(done, window_start, window_end, f.streams, done));
    }
    const WindowStats& w = windows.back();
    std::cerr << absl::StrFormat("sm4depth: window %d: %.3f frames/s, p50 %.1f ms\n",
                                 windows.size(), w.throughput, w.p50);
    // One empty window is no failure (a machine busy for a moment, a slow first batch): it
    // stopped the run, whose summary then showed the frames the next windows had. Three in a
    // row (as many as a stable result needs) are, and so is an error.
    if (w.frames == 0) {
      if (!recorder.FirstError().empty()) {
        failure = recorder.FirstError();
        break;
      }
      if (++empty_in_a_row >= 3) {
        failure = absl::StrCat("no frame answered in 3 windows of ", f.seconds,
                               " s in a row: use a longer --seconds");
        break;
      }
    } else {
      empty_in_a_row = 0;
    }
    window_start = window_end;
    if (Stable(windows, f.stability_percent)) {
      stable = true;
      break;
    }
  }
  stop.store(true);
  // The batch running when the last window ended is answered after it: waited for (at most
  // twice the longest run seen, and 30 s), so that the window's busy share counts its part.
  {
    const auto wait_until =
        Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(
                           std::min(30.0, 0.5 + 2e-3 * recorder.MaxInferenceMs())));
    auto in_flight = [&] {
      for (auto& s : sessions) {
        if (s->stats().in_flight > 0) return true;
      }
      return false;
    };
    while (!interrupted && InterruptCount() == 0 && Clock::now() < wait_until && in_flight() &&
           !(windows.empty() || recorder.AnyAtOrAfter(windows.back().to))) {
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
  }
  for (auto& s : sessions) s->Cancel();
  for (auto& t : senders) t.join();
  for (auto& s : sessions) (void)s->Close();

  // The result: the last three windows together (or what there is).
  const size_t used = std::min<size_t>(windows.size(), 3);
  WindowStats result;
  const std::vector<Completion> all = recorder.All();
  if (used > 0) {
    const Clock::time_point from = windows[windows.size() - used].from, to = windows.back().to;
    result = Summarize(recorder.Between(from, to), from, to, f.streams, all);
  }
  // Each window's busy share, now that the runs at its edges are answered.
  for (WindowStats& w : windows) w.device_busy = NetworkBusy(all, w.from, w.to);
  const std::string mode =
      f.fps > 0 ? absl::StrFormat("%.3g frames/s per stream", f.fps) : std::string("max load");
  // With --json - the JSON is standard output's only content (piped to jq); the report goes
  // to standard error then.
  std::ostream& report = f.json == "-" ? std::cerr : std::cout;
  report << absl::StrFormat(
      "sm4depth bench: %s; %d stream%s, %s, window %d, windows of %.3g s: %s\n",
      backend->second.where, f.streams, f.streams == 1 ? "" : "s", mode, f.backend.window,
      f.seconds,
      stable ? absl::StrFormat("stable after %d windows (last 3 within %.3g %%)", windows.size(),
                               f.stability_percent)
             : absl::StrFormat("NOT stable in %d windows", windows.size()));
  if (used > 0) PrintReport(result, report);

  if (!f.json.empty()) {
    Json j;
    j["backend"] = backend->second.where;
    j["variant"] = backend->second.variant;
    j["random_weights"] = backend->second.random_weights;
    j["device"] = backend->second.device;
    j["precision"] = backend->second.precision;
    j["video"] = f.video;
    j["streams"] = f.streams;
    j["mode"] = f.fps > 0 ? "fps" : "max";
    if (f.fps > 0) j["fps_per_stream"] = f.fps;
    j["window_frames"] = f.backend.window;
    // The backend's own: the server's --max-batch-size through a server (null where it does
    // not say), not this command's in-process flag.
    if (backend->second.max_batch_size > 0) {
      j["max_batch_size"] = backend->second.max_batch_size;
    } else {
      j["max_batch_size"] = nullptr;
    }
    j["window_seconds"] = f.seconds;
    j["stability_percent"] = f.stability_percent;
    j["stable"] = stable;
    Json all = Json::array();
    for (const WindowStats& w : windows) all.push_back(ToJson(w));
    j["windows"] = std::move(all);
    if (used > 0) j["result"] = ToJson(result);
    const std::string text = DumpJson(j);
    if (f.json == "-") {
      std::cout << text;
    } else if (absl::Status st = WriteFileAtomically(f.json, text); !st.ok()) {
      return Fail(st);
    }
  }
  if (interrupted) {
    std::cerr << "sm4depth: interrupted after " << windows.size() << " windows\n";
    return kExitInterrupted;
  }
  if (!failure.empty()) return Fail(absl::UnavailableError(failure));
  if (result.errors > 0) {
    return Fail(absl::InternalError(absl::StrCat(result.errors, " frames failed, the first: ",
                                                 recorder.FirstError())));
  }
  if (!stable) {
    return Fail(absl::DeadlineExceededError(absl::StrFormat(
        "no stable measurement in %d windows of %.3g s (the last 3 differ by more than %.3g %%): "
        "use longer --seconds or more --max-windows",
        windows.size(), f.seconds, f.stability_percent)));
  }
  return kExitOk;
}

}  // namespace

std::function<int()> AddBenchCommand(CLI::App& app) {
  auto f = std::make_shared<BenchFlags>();
  CLI::App* cmd = app.add_subcommand(
      "bench",
      "load generator: streams of real frames at a rate or as fast as possible, measured in "
      "fixed windows until three agree (as Triton's perf_analyzer does)");
  cmd->add_option("--video", f->video, "frames to send (decoded once, looped)")
      ->capture_default_str();
  cmd->add_option("--frames", f->frames, "how many of the video's frames to loop over")
      ->check(WholeNumber(1))
      ->capture_default_str();
  cmd->add_option("--fx", f->fx, "focal length in pixels of the frames")->capture_default_str();
  cmd->add_option("--fy", f->fy, "focal length in pixels of the frames")->capture_default_str();
  cmd->add_option("--streams", f->streams, "concurrent sessions")
      ->check(WholeNumber(1, 1024))
      ->capture_default_str();
  auto* fps = cmd->add_option("--fps", f->fps, "frames per second per stream (open loop)")
                  ->check(NumberAbove(0));
  auto* max = cmd->add_flag("--max", f->max,
                            "as fast as each stream's window allows (closed loop; the default)");
  fps->excludes(max);
  // At most a day: every window's end (now + 1001 windows) stays on the clock; 1e300 s
  // overflowed it and ended each window at once.
  cmd->add_option("--seconds", f->seconds, "length of each measurement window")
      ->check(NumberIn(0.001, 86400))
      ->capture_default_str();
  cmd->add_option("--max-windows", f->max_windows, "give up after this many windows")
      ->check(WholeNumber(3, 1000))
      ->capture_default_str();
  cmd->add_option("--stability", f->stability_percent,
                  "percent within which the last three windows must agree")
      ->check(NumberAbove(0))
      ->capture_default_str();
  cmd->add_option("--json", f->json, "also write the figures as JSON to this file ('-': stdout)");
  f->backend.Add(cmd);
  return [f] { return RunBench(*f); };
}

}  // namespace sm4depth::cli
