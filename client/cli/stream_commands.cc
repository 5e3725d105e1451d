#include "stream_commands.h"

#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <filesystem>
#include <iostream>
#include <limits>
#include <map>
#include <mutex>
#include <optional>
#include <set>
#include <thread>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/strip.h"
#include "backend_flags.h"
#include "depth_outputs.h"
#include "exit_codes.h"
#include "flag_checks.h"
#include "frame_source.h"
#include "interrupt.h"
#include "progress.h"
#include "sm4depth/atomic_file.h"
#include "sm4depth/calibration.h"
#include "sm4depth/depth_encoding.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/image_decode.h"
#include "sm4depth/readable_file.h"
#include "sm4depth/stereo.h"

namespace sm4depth::cli {
namespace {

using SteadyClock = std::chrono::steady_clock;

double SecondsSince(SteadyClock::time_point t0) {
  return std::chrono::duration<double>(SteadyClock::now() - t0).count();
}

// A source that gave no frame at all: past its end with --start (saying how many it has), or
// empty.
absl::Status NoFrames(const FrameSource& source, int64_t start) {
  const int64_t count = source.frame_count();
  if (start > 0 && count >= 0 && start >= count) {
    return absl::InvalidArgumentError(absl::StrCat(
        source.name(), ": --start ", start, " is past its end (it has ", count,
        count == 1 ? " frame" : " frames", ", numbered from 0)"));
  }
  // TRAP: an ordinary MP4 (its index written at the end) opens from a pipe but gives no
  // frame: FFmpeg cannot seek back to the samples. "no frames" said nothing of why.
  const bool piped = source.name() == kStandardInputName;
  return absl::InvalidArgumentError(absl::StrCat(
      source.name(), ": no frames", start > 0 ? " from --start on" : "",
      piped && start == 0 ? " (an MP4 or MOV with its index at the end cannot be read from a "
                            "pipe: give a streamable container, -f matroska, mpegts or nut, or "
                            "write the MP4 with -movflags +faststart)"
                          : ""));
}

// ---- Intrinsics ------------------------------------------------------------------------------

// A mono camera as the frames need it: intrinsics of the frames as sent and, when the
// calibration has lens distortion, the maps that undistort them (same camera matrix).
struct ResolvedCamera {
  Intrinsics intrinsics;
  cv::Mat map_x, map_y;
  std::string note;

  cv::Mat Prepare(const cv::Mat& frame) const {
    if (map_x.empty()) return frame;
    cv::Mat out;
    cv::remap(frame, out, map_x, map_y, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
    return out;
  }
};

struct IntrinsicsFlags {
  std::optional<double> fx, fy, cx, cy;
  std::string calib;

  void Add(CLI::App* cmd) {
    auto* ofx = cmd->add_option("--fx", fx, "focal length in pixels of the frames");
    auto* ofy = cmd->add_option("--fy", fy, "focal length in pixels of the frames");
    auto* ocx = cmd->add_option("--cx", cx, "principal point x in pixels (default: centre)");
    auto* ocy = cmd->add_option("--cy", cy, "principal point y in pixels (default: centre)");
    ofx->needs(ofy);
    ofy->needs(ofx);
    ocx->needs(ocy);
    ocy->needs(ocx);
    ocx->needs(ofx);
    auto* ocal = cmd->add_option(
        "--calib", calib,
        "camera calibration (OpenCV YAML/XML with camera_matrix, M1/K1 or K; distortion is "
        "undone) instead of --fx/--fy");
    ocal->excludes(ofx)->excludes(ofy)->excludes(ocx)->excludes(ocy);
  }

  absl::Status Validate() const {
    if (!fx && calib.empty()) {
      return absl::InvalidArgumentError(
          "no intrinsics: give --fx and --fy (pixels of the frames), or --calib FILE");
    }
    if (fx) {
      Intrinsics k(*fx, *fy);
      k.cx = cx;
      k.cy = cy;
      return ValidateIntrinsics(k);
    }
    return ReadCameraCalibration(calib).status();
  }

  // size: the frames as read; rotation: the clockwise turn the source gave them for display
  // (FrameSource::rotation). --fx/--fy/--cx/--cy are in pixels of the frames as read.
  absl::StatusOr<ResolvedCamera> Resolve(cv::Size size, int rotation = 0) const {
    ResolvedCamera c;
    if (fx) {
      c.intrinsics = Intrinsics(*fx, *fy);
      c.intrinsics.cx = cx;
      c.intrinsics.cy = cy;
      if (absl::Status st = ValidateIntrinsics(c.intrinsics); !st.ok()) return st;
      return FieldOfViewChecked(std::move(c), size);
    }
    auto cal = ReadCameraCalibration(calib);
    if (!cal.ok()) return cal.status();
    CameraCalibration base = *cal;
    std::string note;
    // A video turned for display (a phone's portrait video, stored sideways): a calibration
    // of the camera is for its frames as stored, and is turned with them. Trap: it was
    // refused ("another aspect ratio: recalibrate") at a quarter turn, and applied unturned
    // at a half turn or without a size in the file: a principal point on the wrong side and
    // the lens model turned against the pixels. Only a size with the turned frames' aspect
    // (and not the stored ones') says the calibration was made on the turned frames.
    if (rotation != 0) {
      const cv::Size stored = rotation == 180 ? size : cv::Size(size.height, size.width);
      const cv::Size made = cal->image_size;
      const bool sized_file = made.area() > 0;
      if (sized_file && !SameAspect(made, size) && !SameAspect(made, stored)) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "the calibration is for %dx%d images but the frames are %dx%d (turned %d degrees "
            "for display from %dx%d as stored): another aspect ratio, recalibrate at this "
            "resolution",
            made.width, made.height, size.width, size.height, rotation, stored.width,
            stored.height));
      }
      const bool for_turned = sized_file && rotation != 180 && SameAspect(made, size) &&
                              !SameAspect(made, stored);
      if (!for_turned) {
        auto turned = cal->Rotated(rotation, stored);
        if (!turned.ok()) {
          return absl::Status(turned.status().code(),
                              absl::StrFormat("%s: the video is turned %d degrees for display: "
                                              "%s",
                                              calib, rotation, turned.status().message()));
        }
        base = *turned;
        note = sized_file ? absl::StrFormat("calibration for %dx%d frames as stored, turned %d "
                                            "degrees with the video's display rotation",
                                            made.width, made.height, rotation)
                          : absl::StrFormat("calibration taken for the frames as stored and "
                                            "turned %d degrees with the video's display "
                                            "rotation",
                                            rotation);
      }
    }
    auto sized = base.ForImageSize(size);
    if (!sized.ok()) return sized.status();
    c.intrinsics = sized->intrinsics();
    if (sized->image_size != base.image_size) {
      note = note.empty() ? absl::StrFormat("calibration for %dx%d scaled to the %dx%d frames",
                                            base.image_size.width, base.image_size.height,
                                            size.width, size.height)
                          : absl::StrFormat("%s, scaled to the %dx%d frames", note, size.width,
                                            size.height);
    }
    c.note = note;
    if (sized->has_distortion()) {
      cv::initUndistortRectifyMap(sized->camera_matrix, sized->distortion, cv::Mat(),
                                  sized->camera_matrix, size, CV_32FC1, c.map_x, c.map_y);
      c.note = c.note.empty() ? "undistorting the frames with the calibration's lens model"
                              : absl::StrCat(c.note, "; undistorting the frames");
    }
    return FieldOfViewChecked(std::move(c), size);
  }

  // Intrinsics whose field-of-view window misses the frames (--cx 5000 on a 768-wide video)
  // are refused at once, as `infer` refuses them: every frame of the video was read, sent and
  // failed on its own. The pixel limit is the backend's to apply (a server's may be higher).
  static absl::StatusOr<ResolvedCamera> FieldOfViewChecked(ResolvedCamera c, cv::Size size) {
    auto a = ComputeFovAlignment(size.width, size.height, c.intrinsics, int64_t{1} << 40);
    if (!a.ok() && absl::IsInvalidArgument(a.status())) return a.status();
    return c;
  }
};

// Intrinsics whose field-of-view window is over the backend's pixel limit (a narrow lens on a
// large frame) are refused once the backend has said its limit: they hold for every frame, and
// each frame of the video was read, sent and failed on its own ("12 of 12 frames have no
// depth").
// `through_server`: the limit is the server's (--server given), not this command's.
absl::Status WindowWithinLimit(cv::Size size, const Intrinsics& k, const BackendInfo& backend,
                               bool through_server) {
  if (backend.max_frame_pixels <= 0) return absl::OkStatus();
  auto a = ComputeFovAlignment(size.width, size.height, k, backend.max_frame_pixels);
  if (a.ok() || !absl::IsResourceExhausted(a.status())) return absl::OkStatus();
  return absl::ResourceExhaustedError(absl::StrCat(
      a.status().message(), through_server ? " of the server (its --max-frame-pixels raises it)"
                                           : " (--max-frame-pixels raises it)"));
}

// Which frames are read, and how long a stream may keep them waiting.
struct SelectionFlags {
  FrameSelection selection;
  SourceOptions source;
  void Add(CLI::App* cmd) {
    cmd->add_option("--stream-timeout", source.stream_timeout_s,
                    "seconds a network stream may take to open and to send each next frame; "
                    "longer is a stall (exit 1), not the end")
        ->check(NumberIn(0.1, 86400))
        ->capture_default_str();
    cmd->add_option("--framerate", source.sequence_fps,
                    "an image sequence's frames per second, for its timestamps and the "
                    "preview (default 25, as FFmpeg's image2)")
        ->check(NumberIn(0.001, 1e6));
    cmd->add_option("--start", selection.start, "first source frame (0-based)")
        ->check(WholeNumber(0))
        ->capture_default_str();
    cmd->add_option("--stride", selection.stride, "every K-th frame from --start")
        ->check(WholeNumber(1))
        ->capture_default_str();
    cmd->add_option("--max-frames", selection.max_frames,
                    "frames processed (after the stride); default: all")
        ->check(WholeNumber(1));
  }
  SourceOptions Source(const BackendFlags& backend) const {
    SourceOptions o = source;
    o.max_still_pixels = backend.max_frame_pixels;
    return o;
  }
};

// ---- A live source read at its own pace ------------------------------------------------------

// --skip-to-latest: reads a live source on its own thread as fast as it delivers and keeps only
// the newest frame; Take() gives it. Frames that came in between are skipped and counted, so the
// depth keeps up with the camera (bounded latency) when the network is slower than it; without
// this the camera's or the network's buffers fill and every frame comes later than the last.
class LatestFrameReader {
 public:
  LatestFrameReader(FrameSource* source, int64_t max_frames)
      : source_(source), max_frames_(max_frames), thread_([this] { Loop(); }) {}
  ~LatestFrameReader() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    thread_.join();  // after the read in progress: one frame interval, or the stream timeout
  }
  // A frame newer than the last one taken (waiting for it); nullopt at the end of the source or
  // after --max-frames; the source's error once the frames before it are taken.
  absl::StatusOr<std::optional<SourceFrame>> Take() {
    std::unique_lock<std::mutex> lock(mu_);
    if (max_frames_ >= 0 && taken_ >= max_frames_) return std::optional<SourceFrame>();
    cv_.wait(lock, [&] { return latest_.has_value() || ended_; });
    if (!latest_) {
      if (!status_.ok()) return status_;
      return std::optional<SourceFrame>();
    }
    ++taken_;
    std::optional<SourceFrame> f = std::move(latest_);
    latest_.reset();
    return f;
  }
  int64_t skipped() const {
    std::lock_guard<std::mutex> lock(mu_);
    return skipped_;
  }

 private:
  void Loop() {
    while (true) {
      {
        std::lock_guard<std::mutex> lock(mu_);
        // After --max-frames no frame is read: it would be counted as skipped.
        if (stop_ || (max_frames_ >= 0 && taken_ >= max_frames_)) return;
      }
      auto f = source_->Read();
      std::lock_guard<std::mutex> lock(mu_);
      if (!f.ok() || !f->has_value()) {
        status_ = f.status();
        ended_ = true;
        cv_.notify_all();
        return;
      }
      if (latest_) ++skipped_;
      latest_ = std::move(**f);
      cv_.notify_all();
    }
  }

  FrameSource* source_;
  const int64_t max_frames_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::optional<SourceFrame> latest_;
  absl::Status status_;
  bool ended_ = false;
  bool stop_ = false;
  int64_t taken_ = 0;
  int64_t skipped_ = 0;
  std::thread thread_;  // last: it starts once the members it uses are there
};

constexpr char kSkipToLatestHelp[] =
    "live sources: each time the window has room, send the newest frame and skip those that "
    "came in between (counted), so that depth keeps up with the source";

// The summary's words for --skip-to-latest's skipped frames (n counts the one read for its
// size, before the network was ready).
std::string SkippedFrames(int64_t n) {
  return absl::StrFormat("skipped %d frame%s to keep up with the source", n, n == 1 ? "" : "s");
}

// --skip-to-latest applies to live sources only, and not with --start or --stride.
absl::Status CheckSkipToLatest(const FrameSelection& selection,
                               const std::vector<const FrameSource*>& sources) {
  if (selection.start != 0 || selection.stride != 1) {
    return absl::InvalidArgumentError(
        "--skip-to-latest sends the newest frame each time: --start and --stride do not apply");
  }
  for (const FrameSource* source : sources) {
    if (!source->live()) {
      return absl::InvalidArgumentError(absl::StrCat(
          "--skip-to-latest is for live sources (a camera, or a stream that announces no "
          "length); ",
          source->name(), " has all its frames waiting: use --stride to skip some"));
    }
  }
  return absl::OkStatus();
}

// ---- One session over a run of frames ---------------------------------------------------------

struct FrameToSend {
  DepthFrame frame;
};
// The next frame to send, or nullopt at the end; an error stops reading.
using Producer = std::function<absl::StatusOr<std::optional<FrameToSend>>()>;
// Handles one result (in order, on the session's delivery thread).
using Consumer = std::function<absl::Status(const DepthResult&)>;
// Called after each Send (e.g. work that overlaps the network).
using AfterSend = std::function<void(const DepthFrame&)>;
// A frame the session refused at Send (over the message limit, not a frame it can send): true
// if the command reports it and goes on with the next (stills, each its own), false to stop.
using Refused = std::function<bool(const DepthFrame&, const absl::Status&)>;

struct RunOutcome {
  int64_t sent = 0;
  int64_t done = 0;
  int64_t failed = 0;
  // Frames with depth whose outputs were written. Not done - failed: after a failed write the
  // frames still answered are not written (and the one that failed was not either).
  int64_t written = 0;
  DepthResult first_failure;
  bool interrupted = false;
  absl::Status read_status;     // reading or preparing frames
  absl::Status write_status;    // writing outputs
  absl::Status session_status;  // the session (lost server, ...)
  double seconds = 0;
};

// take_when_room: ask `next` for a frame only once the window has room for it, so that the frame
// is the newest a live source has (--skip-to-latest) rather than one that waits in Send.
RunOutcome RunSession(DepthBackend& backend, SessionOptions options, const Producer& next,
                      const Consumer& consume, ProgressReporter& progress,
                      const AfterSend& after_send = nullptr, const Refused& refused = nullptr,
                      bool take_when_room = false) {
  RunOutcome out;
  const auto t0 = SteadyClock::now();
  std::mutex mu;
  std::atomic<bool> write_failed{false};
  options.on_result = [&](DepthResult r) {
    const bool skipped = write_failed.load();
    absl::Status st = skipped ? absl::OkStatus() : consume(r);
    std::lock_guard<std::mutex> lock(mu);
    if (!st.ok() && out.write_status.ok()) {
      out.write_status = st;
      write_failed.store(true);
    }
    if (!skipped && st.ok() && r.ok()) ++out.written;
    ++out.done;
    // Frames this command cancelled (after a failed write, or a second Ctrl-C) are not the
    // network's failures: the progress line counted them as "failed".
    const bool cancelled_here =
        absl::IsCancelled(r.status) && (write_failed.load() || InterruptCount() >= 2);
    if (!r.ok() && !cancelled_here) {
      if (out.failed++ == 0) out.first_failure = r;
    }
    progress.Update(out.done, out.failed);
  };
  auto session = backend.OpenSession(options);
  if (!session.ok()) {
    out.session_status = session.status();
    return out;
  }
  DepthSession& s = **session;
  // A second Ctrl-C (or SIGTERM), or a failed write, cancels what is still in flight. Watched
  // from the start: Send blocks while the window is full (a slow or lost server), and a watcher
  // started after the loop left a second Ctrl-C unheard until the server came back.
  std::atomic<bool> closed{false};
  std::thread watcher([&] {
    while (!closed.load()) {
      if (InterruptCount() >= 2 || write_failed.load()) {
        s.Cancel();
        return;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  });
  const int64_t window = options.window;
  while (true) {
    if (InterruptCount() > 0) break;
    if (write_failed.load()) break;
    if (take_when_room && s.stats().in_flight >= window) {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      continue;
    }
    auto f = next();
    if (!f.ok()) {
      out.read_status = f.status();
      break;
    }
    if (!f->has_value()) break;
    auto sent = s.Send((*f)->frame);
    if (!sent.ok()) {
      // An ended session says why in Close(); anything else is this frame's fault.
      if (!absl::IsUnavailable(sent.status()) && !absl::IsCancelled(sent.status())) {
        if (refused && refused((*f)->frame, sent.status())) continue;
        out.read_status = sent.status();
      }
      break;
    }
    ++out.sent;
    if (after_send) after_send((*f)->frame);
  }
  absl::Status st = s.Close();
  closed.store(true);
  watcher.join();
  out.interrupted = InterruptCount() > 0;
  if (!st.ok() && !(absl::IsCancelled(st) && (out.interrupted || write_failed.load()))) {
    out.session_status = st;
  }
  session->reset();
  out.seconds = SecondsSince(t0);
  progress.Finish(out.done, out.failed);
  return out;
}

// Once a run has read to the end: one warning line for each way the input ended early (a video
// truncated or damaged past some frame, a stereo side shorter than the other).
void WarnIfEndedEarly(const std::vector<std::string>& notes, const RunOutcome& run) {
  if (run.interrupted || !run.read_status.ok()) return;
  for (const std::string& note : notes) {
    if (!note.empty()) std::cerr << "sm4depth: warning: " << note << "\n";
  }
}

// Inputs that never reached the backend (a file that could not be read, a frame refused at
// Send): how many, the first of them, and what happened to them ("could not be read").
struct UnsentSummary {
  int64_t count = 0;
  int64_t first_index = 0;
  absl::Status first;
  std::string what = "could not be read";
  std::string noun = "frames";
};

// Closes the outputs, prints what was written, and turns the outcome into the exit code.
// Frames without depth are counted over every input, the unsent with the answered: an `image`
// run with one input refused on the client and one failed by the server said "1 of 3 frames
// have no depth" for 4 inputs and 2 failures.
int Conclude(const RunOutcome& run, FrameOutputs& outputs, const std::string& extra_summary,
             const std::string& dir, const std::string& backend,
             const UnsentSummary& unsent = {}) {
  absl::Status close = outputs.Close();
  std::string summary = outputs.Summary();
  if (!extra_summary.empty()) summary = absl::StrCat(summary, ", ", extra_summary);
  // Frames written per second: failed frames are answered too, but write nothing.
  const int64_t written = run.written;
  const double fps = run.seconds > 0 ? written / run.seconds : 0;
  // On stderr, with the progress line: stdout may be the data (--frames-csv - or /dev/stdout),
  // and a summary after it was read as its last row.
  std::cerr << absl::StrFormat("wrote %d frame%s to %s: %s; %.1f s, %.2f fps (%s)\n", written,
                               written == 1 ? "" : "s", dir, summary, run.seconds, fps, backend);
  if (!run.write_status.ok()) return Fail(run.write_status);
  if (!close.ok()) return Fail(close);
  // Interrupted, the exit is 130 even where the session then failed. TRAP: one Ctrl-C while
  // the server was gone waited for the frames in flight until the reconnection gave up, and
  // exited 1 with only "lost the server". The loss is still said, on its line.
  if (run.interrupted) {
    if (!run.session_status.ok()) {
      std::cerr << "sm4depth: " << run.session_status.message() << "\n";
    }
    std::cerr << absl::StrFormat("sm4depth: interrupted: wrote %d frames (%d read and sent)\n",
                                 run.written, run.sent);
    return kExitInterrupted;
  }
  if (!run.session_status.ok()) return Fail(run.session_status);
  if (!run.read_status.ok()) return Fail(run.read_status);
  const int64_t inputs = run.done + unsent.count;
  const DepthResult& f = run.first_failure;
  if (run.failed > 0 && unsent.count > 0) {
    // Both kinds: the exit code is the first input's (in input order) that has no depth.
    const absl::StatusCode code =
        unsent.first_index < f.index ? unsent.first.code() : f.status.code();
    return Fail(absl::Status(
        code, absl::StrFormat("%d of %d %s have no depth: %d %s (first: %s), %d failed (first: "
                              "frame %d: %s)",
                              run.failed + unsent.count, inputs, unsent.noun, unsent.count,
                              unsent.what, unsent.first.message(), run.failed, f.index,
                              f.status.message())));
  }
  if (unsent.count > 0) {
    return Fail(absl::Status(
        unsent.first.code(), absl::StrFormat("%d of %d %s %s (first: %s)", unsent.count, inputs,
                                             unsent.noun, unsent.what, unsent.first.message())));
  }
  if (run.failed > 0) {
    return Fail(absl::Status(f.status.code(),
                             absl::StrFormat("%d of %d frames have no depth (first: frame %d: %s)",
                                             run.failed, run.done, f.index, f.status.message())));
  }
  return kExitOk;
}

// Inputs that failed before they could be sent (a still or a sequence's file that cannot be
// read, a frame the session refused): each still gets its CSV row (status and error), in its
// place among the others, so that the CSV has a row for every input. It had none, and a script
// that joined the CSV to its inputs lost track of them. Noted when the input fails (before any
// later one is sent), written before the first answer that comes after it (WriteBefore), the
// rest after the last (WriteBefore(max)).
class UnsentRows {
 public:
  UnsentRows(FrameOutputs& out, ProgressReporter& progress,
             std::function<std::string(int64_t)> name)
      : out_(out), progress_(progress), name_(std::move(name)) {}

  // Says why on its own line (the progress line cleared first) and counts it.
  void Fail(int64_t index, absl::Status why, int64_t timestamp_us = 0) {
    progress_.Print(absl::StrCat("sm4depth: ", why.message()));
    progress_.CountUnsent(1);
    std::lock_guard<std::mutex> lock(mu_);
    if (count_++ == 0 || index < first_index_) {
      first_ = why;
      first_index_ = index;
    }
    rows_.emplace(index, Row{std::move(why), timestamp_us});
  }
  // A row only: no line and not counted (the inputs a run that ended early never sent, under
  // the one line that says why it ended).
  void Note(int64_t index, absl::Status why) {
    std::lock_guard<std::mutex> lock(mu_);
    rows_.emplace(index, Row{std::move(why), 0});
  }
  absl::Status WriteBefore(int64_t index) {
    std::map<int64_t, Row> due;
    {
      std::lock_guard<std::mutex> lock(mu_);
      due.insert(rows_.begin(), rows_.lower_bound(index));
      rows_.erase(rows_.begin(), rows_.lower_bound(index));
    }
    for (auto& [i, row] : due) {
      DepthResult r;
      r.index = i;
      r.sequence = static_cast<uint64_t>(i);
      r.status = std::move(row.why);
      r.timestamp_us = row.timestamp_us;
      if (absl::Status st = out_.Write(r, name_(i)); !st.ok()) return st;
    }
    return absl::OkStatus();
  }
  int64_t count() const {
    std::lock_guard<std::mutex> lock(mu_);
    return count_;
  }
  absl::Status first() const {
    std::lock_guard<std::mutex> lock(mu_);
    return first_;
  }
  UnsentSummary Summary(std::string what, std::string noun) const {
    std::lock_guard<std::mutex> lock(mu_);
    return UnsentSummary{count_, first_index_, first_, std::move(what), std::move(noun)};
  }

 private:
  FrameOutputs& out_;
  ProgressReporter& progress_;
  const std::function<std::string(int64_t)> name_;
  struct Row {
    absl::Status why;
    int64_t timestamp_us = 0;
  };
  mutable std::mutex mu_;
  std::map<int64_t, Row> rows_;
  int64_t count_ = 0;
  int64_t first_index_ = 0;
  absl::Status first_;  // the one first in input order
};

// ---- video ---------------------------------------------------------------------------------

// --stabilize[=both|scale|pixels], --half-life, --blend: stable video depth (docs/API.md).
struct StabilizeFlags {
  std::string parts;  // empty: off
  double half_life_frames = StabilizerOptions().half_life_frames;
  double blend = StabilizerOptions().blend;

  void Add(CLI::App* cmd) {
    // A flag with an optional "=value", so that it never takes the next argument (the input).
    auto* s = cmd->add_flag("--stabilize{both}", parts,
                            "stable video depth: both, or only =scale (the scene's scale, from "
                            "the bin centres) or =pixels (static pixels filtered over time)")
                  ->check(CLI::IsMember({"both", "scale", "pixels"}));
    cmd->add_option("--half-life", half_life_frames,
                    "frames over which the stabilised scale follows a change halfway")
        ->check(NumberIn(0.01, 1e6))
        ->needs(s)
        ->capture_default_str();
    cmd->add_option("--blend", blend,
                    "weight of the previous depth on static pixels, in [0, 1)")
        ->check(NumberIn(0.0, 0.999))
        ->needs(s)
        ->capture_default_str();
  }
  std::optional<StabilizerOptions> Options() const {
    if (parts.empty()) return std::nullopt;
    StabilizerOptions o;
    o.scale = parts != "pixels";
    o.pixels = parts != "scale";
    o.half_life_frames = half_life_frames;
    o.blend = blend;
    return o;
  }
};

struct VideoFlags {
  std::string input;
  bool skip_to_latest = false;
  IntrinsicsFlags intrinsics;
  SelectionFlags selection;
  BackendFlags backend;
  OutputFlags outputs;
  StabilizeFlags stabilize;
};

// The files a streaming command reads: its own inputs and the backend's.
std::vector<FileFlag> InputFiles(std::vector<FileFlag> inputs, const BackendFlags& backend) {
  for (FileFlag& file : backend.InputFiles()) inputs.push_back(std::move(file));
  return inputs;
}

int RunVideo(const VideoFlags& f) {
  if (absl::Status st = f.outputs.Validate(InputFiles(
          {{"the input video", f.input}, {"the calibration (--calib)", f.intrinsics.calib}},
          f.backend));
      !st.ok()) {
    return Fail(st);
  }
  if (absl::Status st = f.backend.Validate(); !st.ok()) return Fail(st);
  if (absl::Status st = f.intrinsics.Validate(); !st.ok()) return Fail(st);
  const FrameSelection& selection = f.selection.selection;
  if (f.skip_to_latest) {
    if (absl::Status st = CheckSkipToLatest(selection, {}); !st.ok()) return Fail(st);
  }
  auto source = FrameSource::Open(f.input, f.selection.Source(f.backend));
  if (!source.ok()) return Fail(source.status());
  if (f.skip_to_latest) {
    if (absl::Status st = CheckSkipToLatest(selection, {source->get()}); !st.ok()) return Fail(st);
  }
  SelectedFrames frames(source->get(), selection);
  // An image sequence's files that cannot be read fail alone, also before the first good one.
  std::vector<SourceFrame> unreadable;
  auto first = frames.Next();
  while (first.ok() && first->has_value() && !(*first)->status.ok()) {
    unreadable.push_back(std::move(**first));
    first = frames.Next();
  }
  if (!first.ok()) return Fail(first.status());
  if (!first->has_value()) {
    if (unreadable.size() == 1) return Fail(unreadable.front().status);  // a still: its line
    if (!unreadable.empty()) {
      return Fail(absl::Status(unreadable.front().status.code(),
                               absl::StrFormat("none of the %d frames could be read (first: %s)",
                                               unreadable.size(),
                                               unreadable.front().status.message())));
    }
    return Fail(NoFrames(**source, f.selection.selection.start));
  }
  auto camera = f.intrinsics.Resolve((*first)->image.size(), (*source)->rotation());
  if (!camera.ok()) return Fail(camera.status());
  if (!camera->note.empty()) std::cerr << "sm4depth: " << camera->note << "\n";
  // Anamorphic video with fx = fy given: right only if the pixels were square. Its metric
  // depth came out for another field of view, without a word. (A --calib was made on the
  // stored pixels.)
  if (const double sar = (*source)->sample_aspect();
      f.intrinsics.fx && *f.intrinsics.fx == *f.intrinsics.fy && std::abs(sar - 1) > 1e-3) {
    std::cerr << absl::StrFormat(
        "sm4depth: warning: %s has non-square pixels (sample aspect ratio %.4g): --fx/--fy "
        "are in its stored pixels, so for fy %g the field of view of square pixels needs "
        "--fx %.6g (fy / %.4g)\n",
        (*source)->name(), sar, *f.intrinsics.fy, *f.intrinsics.fy / sar, sar);
  }
  if (absl::Status st = f.outputs.CreatePlaces(); !st.ok()) return Fail(st);

  auto backend = StartBackend(f.backend);
  if (!backend.ok()) return Fail(backend.status());
  if (absl::Status st = WindowWithinLimit((*first)->image.size(), camera->intrinsics,
                                          backend->second, !f.backend.server.empty());
      !st.ok()) {
    return Fail(st);
  }
  const double fps = (*source)->fps() > 0 ? (*source)->fps() / f.selection.selection.stride : 0;
  auto outputs = FrameOutputs::Open(f.outputs, fps, backend->second.range_domain_upper_bounds_m,
                                    f.selection.selection.stride);
  if (!outputs.ok()) return Fail(outputs.status());

  InstallInterruptHandlers();
  FrameOutputs& out = **outputs;
  out.SetPreviewSampleAspect((*source)->sample_aspect());
  ProgressReporter progress("video", frames.expected());
  UnsentRows unsent(out, progress, [&](int64_t i) { return (*source)->FrameName(i); });
  for (SourceFrame& bad : unreadable) {
    unsent.Fail(bad.index, std::move(bad.status), bad.timestamp_us);
  }
  const cv::Size first_size = (*first)->image.size();
  std::optional<SourceFrame> pending = std::move(**first);
  // --skip-to-latest: the frame read for its size came before the network was ready; from now
  // on the reader keeps the newest.
  std::optional<LatestFrameReader> latest;
  if (f.skip_to_latest) {
    pending.reset();
    latest.emplace(source->get(), selection.max_frames);
  }
  Producer next = [&]() -> absl::StatusOr<std::optional<FrameToSend>> {
    while (true) {
      std::optional<SourceFrame> frame;
      if (latest) {
        auto r = latest->Take();
        if (!r.ok()) return r.status();
        frame = std::move(*r);
      } else if (pending) {
        frame = std::move(pending);
        pending.reset();
      } else {
        auto r = frames.Next();
        if (!r.ok()) return r.status();
        frame = std::move(*r);
      }
      if (!frame) return std::optional<FrameToSend>();
      if (!frame->status.ok()) {
        unsent.Fail(frame->index, std::move(frame->status), frame->timestamp_us);
        continue;
      }
      for (const std::string& w : frame->warnings) {
        progress.Print(absl::StrCat("sm4depth: warning: ", w));
      }
      // The intrinsics (given, or from --calib scaled to the first frame) hold for one size.
      // Trap: only undistorting calibrations checked this, so an image sequence or stream that
      // changed size went on with the first size's intrinsics and silently wrong metric depth.
      if (frame->image.size() != first_size) {
        // A sequence's file by its name (it said "frame 4" for f5.jpg).
        return absl::InvalidArgumentError(absl::StrFormat(
            "%s is %dx%d, the frames before it %dx%d: the intrinsics hold for one size "
            "(give one size per run)",
            (*source)->FrameWhere(frame->index), frame->image.cols, frame->image.rows,
            first_size.width, first_size.height));
      }
      FrameToSend s;
      s.frame.image = camera->Prepare(frame->image);
      s.frame.intrinsics = camera->intrinsics;
      s.frame.index = frame->index;
      s.frame.timestamp_us = frame->timestamp_us;
      return std::optional<FrameToSend>(std::move(s));
    }
  };
  Consumer consume = [&](const DepthResult& r) {
    if (absl::Status st = unsent.WriteBefore(r.index); !st.ok()) return st;
    return out.Write(r, (*source)->FrameName(r.index));
  };
  SessionOptions session = f.backend.Session();
  session.request.stabilize = f.stabilize.Options();
  RunOutcome run = RunSession(*backend->first, session, next, consume, progress, nullptr, nullptr,
                              f.skip_to_latest);
  std::string skipped;
  if (latest) {
    skipped = SkippedFrames(latest->skipped() + 1);
    latest.reset();  // its thread reads the source: done before the source is asked below
  }
  // The rows of those after the last answer (after a failed write, the CSV is not kept).
  if (run.write_status.ok()) {
    if (absl::Status st = unsent.WriteBefore(std::numeric_limits<int64_t>::max()); !st.ok()) {
      run.write_status = st;
    }
  }
  WarnIfEndedEarly({(*source)->EndedEarly()}, run);
  return Conclude(run, out, skipped, f.outputs.out_dir, backend->second.where,
                  unsent.Summary("could not be read", "frames"));
}

// ---- image ---------------------------------------------------------------------------------

struct ImageFlags {
  std::vector<std::string> images;
  IntrinsicsFlags intrinsics;
  BackendFlags backend;
  OutputFlags outputs;
};

std::string Stem(const std::string& path) {
  std::string name = path.substr(path.rfind('/') == std::string::npos ? 0 : path.rfind('/') + 1);
  const size_t dot = name.rfind('.');
  return dot == std::string::npos || dot == 0 ? name : name.substr(0, dot);
}

// A directory stands for the images in it (not in its subdirectories), by name: the files
// with an image extension, hidden ones left out. It was refused ("Is a directory").
absl::StatusOr<std::vector<std::string>> ExpandDirectories(const std::vector<std::string>& args) {
  // JPEG's other names (.jpe, .jfif: some cameras and browsers save them) were passed over.
  static const std::set<std::string> kImageExtensions = {
      ".jpg", ".jpeg", ".jpe", ".jfif", ".png", ".webp", ".tif", ".tiff", ".bmp", ".ppm",
      ".pgm",  ".pbm",  ".pnm", ".tga", ".gif", ".jp2", ".j2k"};
  std::vector<std::string> paths;
  for (const std::string& arg : args) {
    std::error_code ec;
    if (!std::filesystem::is_directory(arg, ec)) {
      paths.push_back(arg);
      continue;
    }
    std::vector<std::string> found;
    for (std::filesystem::directory_iterator it(arg, ec), end; !ec && it != end; it.increment(ec)) {
      const std::filesystem::path& p = it->path();
      const std::string name = p.filename().string();
      std::error_code file_ec;
      if (name.empty() || name[0] == '.' || !std::filesystem::is_regular_file(p, file_ec)) continue;
      if (kImageExtensions.count(absl::AsciiStrToLower(p.extension().string())) == 0) continue;
      found.push_back(absl::StrCat(absl::StripSuffix(arg, "/"), "/", name));
    }
    if (ec) {
      return absl::InvalidArgumentError(
          absl::StrCat("cannot list the images in ", arg, ": ", ec.message()));
    }
    if (found.empty()) {
      return absl::InvalidArgumentError(absl::StrCat(
          arg, " is a directory without images in it (.jpg, .png, .webp, .tif, .bmp, ...)"));
    }
    std::sort(found.begin(), found.end());
    paths.insert(paths.end(), found.begin(), found.end());
  }
  return paths;
}

int RunImage(ImageFlags f) {
  auto expanded = ExpandDirectories(f.images);
  if (!expanded.ok()) return Fail(expanded.status());
  f.images = std::move(*expanded);
  std::vector<FileFlag> inputs = {{"the calibration (--calib)", f.intrinsics.calib}};
  for (const std::string& image : f.images) inputs.push_back({"an input image", image});
  if (absl::Status st = f.outputs.Validate(InputFiles(std::move(inputs), f.backend)); !st.ok()) {
    return Fail(st);
  }
  if (absl::Status st = f.backend.Validate(); !st.ok()) return Fail(st);
  if (absl::Status st = f.intrinsics.Validate(); !st.ok()) return Fail(st);
  std::vector<std::string> names;
  std::set<std::string> seen;
  for (const std::string& path : f.images) {
    if (absl::Status st = CheckReadableFile(path, "image"); !st.ok()) return Fail(st);
    names.push_back(Stem(path));
    if (!seen.insert(names.back()).second) {
      return Fail(absl::InvalidArgumentError(absl::StrCat(
          "two images are named ", names.back(), ": their outputs would collide")));
    }
  }
  if (absl::Status st = f.outputs.CreatePlaces(); !st.ok()) return Fail(st);
  auto backend = StartBackend(f.backend);
  if (!backend.ok()) return Fail(backend.status());
  auto outputs = FrameOutputs::Open(f.outputs, 1.0, backend->second.range_domain_upper_bounds_m);
  if (!outputs.ok()) return Fail(outputs.status());

  InstallInterruptHandlers();
  FrameOutputs& out = **outputs;
  size_t at = 0;
  ProgressReporter progress("image", static_cast<int64_t>(f.images.size()));
  UnsentRows unsent(out, progress, [&](int64_t i) { return names[static_cast<size_t>(i)]; });
  std::vector<char> has_row(f.images.size(), 0);  // answered, or noted as not sent
  auto fail_alone = [&](size_t i, absl::Status bad) {
    has_row[i] = 1;
    unsent.Fail(static_cast<int64_t>(i), std::move(bad));
  };
  Producer next = [&]() -> absl::StatusOr<std::optional<FrameToSend>> {
    while (at < f.images.size()) {
      const size_t i = at++;
      // A bad image fails alone: reported, and the others go on.
      absl::Status bad;
      auto image = ReadStill(f.images[i], f.backend.max_frame_pixels);
      if (image.ok()) {
        if (std::string w = ExifOrientationWarning(f.images[i]); !w.empty()) {
          progress.Print(absl::StrCat("sm4depth: warning: ", w));
        }
      }
      std::optional<ResolvedCamera> camera;
      if (!image.ok()) {
        bad = image.status();
      } else if (auto c = f.intrinsics.Resolve(image->size()); !c.ok()) {
        bad = c.status();
      } else {
        camera = std::move(*c);
      }
      if (!bad.ok()) {
        // ReadStill's messages name the file; the camera's do not.
        if (image.ok()) {
          bad = absl::Status(bad.code(), absl::StrCat(f.images[i], ": ", bad.message()));
        }
        fail_alone(i, std::move(bad));
        continue;
      }
      FrameToSend s;
      s.frame.image = camera->Prepare(*image);
      s.frame.intrinsics = camera->intrinsics;
      s.frame.index = static_cast<int64_t>(i);
      return std::optional<FrameToSend>(std::move(s));
    }
    return std::optional<FrameToSend>();
  };
  Consumer consume = [&](const DepthResult& r) {
    has_row[static_cast<size_t>(r.index)] = 1;
    if (absl::Status st = unsent.WriteBefore(r.index); !st.ok()) return st;
    return out.Write(r, names[static_cast<size_t>(r.index)]);
  };
  // A still the session cannot send (its message over the limit: a large photo as raw pixels)
  // fails alone like one that cannot be read; it stopped every image after it.
  Refused refused = [&](const DepthFrame& frame, const absl::Status& why) {
    // The library's advice, with the flag that follows it.
    std::string message(why.message());
    if (absl::IsResourceExhausted(why) && f.backend.transport == "raw") {
      message = absl::StrReplaceAll(
          message, {{"send it PNG-encoded", "send it PNG-encoded with --transport png"}});
    }
    const size_t i = static_cast<size_t>(frame.index);
    fail_alone(i, absl::Status(why.code(), absl::StrCat(f.images[i], ": ", message)));
    return true;
  };
  RunOutcome run = RunSession(*backend->first, f.backend.Session(), next, consume, progress,
                              nullptr, refused);
  // A run that ended early (a lost server, Ctrl-C) still gives every input its row: those it
  // never sent say why. TRAP: of 201 inputs, a server lost part-way left about 50 rows, and
  // the other inputs (a bad file among them) were in neither the CSV nor the summary.
  const absl::Status ended = !run.session_status.ok()
                                 ? run.session_status
                                 : run.interrupted ? absl::CancelledError("interrupted")
                                                   : run.read_status;
  if (!ended.ok()) {
    const absl::Status why(ended.code(), absl::StrCat("not sent: ", ended.message()));
    for (size_t i = 0; i < has_row.size(); ++i) {
      if (!has_row[i]) unsent.Note(static_cast<int64_t>(i), why);
    }
  }
  // The rows of those after the last answer (after a failed write, the CSV is not kept).
  if (run.write_status.ok()) {
    if (absl::Status st = unsent.WriteBefore(std::numeric_limits<int64_t>::max()); !st.ok()) {
      run.write_status = st;
    }
  }
  return Conclude(run, out, "", f.outputs.out_dir, backend->second.where,
                  unsent.Summary("could not be read or sent", "images"));
}

// ---- stereo --------------------------------------------------------------------------------

struct StereoFlags {
  std::string left, right, sbs;
  std::string calib, extrinsics;
  std::string translation_unit = "m";
  std::string reference = "none";
  bool skip_to_latest = false;
  SgbmOptions sgbm;
  SelectionFlags selection;
  BackendFlags backend;
  OutputFlags outputs;
  StabilizeFlags stabilize;
};

// Left and right frames, from two sources or one side-by-side stream.
class StereoPairs {
 public:
  static absl::StatusOr<StereoPairs> Open(const StereoFlags& f) {
    StereoPairs p;
    if (!f.sbs.empty()) {
      auto s = FrameSource::Open(f.sbs, f.selection.Source(f.backend));
      if (!s.ok()) return s.status();
      p.sbs_ = std::move(*s);
      p.left_frames_.emplace(p.sbs_.get(), f.selection.selection);
      return p;
    }
    auto l = FrameSource::Open(f.left, f.selection.Source(f.backend));
    if (!l.ok()) return l.status();
    auto r = FrameSource::Open(f.right, f.selection.Source(f.backend));
    if (!r.ok()) return r.status();
    p.left_ = std::move(*l);
    p.right_ = std::move(*r);
    p.left_frames_.emplace(p.left_.get(), f.selection.selection);
    p.right_frames_.emplace(p.right_.get(), f.selection.selection);
    return p;
  }

  // Every source (both sides, or the side-by-side one).
  std::vector<const FrameSource*> sources() const {
    if (sbs_) return {sbs_.get()};
    return {left_.get(), right_.get()};
  }
  // --skip-to-latest: from here on each side is read on its own thread, which keeps its newest
  // frame; a pair is the newest of each side (two cameras are not synchronised anyway).
  void SkipToLatest(int64_t max_frames) {
    left_latest_ = std::make_unique<LatestFrameReader>(sbs_ ? sbs_.get() : left_.get(),
                                                       max_frames);
    if (!sbs_) right_latest_ = std::make_unique<LatestFrameReader>(right_.get(), max_frames);
  }
  // "skipped 12 frames to keep up with the source" (or "... 12 left and 11 right frames ..."),
  // counting the pair read before the network was ready; "" without --skip-to-latest. Stops
  // the readers: their threads read the sources, which EndedEarly() then asks.
  std::string StopSkipping() {
    if (!left_latest_) return "";
    const int64_t l = left_latest_->skipped() + 1;
    const int64_t r = right_latest_ ? right_latest_->skipped() + 1 : 0;
    left_latest_.reset();
    right_latest_.reset();
    if (sbs_) return SkippedFrames(l);
    return absl::StrFormat("skipped %d left and %d right frames to keep up with the sources", l,
                           r);
  }

  // The next pair, or nullopt when either side ends.
  absl::StatusOr<std::optional<std::pair<SourceFrame, cv::Mat>>> Next() {
    auto l = left_latest_ ? left_latest_->Take() : left_frames_->Next();
    if (!l.ok()) return l.status();
    if (!l->has_value()) {
      if (pairs_ == 0) empty_ = sbs_ ? sbs_.get() : left_.get();
      if (right_frames_) {
        auto r = right_latest_ ? right_latest_->Take() : right_frames_->Next();
        if (r.ok() && r->has_value()) {
          shorter_ = absl::StrFormat("%s ended after %d pairs while %s goes on", left_->name(),
                                     pairs_, right_->name());
        }
      }
      return std::optional<std::pair<SourceFrame, cv::Mat>>();
    }
    SourceFrame left = std::move(**l);
    // A side's unreadable file (an image sequence's) fails its pair alone: the pair comes with
    // that status and no images, and the sides stay in step. It stopped the run, as it once did
    // in video.
    cv::Mat right;
    if (!left.status.ok()) {
      if (right_frames_) {
        auto r = right_latest_ ? right_latest_->Take() : right_frames_->Next();
        if (!r.ok()) return r.status();
        if (!r->has_value()) {
          shorter_ = absl::StrFormat("%s ended after %d pairs while %s goes on", right_->name(),
                                     pairs_, left_->name());
          return std::optional<std::pair<SourceFrame, cv::Mat>>();
        }
      }
      left.image = cv::Mat();
      ++pairs_;
      return std::optional<std::pair<SourceFrame, cv::Mat>>(
          std::make_pair(std::move(left), cv::Mat()));
    }
    if (sbs_) {
      if (left.image.cols % 2 != 0) {
        return absl::InvalidArgumentError(absl::StrCat(
            "side-by-side frames must have an even width (left | right), got ", left.image.cols));
      }
      const int w = left.image.cols / 2;
      right = left.image(cv::Rect(w, 0, w, left.image.rows)).clone();
      left.image = left.image(cv::Rect(0, 0, w, left.image.rows)).clone();
    } else {
      auto r = right_latest_ ? right_latest_->Take() : right_frames_->Next();
      if (!r.ok()) return r.status();
      if (!r->has_value()) {
        if (pairs_ == 0) empty_ = right_.get();
        shorter_ = absl::StrFormat("%s ended after %d pairs while %s goes on", right_->name(),
                                   pairs_, left_->name());
        return std::optional<std::pair<SourceFrame, cv::Mat>>();
      }
      if (!(*r)->status.ok()) {
        left.status = std::move((*r)->status);
        left.image = cv::Mat();
        ++pairs_;
        return std::optional<std::pair<SourceFrame, cv::Mat>>(
            std::make_pair(std::move(left), cv::Mat()));
      }
      right = std::move((*r)->image);
      for (std::string& w : (*r)->warnings) left.warnings.push_back(std::move(w));
      if (right.size() != left.image.size()) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "left and right frames differ in size (%dx%d and %dx%d)", left.image.cols,
            left.image.rows, right.cols, right.rows));
      }
    }
    ++pairs_;
    return std::optional<std::pair<SourceFrame, cv::Mat>>(
        std::make_pair(std::move(left), std::move(right)));
  }

  double fps() const { return (sbs_ ? sbs_ : left_)->fps(); }
  // Why the first Next() gave no pair: the side that gave no frame says. (It used to be the
  // side announcing fewer frames, which named the wrong file when the empty one announced none.)
  absl::Status NoFrames(int64_t start) const {
    return ::sm4depth::cli::NoFrames(*empty_, start);
  }
  int64_t expected() const { return left_frames_->expected(); }
  // After the end: each source that ended before its announced length, and a side that ended
  // before the other (its extra frames have no partner and are not processed).
  std::vector<std::string> EndedEarly() const {
    if (sbs_) return {sbs_->EndedEarly()};
    return {left_->EndedEarly(), right_->EndedEarly(), shorter_};
  }

 private:
  std::unique_ptr<FrameSource> sbs_, left_, right_;
  std::optional<SelectedFrames> left_frames_, right_frames_;
  std::unique_ptr<LatestFrameReader> left_latest_, right_latest_;  // --skip-to-latest
  int64_t pairs_ = 0;
  const FrameSource* empty_ = nullptr;  // the side that ended before the first pair
  std::string shorter_;
};

absl::StatusOr<StereoCalibration> LoadStereoCalibration(const StereoFlags& f, cv::Size eye) {
  if (absl::EndsWith(absl::AsciiStrToLower(f.calib), ".conf")) {
    return ReadZedCalibration(f.calib, eye);
  }
  const double unit = f.translation_unit == "mm" ? 1e-3 : f.translation_unit == "cm" ? 1e-2 : 1.0;
  return ReadStereoCalibration(f.calib, f.extrinsics, unit);
}

int RunStereo(const StereoFlags& f) {
  if (absl::Status st = f.outputs.Validate(InputFiles({{"the left input (--left)", f.left},
                                                       {"the right input (--right)", f.right},
                                                       {"the input (--sbs)", f.sbs},
                                                       {"the calibration (--calib)", f.calib},
                                                       {"--extrinsics", f.extrinsics}},
                                                      f.backend),
                                          f.reference == "sgbm"
                                              ? std::vector<FileFlag>{
                                                    {"the SGBM comparison's metrics.csv",
                                                     f.outputs.out_dir + "/metrics.csv"},
                                                    {"the SGBM comparison's rmse.png",
                                                     f.outputs.out_dir + "/rmse.png"}}
                                              : std::vector<FileFlag>{},
                                          f.reference == "sgbm"
                                              ? std::vector<FileFlag>{
                                                    {"its stereo depth files",
                                                     f.outputs.out_dir + "/reference"}}
                                              : std::vector<FileFlag>{});
      !st.ok()) {
    return Fail(st);
  }
  if (absl::Status st = f.backend.Validate(); !st.ok()) return Fail(st);
  if (f.sbs.empty() == (f.left.empty() || f.right.empty())) {
    return Fail(absl::InvalidArgumentError(
        "give --left and --right, or one side-by-side stream with --sbs"));
  }
  if (f.calib.empty()) {
    return Fail(absl::InvalidArgumentError(
        "no stereo calibration: give --calib (OpenCV M1 D1 M2 D2 R T, with --extrinsics when R "
        "and T are in their own file, or a ZED SN<serial>.conf)"));
  }
  if (f.skip_to_latest) {
    if (absl::Status st = CheckSkipToLatest(f.selection.selection, {}); !st.ok()) return Fail(st);
  }
  auto pairs = StereoPairs::Open(f);
  if (!pairs.ok()) return Fail(pairs.status());
  // Rectification is for the views as the cameras deliver them; frames turned for display
  // would be rectified with a calibration turned against them.
  for (const FrameSource* source : pairs->sources()) {
    if (source->rotation() != 0) {
      return Fail(absl::InvalidArgumentError(absl::StrFormat(
          "%s is turned %d degrees for display (its metadata); stereo needs the views as the "
          "cameras deliver them: remove the rotation (ffmpeg -i IN -c copy -metadata:s:v:0 "
          "rotate=0 OUT)",
          source->name(), source->rotation())));
    }
  }
  if (f.skip_to_latest) {
    if (absl::Status st = CheckSkipToLatest(f.selection.selection, pairs->sources()); !st.ok()) {
      return Fail(st);
    }
  }
  // Pairs with an unreadable file fail alone, also before the first good one.
  std::vector<SourceFrame> unreadable;
  auto first = pairs->Next();
  while (first.ok() && first->has_value() && !(*first)->first.status.ok()) {
    unreadable.push_back(std::move((*first)->first));
    first = pairs->Next();
  }
  if (!first.ok()) return Fail(first.status());
  if (!first->has_value()) {
    if (!unreadable.empty()) {
      return Fail(absl::Status(unreadable.front().status.code(),
                               absl::StrFormat("none of the %d pairs could be read (first: %s)",
                                               unreadable.size(),
                                               unreadable.front().status.message())));
    }
    return Fail(pairs->NoFrames(f.selection.selection.start));
  }
  const cv::Size eye = (*first)->first.image.size();
  auto calibration = LoadStereoCalibration(f, eye);
  if (!calibration.ok()) return Fail(calibration.status());
  auto rectifier = StereoRectifier::Create(*calibration, eye);
  if (!rectifier.ok()) return Fail(rectifier.status());
  const Intrinsics rectified = rectifier->left_intrinsics();
  const bool reference = f.reference == "sgbm";
  if (reference && f.sgbm.num_disparities >= eye.width) {
    return Fail(absl::InvalidArgumentError(absl::StrFormat(
        "--sgbm-disparities %d is not below the frames' width (%d): no disparity could be found",
        f.sgbm.num_disparities, eye.width)));
  }
  if (absl::Status st = f.outputs.CreatePlaces(); !st.ok()) return Fail(st);

  auto backend = StartBackend(f.backend);
  if (!backend.ok()) return Fail(backend.status());
  if (absl::Status st =
          WindowWithinLimit(eye, rectified, backend->second, !f.backend.server.empty());
      !st.ok()) {
    return Fail(st);
  }
  const double fps = pairs->fps() > 0 ? pairs->fps() / f.selection.selection.stride : 0;
  auto outputs = FrameOutputs::Open(f.outputs, fps, backend->second.range_domain_upper_bounds_m,
                                    f.selection.selection.stride);
  if (!outputs.ok()) return Fail(outputs.status());
  const std::string dir = f.outputs.out_dir;
  if (reference) {
    if (absl::Status st = MakeDirectories(dir + "/reference"); !st.ok()) return Fail(st);
  }

  // SGBM runs on the reading thread after each Send, overlapping the network; the results'
  // thread waits for the frame's reference before comparing.
  std::mutex ref_mu;
  std::condition_variable ref_cv;
  std::map<int64_t, absl::StatusOr<cv::Mat>> references;
  std::map<int64_t, cv::Mat> right_views;

  InstallInterruptHandlers();
  FrameOutputs& out = **outputs;
  const FrameSource& named_by = *pairs->sources().front();  // the left side's numbers
  ProgressReporter progress("stereo", pairs->expected());
  UnsentRows unsent(out, progress, [&](int64_t i) { return named_by.FrameName(i); });
  for (SourceFrame& bad : unreadable) {
    unsent.Fail(bad.index, std::move(bad.status), bad.timestamp_us);
  }
  std::optional<std::pair<SourceFrame, cv::Mat>> pending = std::move(**first);
  // --skip-to-latest: the pair read for its size came before the network was ready; from now
  // on the readers keep the newest.
  if (f.skip_to_latest) {
    pending.reset();
    pairs->SkipToLatest(f.selection.selection.max_frames);
  }
  Producer next = [&]() -> absl::StatusOr<std::optional<FrameToSend>> {
    std::optional<std::pair<SourceFrame, cv::Mat>> pair;
    while (true) {
      if (pending) {
        pair = std::move(pending);
        pending.reset();
      } else {
        auto p = pairs->Next();
        if (!p.ok()) return p.status();
        pair = std::move(*p);
      }
      if (!pair || pair->first.status.ok()) break;
      unsent.Fail(pair->first.index, std::move(pair->first.status), pair->first.timestamp_us);
    }
    if (!pair) return std::optional<FrameToSend>();
    for (const std::string& w : pair->first.warnings) {
      progress.Print(absl::StrCat("sm4depth: warning: ", w));
    }
    if (pair->first.image.size() != eye) {
      return absl::InvalidArgumentError(
          absl::StrCat("stereo frame ", pair->first.index, " changes size"));
    }
    cv::Mat left_rect, right_rect;
    rectifier->Rectify(pair->first.image, pair->second, &left_rect, &right_rect);
    if (reference) {
      std::lock_guard<std::mutex> lock(ref_mu);
      right_views[pair->first.index] = right_rect;
    }
    FrameToSend s;
    s.frame.image = left_rect;
    s.frame.intrinsics = rectified;
    s.frame.index = pair->first.index;
    s.frame.timestamp_us = pair->first.timestamp_us;
    return std::optional<FrameToSend>(std::move(s));
  };
  AfterSend after_send = [&](const DepthFrame& frame) {
    if (!reference) return;
    cv::Mat right;
    {
      std::lock_guard<std::mutex> lock(ref_mu);
      right = right_views[frame.index];
      right_views.erase(frame.index);
    }
    auto depth = SgbmDepth(frame.image, right, rectified.fx, rectifier->baseline_m(), f.sgbm);
    {
      std::lock_guard<std::mutex> lock(ref_mu);
      references.emplace(frame.index, std::move(depth));
    }
    ref_cv.notify_all();
  };

  struct MetricsRow {
    int64_t index;
    std::string name;  // of the frame's files (an image sequence's number), as frames.csv has it
    DepthAgreement a;
  };
  std::vector<MetricsRow> rows;
  Consumer consume = [&](const DepthResult& r) -> absl::Status {
    if (absl::Status st = unsent.WriteBefore(r.index); !st.ok()) return st;
    const std::string name = named_by.FrameName(r.index);
    if (absl::Status st = out.Write(r, name); !st.ok()) return st;
    if (!reference) return absl::OkStatus();
    absl::StatusOr<cv::Mat> ref = absl::UnknownError("");
    {
      std::unique_lock<std::mutex> lock(ref_mu);
      ref_cv.wait(lock, [&] { return references.count(r.index) > 0; });
      ref = std::move(references.at(r.index));
      references.erase(r.index);
    }
    if (!ref.ok()) return ref.status();
    if (absl::Status st = WriteDepthFile(absl::StrCat(dir, "/reference/", name, ".exr"),
                                         *ref, DepthFileFormat::kExr);
        !st.ok()) {
      return st;
    }
    if (r.ok()) rows.push_back({r.index, name, CompareDepth(r.depth, *ref, f.sgbm.max_depth_m)});
    return absl::OkStatus();
  };
  SessionOptions session = f.backend.Session();
  session.request.stabilize = f.stabilize.Options();  // of the left view's depth
  RunOutcome run = RunSession(*backend->first, session, next, consume, progress, after_send,
                              nullptr, f.skip_to_latest);
  std::string extra = pairs->StopSkipping();
  // The rows of those after the last answer (after a failed write, the CSV is not kept).
  if (run.write_status.ok()) {
    if (absl::Status st = unsent.WriteBefore(std::numeric_limits<int64_t>::max()); !st.ok()) {
      run.write_status = st;
    }
  }
  WarnIfEndedEarly(pairs->EndedEarly(), run);

  if (reference) {
    // frame: the position in the source; name: its files' (it was only the position, while a
    // sequence from 1 wrote depth/000001.exr for frame 0).
    std::string csv = "frame,name,delta1,abs_rel,rmse,scale_ratio,valid_fraction\n";
    std::vector<int64_t> xs;
    std::vector<double> ys;
    for (const MetricsRow& m : rows) {
      // No pixel to compare (no stereo depth, or none of the network's): the metrics are empty,
      // not 0 (a delta1 of 0 would read as a total disagreement).
      if (m.a.valid_pixels == 0) {
        absl::StrAppendFormat(&csv, "%d,%s,,,,,%.6f\n", m.index, m.name, m.a.valid_fraction);
      } else {
        absl::StrAppendFormat(&csv, "%d,%s,%.6f,%.6f,%.6f,%.6f,%.6f\n", m.index, m.name,
                              m.a.delta1, m.a.abs_rel, m.a.rmse, m.a.scale_ratio,
                              m.a.valid_fraction);
      }
      xs.push_back(m.index);
      ys.push_back(m.a.valid_pixels > 0 ? m.a.rmse : NAN);
    }
    absl::Status st = WriteFileAtomically(dir + "/metrics.csv", csv);
    cv::Mat plot = PlotSeries(xs, ys, "Monocular depth against stereo (SGBM): RMSE per frame",
                              "frame", "RMSE (m)");
    std::vector<uchar> png;
    if (st.ok() && cv::imencode(".png", plot, png)) {
      st = WriteFileAtomically(dir + "/rmse.png",
                               absl::string_view(reinterpret_cast<char*>(png.data()), png.size()));
    }
    if (!st.ok()) return Fail(st);
    extra = absl::StrCat(extra, extra.empty() ? "" : ", ", "metrics.csv ", rows.size(),
                         " rows, rmse.png");
  }
  return Conclude(run, out, extra, dir, backend->second.where,
                  unsent.Summary("could not be read", "pairs"));
}

}  // namespace

std::function<int()> AddVideoCommand(CLI::App& app) {
  auto f = std::make_shared<VideoFlags>();
  CLI::App* cmd = app.add_subcommand(
      "video", "metric depth for every frame of a video file or camera, in order");
  cmd->add_option("IN", f->input, "video file (anything FFmpeg reads) or camera index")
      ->required();
  cmd->add_flag("--skip-to-latest", f->skip_to_latest, kSkipToLatestHelp);
  f->intrinsics.Add(cmd);
  f->selection.Add(cmd);
  f->outputs.Add(cmd, /*with_preview=*/true);
  f->backend.Add(cmd);
  f->stabilize.Add(cmd);
  return [f] { return RunVideo(*f); };
}

std::function<int()> AddImageCommand(CLI::App& app) {
  auto f = std::make_shared<ImageFlags>();
  CLI::App* cmd =
      app.add_subcommand("image", "metric depth for many still images through one session");
  cmd->add_option("IMG", f->images,
                  "images (JPEG, PNG, or another format FFmpeg reads: WebP, TIFF, BMP, ...), or "
                  "directories of them")
      ->required();
  f->intrinsics.Add(cmd);
  f->outputs.Add(cmd, /*with_preview=*/false);
  f->backend.Add(cmd);
  return [f] { return RunImage(*f); };
}

std::function<int()> AddStereoCommand(CLI::App& app) {
  auto f = std::make_shared<StereoFlags>();
  CLI::App* cmd = app.add_subcommand(
      "stereo",
      "metric depth for a stereo pair or camera: rectifies, sends the left view, and optionally "
      "compares with stereo depth (SGBM)");
  auto* l = cmd->add_option("--left", f->left, "left input: file, image sequence (%d) or camera");
  auto* r = cmd->add_option("--right", f->right, "right input, as --left");
  auto* sbs = cmd->add_option("--sbs", f->sbs,
                              "one side-by-side input (left | right halves, as ZED-style UVC "
                              "cameras deliver)");
  sbs->excludes(l)->excludes(r);
  l->needs(r);
  r->needs(l);
  cmd->add_option("--calib", f->calib,
                  "stereo calibration: OpenCV YAML/XML with M1 D1 M2 D2 (and R T), or a ZED "
                  "SN<serial>.conf");
  cmd->add_option("--extrinsics", f->extrinsics,
                  "R and T in their own file (OpenCV stereo_calib's extrinsics.yml)");
  cmd->add_option("--t-unit", f->translation_unit,
                  "unit of T in OpenCV files: m, cm or mm (ZED files say mm themselves)")
      ->check(CLI::IsMember({"m", "cm", "mm"}))
      ->capture_default_str();
  cmd->add_option("--reference", f->reference,
                  "sgbm: also compute stereo depth (OpenCV StereoSGBM) and compare: "
                  "DIR/metrics.csv, DIR/rmse.png, DIR/reference/NNNNNN.exr")
      ->check(CLI::IsMember({"none", "sgbm"}))
      ->capture_default_str();
  cmd->add_option("--sgbm-disparities", f->sgbm.num_disparities,
                  "SGBM disparity range, a multiple of 16 (0: a quarter of the width)")
      ->check(WholeNumberThat("0 or a multiple of 16 up to 4096", "0|16k",
                              [](int64_t v) { return v >= 0 && v <= 4096 && v % 16 == 0; }))
      ->capture_default_str();
  cmd->add_option("--sgbm-block", f->sgbm.block_size, "SGBM block size (odd)")
      ->check(WholeNumberThat("an odd whole number in 1..255", "odd 1..255",
                              [](int64_t v) { return v >= 1 && v <= 255 && v % 2 == 1; }))
      ->capture_default_str();
  cmd->add_option("--max-depth", f->sgbm.max_depth_m,
                  "stereo depth beyond this (metres) is left out of the comparison")
      ->check(NumberAbove(0))
      ->capture_default_str();
  cmd->add_flag("--skip-to-latest", f->skip_to_latest, kSkipToLatestHelp);
  f->selection.Add(cmd);
  f->outputs.Add(cmd, /*with_preview=*/true);
  f->backend.Add(cmd);
  f->stabilize.Add(cmd);
  return [f] { return RunStereo(*f); };
}

}  // namespace sm4depth::cli
