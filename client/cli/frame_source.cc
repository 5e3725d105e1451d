#include "frame_source.h"

#include <sys/stat.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <iterator>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

extern "C" {
#include <libavformat/avformat.h>
}

#include <opencv2/core.hpp>
#include <opencv2/core/version.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/escaping.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "sm4depth/image_decode.h"
#include "interrupt.h"

namespace sm4depth::cli {
namespace {

// "rtsp://user:secret@camera/stream" -> "rtsp://user:***@camera/stream": messages never show
// a stream's password.
std::string WithoutPassword(const std::string& url) {
  const size_t scheme = url.find("://");
  if (scheme == std::string::npos) return url;
  const size_t host = scheme + 3;
  // The user information ends at the authority's last '@' (FFmpeg's reading; a password may
  // hold '@': "admin:p@ss@camera" is user admin, password p@ss).
  const size_t end = std::min(url.find_first_of("/?#", host), url.size());
  const size_t at = url.rfind('@', end - 1);
  if (at == std::string::npos || at < host) return url;
  const size_t colon = url.find(':', host);
  if (colon == std::string::npos || colon > at) return url;
  return url.substr(0, colon + 1) + "***" + url.substr(at);
}

// SCHEME://... with a scheme of letters, digits, '+', '-', '.' (RFC 3986), starting with a
// letter.
bool IsUrl(const std::string& spec) {
  const size_t scheme = spec.find("://");
  if (scheme == std::string::npos || scheme == 0 || !absl::ascii_isalpha(spec[0])) return false;
  return std::all_of(spec.begin(), spec.begin() + static_cast<std::ptrdiff_t>(scheme), [](char c) {
    return absl::ascii_isalnum(c) || c == '+' || c == '-' || c == '.';
  });
}

bool Exists(const std::string& path) {
  struct stat st;
  return ::stat(path.c_str(), &st) == 0;
}

// What a video file's container says of its length, read with libavformat (OpenCV does not
// give it).
struct ContainerFacts {
  bool avi = false;
  double duration_s = 0;  // 0: unknown, or only estimated from the bit rate (MPEG-TS)
};

ContainerFacts ProbeContainer(const std::string& path) {
  ContainerFacts c;
  AVFormatContext* ctx = nullptr;
  // After OpenCV has opened the file: its log callback keeps FFmpeg's lines off stderr.
  if (avformat_open_input(&ctx, path.c_str(), nullptr, nullptr) != 0) return c;
  if (avformat_find_stream_info(ctx, nullptr) >= 0) {
    c.avi = ctx->iformat != nullptr && std::string(ctx->iformat->name) == "avi";
    if (ctx->duration != AV_NOPTS_VALUE && ctx->duration > 0 &&
        ctx->duration_estimation_method != AVFMT_DURATION_FROM_BITRATE) {
      c.duration_s = static_cast<double>(ctx->duration) / AV_TIME_BASE;
    }
  }
  avformat_close_input(&ctx);
  return c;
}

// Why OpenCV could not open a file FFmpeg may still read: a sound file (.mp3, .wav, an .m4a)
// was "not a video FFmpeg can read", which sent users to check their FFmpeg.
std::string WhyNotAVideo(const std::string& path) {
  std::string why = "not a video FFmpeg can read";
  AVFormatContext* ctx = nullptr;
  if (avformat_open_input(&ctx, path.c_str(), nullptr, nullptr) != 0) return why;
  if (avformat_find_stream_info(ctx, nullptr) >= 0 && ctx->nb_streams > 0 &&
      av_find_best_stream(ctx, AVMEDIA_TYPE_VIDEO, -1, -1, nullptr, 0) < 0) {
    const bool audio = av_find_best_stream(ctx, AVMEDIA_TYPE_AUDIO, -1, -1, nullptr, 0) >= 0;
    why = audio ? "it has sound but no video stream" : "it has no video stream";
  }
  avformat_close_input(&ctx);
  return why;
}

class VideoSource : public FrameSource {
 public:
  static absl::StatusOr<std::unique_ptr<FrameSource>> OpenFile(const std::string& path) {
    if (!Exists(path)) return absl::NotFoundError(absl::StrCat("video ", path, ": no such file"));
    if (struct stat st; ::stat(path.c_str(), &st) == 0 && S_ISDIR(st.st_mode)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "video ", path, ": is a directory (for its images give a pattern such as ", path,
          "/%06d.png)"));
    }
    auto s = std::unique_ptr<VideoSource>(new VideoSource());
    s->name_ = path;
    try {
      s->cap_.open(path, cv::CAP_FFMPEG);
    } catch (const cv::Exception&) {
    }
    if (!s->cap_.isOpened()) {
      return absl::InvalidArgumentError(
          absl::StrCat("cannot open video ", path, ": ", WhyNotAVideo(path)));
    }
    s->fps_ = s->cap_.get(cv::CAP_PROP_FPS);
    const double n = s->cap_.get(cv::CAP_PROP_FRAME_COUNT);
    s->count_ = n > 0 ? static_cast<int64_t>(n) : -1;
    s->ReadRotation();
    s->container_ = ProbeContainer(path);
    s->file_ = true;
    return std::unique_ptr<FrameSource>(std::move(s));
  }

  // A network stream: live (its own clock, no announced length) unless it announces a frame
  // count, as a video file served over HTTP does. Standard input ("-", FFmpeg's pipe:0) is a
  // video piped in: its own timestamps, never live.
  // TRAP: FFmpeg's default for a stream that does not answer is to wait without end (an RTSP
  // camera that is off, a TCP port nobody sends to); OpenCV's open and read timeouts bound it.
  // TRAP: after that timeout OpenCV's read fails just as it does at the end of the stream, so
  // a stalled sender (a camera that froze, a dropped link) looked like a finished one: exit 0
  // and a short output. The read's duration tells them apart (Read).
  static absl::StatusOr<std::unique_ptr<FrameSource>> OpenStream(const std::string& url,
                                                                 const SourceOptions& options) {
    auto s = std::unique_ptr<VideoSource>(new VideoSource());
    const bool piped = url == "pipe:0";
    s->name_ = piped ? kStandardInputName : WithoutPassword(url);
    s->timeout_ms_ = static_cast<int>(std::lround(options.stream_timeout_s * 1000));
    const std::vector<int> params = {cv::CAP_PROP_OPEN_TIMEOUT_MSEC, s->timeout_ms_,
                                     cv::CAP_PROP_READ_TIMEOUT_MSEC, s->timeout_ms_};
    const auto asked = std::chrono::steady_clock::now();
    try {
      s->cap_.open(url, cv::CAP_FFMPEG, params);
    } catch (const cv::Exception&) {
    }
    // TRAP: an open whose probing ran into the timeout can still succeed, with the
    // connection's error set for good: the first read then fails at once.
    // TRAP: FFmpeg's pipe reads block without checking the timeout, so standard input is
    // never taken as stalled: a read that ends after a long wait there is its end of file.
    s->detect_stalls_ = !piped;
    s->open_timed_out_ = s->TookTheTimeout(asked);
    if (!s->cap_.isOpened() && piped) {
      return absl::InvalidArgumentError(
          absl::StrFormat("cannot open video from standard input: nothing came within %s, or "
                          "not a video FFmpeg can read from a pipe (give a streamable "
                          "container: matroska, mpegts, nut)",
                          Seconds(s->timeout_ms_)));
    }
    if (!s->cap_.isOpened()) {
      // Unavailable (exit 1, as for a server that cannot be reached): OpenCV does not say
      // why, and a camera that is off now may answer later.
      return absl::UnavailableError(absl::StrFormat(
          "cannot open stream %s: FFmpeg could not read it within %s (unreachable, refused, "
          "or not a stream it knows)",
          s->name_, Seconds(s->timeout_ms_)));
    }
    s->fps_ = s->cap_.get(cv::CAP_PROP_FPS);
    const double n = s->cap_.get(cv::CAP_PROP_FRAME_COUNT);
    s->count_ = n > 0 ? static_cast<int64_t>(n) : -1;
    s->live_ = s->count_ < 0 && !piped;
    s->ReadRotation();
    s->start_ = std::chrono::steady_clock::now();
    return std::unique_ptr<FrameSource>(std::move(s));
  }

  static absl::StatusOr<std::unique_ptr<FrameSource>> OpenCamera(int index) {
    auto s = std::unique_ptr<VideoSource>(new VideoSource());
    s->name_ = absl::StrCat("camera ", index);
    s->live_ = true;
    s->camera_ = true;
    try {
      s->cap_.open(index, cv::CAP_V4L2);
    } catch (const cv::Exception&) {
    }
    if (!s->cap_.isOpened()) {
      return absl::InvalidArgumentError(
          absl::StrCat("cannot open camera ", index, " (no such device, or it is busy)"));
    }
    s->fps_ = s->cap_.get(cv::CAP_PROP_FPS);
    s->start_ = std::chrono::steady_clock::now();
    return std::unique_ptr<FrameSource>(std::move(s));
  }

  absl::StatusOr<std::optional<SourceFrame>> Read() override {
    if (undecodable_ > 0) {
      // A frame that did not decode, before the good one already grabbed (GrabPastDamage).
      --undecodable_;
      SourceFrame bad;
      bad.index = next_++;
      bad.status = absl::InvalidArgumentError(absl::StrCat(
          name_, ": frame ", bad.index, " could not be decoded (damaged); the frames after it "
          "go on"));
      bad.timestamp_us = std::llround(Position(bad.index, 0) * 1000.0);
      return std::optional<SourceFrame>(std::move(bad));
    }
    if (absl::Status st = Stalled(); !st.ok()) return st;
    const auto asked = std::chrono::steady_clock::now();
    if (!grabbed_) {
      if (!GrabPastDamage()) {
        if (absl::Status st = Stalled(); !st.ok()) return st;
        return std::optional<SourceFrame>();
      }
      if (undecodable_ > 0) return Read();  // those first
    }
    grabbed_ = false;
    SourceFrame f;  // a fresh Mat per frame: results keep the frames they were computed from
    if (!cap_.retrieve(f.image) || f.image.empty()) {
      Ended(asked);
      return std::optional<SourceFrame>();
    }
    if (f.image.type() != CV_8UC3) {
      return absl::InvalidArgumentError(
          absl::StrCat(name_, ": frame ", next_, " is not 8-bit colour"));
    }
    Turn(f.image);
    f.index = next_++;
    const double at_ms = Position(f.index, cap_.get(cv::CAP_PROP_POS_MSEC));
    if (live_) {
      f.timestamp_us = std::chrono::duration_cast<std::chrono::microseconds>(
                           std::chrono::steady_clock::now() - start_)
                           .count();
    } else {
      f.timestamp_us = static_cast<int64_t>(std::llround(at_ms * 1000.0));
    }
    return std::optional<SourceFrame>(std::move(f));
  }

  // grab() moves on without decoding: exact frame numbers, unlike seeking to a key frame.
  void Skip(int64_t n) override {
    for (int64_t i = 0; i < n && !ended_; ++i) {
      // A damaged frame is passed over as any other (GrabPastDamage).
      if (undecodable_ > 0) {
        --undecodable_;
        ++next_;
        Position(next_ - 1, 0);
        continue;
      }
      if (!grabbed_) {
        if (!GrabPastDamage()) return;
        if (undecodable_ > 0) {
          --i;
          continue;
        }
      }
      grabbed_ = false;
      ++next_;
      Position(next_ - 1, cap_.get(cv::CAP_PROP_POS_MSEC));
    }
  }
  double fps() const override { return fps_; }
  int64_t frame_count() const override { return count_; }
  bool live() const override { return live_; }
  int rotation() const override { return rotation_; }
  double sample_aspect() const override { return sample_aspect_; }
  // A warning, not an error: every frame that decoded was processed and written, and nothing
  // more can be had from the file.
  // TRAP: OpenCV's count is the container's where it stores one, but estimated from duration x
  // frame rate elsewhere (Matroska, WebM: wrong for a variable frame rate, 12 frames taken for
  // 16), and an MP4's counts the samples an edit list leaves out (`ffmpeg -ss 1 -c copy`: 25
  // shown of 50): good files were called "truncated or damaged". So short of the count is a
  // sign only where the header's count survives a cut (AVI; its index at the end does not,
  // and FFmpeg's duration is then the part that is left); elsewhere the last frame must also
  // end short of the duration the container states (not when it is a bit-rate estimate).
  std::string EndedEarly() const override {
    if (!ended_ || stalled_ || live_ || count_ <= 0) return "";
    if (next_ + std::max<int64_t>(2, count_ / 50) >= count_) return "";
    if (!container_.avi) {
      if (container_.duration_s <= 0) return "";
      const double frame_s = fps_ > 0 ? 1.0 / fps_ : 0;
      const double end_s = last_ms_ / 1000.0 + frame_s;
      if (end_s + std::max(2 * frame_s, 0.02 * container_.duration_s) >= container_.duration_s) {
        return "";
      }
      return absl::StrFormat(
          "%s ended at %.2f s, %d frames in, of the %.2f s it announces: truncated or damaged "
          "from there on",
          name_, end_s, next_, container_.duration_s);
    }
    return absl::StrFormat(
        "%s ended after %d of the %d frames it announces: truncated or damaged from there on",
        name_, next_, count_);
  }

 private:
  // A video's display rotation (a phone's portrait video is stored sideways, with the turn in
  // its metadata): its frames are turned here as FFmpeg and players turn them.
  // TRAP (opencv/opencv#22088): OpenCV 4.6 turns them the wrong way round. Its
  // CAP_PROP_ORIENTATION_META has the sign of FFmpeg's display matrix inverted, and its
  // CAP_PROP_ORIENTATION_AUTO (on by default) follows it, so every portrait phone video came
  // out upside down, to the network and in every output (4.5 read it right; the issue is closed
  // upstream, so later versions are taken to read it right too: the test would tell). So
  // OpenCV's own turn is off and the turn is made here, from META with 4.6's sign undone;
  // VideoCommand.ARotatedVideoIsTurnedAsFFmpegTurnsIt holds it to the ffmpeg tool's.
  void ReadRotation() {
    const double num = cap_.get(cv::CAP_PROP_SAR_NUM), den = cap_.get(cv::CAP_PROP_SAR_DEN);
    if (num > 0 && den > 0 && std::isfinite(num / den)) sample_aspect_ = num / den;
    cap_.set(cv::CAP_PROP_ORIENTATION_AUTO, 0);
    int r = static_cast<int>(std::lround(cap_.get(cv::CAP_PROP_ORIENTATION_META)));
    r = ((r % 360) + 360) % 360;
#if CV_VERSION_MAJOR == 4 && CV_VERSION_MINOR == 6
    r = (360 - r) % 360;
#endif
    rotation_ = r == 90 || r == 180 || r == 270 ? r : 0;
  }
  void Turn(cv::Mat& image) const {
    if (rotation_ == 90) cv::rotate(image, image, cv::ROTATE_90_CLOCKWISE);
    if (rotation_ == 180) cv::rotate(image, image, cv::ROTATE_180);
    if (rotation_ == 270) cv::rotate(image, image, cv::ROTATE_90_COUNTERCLOCKWISE);
  }
  static std::string Seconds(int ms) { return absl::StrFormat("%g s", ms / 1000.0); }

  // The read or grab asked at `asked` failed. A camera never ends by itself; a stream whose
  // read took its whole timeout stalled (OpenCV's interrupt callback gave up; an end of stream
  // comes when the sender closes, without that wait).
  bool TookTheTimeout(std::chrono::steady_clock::time_point asked) const {
    return detect_stalls_ && std::chrono::steady_clock::now() - asked >=
                                  std::chrono::milliseconds(timeout_ms_ - 50);
  }
  void Ended(std::chrono::steady_clock::time_point asked) {
    ended_ = true;
    stalled_ = camera_ || TookTheTimeout(asked) || (next_ == 0 && open_timed_out_);
  }
  absl::Status Stalled() const {
    if (!stalled_) return absl::OkStatus();
    if (camera_) {
      return absl::UnavailableError(absl::StrFormat(
          "%s stopped delivering frames %s (unplugged, or taken by another program)", name_,
          next_ == 0 ? "before its first frame" : absl::StrFormat("after frame %d", next_ - 1)));
    }
    return absl::UnavailableError(absl::StrFormat(
        "%s sent nothing for %s %s: it stalled or the connection dropped (--stream-timeout "
        "waits longer)",
        name_, Seconds(timeout_ms_),
        next_ == 0 ? "before its first frame" : absl::StrFormat("after frame %d", next_ - 1)));
  }

  // Grabs the next frame (grabbed_), past the damaged ones before it (undecodable_); false at
  // the end. A file's frame that does not decode (a damaged MJPEG or ProRes frame) fails alone.
  // TRAP: OpenCV's grab() fails for it just as at the end of the file, and the next grab gives
  // the frame after it: a damaged first frame made a whole video "no frames", and one in the
  // middle ended the run there, while FFmpeg and players skip it. So a file's failed grab is
  // tried again, up to kMaxDamagedInARow times (at the real end each try fails at once).
  // Streams and cameras end or stall where a grab fails (their retries would wait out the
  // timeout).
  static constexpr int64_t kMaxDamagedInARow = 250;
  bool GrabPastDamage() {
    const auto asked = std::chrono::steady_clock::now();
    for (int64_t damaged = 0; damaged <= (file_ ? kMaxDamagedInARow : 0); ++damaged) {
      if (cap_.grab()) {
        undecodable_ = damaged;
        grabbed_ = true;
        return true;
      }
    }
    Ended(asked);
    return false;
  }

  // The position of frame `index` (just read or passed over) in ms, from what OpenCV reports
  // for it (`reported_ms`; 0 for none), kept in last_ms_.
  // TRAP: OpenCV says 0 for a frame without a time: those an MP4's edit list leaves out and,
  // at the end of a file with B-frames, the last frames the decoder gives back. They were
  // placed at index / fps, wrong for a variable frame rate: a phone's video went 2.1 s, 1.0 s,
  // 1.1 s in frames.csv, and its end, taken for 1.2 s of 3.2, was called truncated. Now such
  // a frame comes one frame interval (the last one seen; 1 / fps before any) after the frame
  // before it, so that times never go back.
  double Position(int64_t index, double reported_ms) {
    double at = reported_ms;
    if (index > 0 && !(reported_ms > last_ms_ && std::isfinite(reported_ms))) {
      const double step = last_step_ms_ > 0 ? last_step_ms_ : fps_ > 0 ? 1000.0 / fps_ : 0;
      at = last_ms_ + step * static_cast<double>(index - last_index_);
    } else if (index > last_index_ && last_index_ >= 0 && at > last_ms_) {
      last_step_ms_ = (at - last_ms_) / static_cast<double>(index - last_index_);
    }
    if (index == 0 && !(at >= 0 && std::isfinite(at))) at = 0;
    last_ms_ = at;
    last_index_ = index;
    return at;
  }

  cv::VideoCapture cap_;
  bool file_ = false;  // a file (not a stream or camera): see GrabPastDamage
  int64_t undecodable_ = 0;  // damaged frames grabbed past, not yet given or passed over
  bool grabbed_ = false;     // the frame after them, grabbed and not yet retrieved
  double fps_ = 0;
  int64_t count_ = -1;
  int64_t next_ = 0;
  bool live_ = false;
  int rotation_ = 0;
  double sample_aspect_ = 1;
  ContainerFacts container_;  // files: what the container says of its length
  double last_ms_ = 0;        // the position of the last frame read or passed over (Position)
  int64_t last_index_ = -1;   // its index
  double last_step_ms_ = 0;   // the last interval between frames OpenCV gave times for
  bool camera_ = false;
  int timeout_ms_ = 0;   // streams: OpenCV's open and read timeout; 0 for files and cameras
  bool detect_stalls_ = false;  // network streams: their reads give up at the timeout
  bool open_timed_out_ = false;
  bool ended_ = false;
  bool stalled_ = false;  // ended by a camera's failure or a stream's timeout: an error
  std::chrono::steady_clock::time_point start_;
};

// One still image, or a numbered sequence of them, through the one decode path.
class ImageSource : public FrameSource {
 public:
  static absl::StatusOr<std::unique_ptr<FrameSource>> OpenStill(const std::string& path,
                                                                int64_t max_pixels) {
    if (!Exists(path)) return absl::NotFoundError(absl::StrCat("image ", path, ": no such file"));
    auto s = std::unique_ptr<ImageSource>(new ImageSource());
    s->name_ = path;
    s->paths_ = {path};
    s->max_pixels_ = max_pixels;
    return std::unique_ptr<FrameSource>(std::move(s));
  }

  static absl::StatusOr<std::unique_ptr<FrameSource>> OpenSequence(const std::string& pattern,
                                                                   int64_t max_pixels,
                                                                   double fps) {
    // The pattern goes to snprintf: exactly one integer conversion (%d, %04d, ...), nothing else.
    int conversions = 0;
    for (size_t i = 0; i < pattern.size(); ++i) {
      if (pattern[i] != '%') continue;
      if (i + 1 < pattern.size() && pattern[i + 1] == '%') {
        ++i;
        continue;
      }
      size_t j = i + 1;
      while (j < pattern.size() && absl::ascii_isdigit(pattern[j])) ++j;
      if (j >= pattern.size() || (pattern[j] != 'd' && pattern[j] != 'i' && pattern[j] != 'u') ||
          j - i > 4) {
        return absl::InvalidArgumentError(absl::StrCat(
            "image sequence ", pattern, ": use one number field such as %d or %04d"));
      }
      ++conversions;
      i = j;
    }
    if (conversions != 1) {
      return absl::InvalidArgumentError(absl::StrCat(
          "image sequence ", pattern, ": use exactly one number field such as %d or %04d"));
    }
    auto s = std::unique_ptr<ImageSource>(new ImageSource());
    s->name_ = pattern;
    s->max_pixels_ = max_pixels;
    s->fps_ = fps > 0 ? fps : kDefaultSequenceFps;
    // Numbering starts at any of 0 to 4, as FFmpeg's image2 looks for it (start_number_range;
    // one starting at 2 was refused), and ends at the first missing number.
    auto at = [&](int i) {
      char buf[4096];
      std::snprintf(buf, sizeof(buf), pattern.c_str(), i);
      return std::string(buf);
    };
    int i = 0;
    while (i < 4 && !Exists(at(i))) ++i;
    s->first_number_ = i;
    for (; Exists(at(i)); ++i) s->paths_.push_back(at(i));
    if (s->paths_.empty()) {
      return absl::NotFoundError(absl::StrCat("image sequence ", pattern,
                                              ": no file for any first number from 0 to 4 (",
                                              at(0), " ... ", at(4), ")"));
    }
    // As FFmpeg's image2 does, the sequence stops at a gap; files a little past it are named.
    for (int j = i + 1; j <= i + 100; ++j) {
      if (Exists(at(j))) {
        s->gap_ = absl::StrCat(pattern, " stopped at ", at(i), ", which is missing, but ", at(j),
                               " and maybe more come after it");
        break;
      }
    }
    return std::unique_ptr<FrameSource>(std::move(s));
  }

  absl::StatusOr<std::optional<SourceFrame>> Read() override {
    if (next_ >= static_cast<int64_t>(paths_.size())) return std::optional<SourceFrame>();
    // Its messages name the file (it was named twice: "a.jpg: a.jpg: truncated JPEG"). A file
    // that cannot be read fails alone (it stopped the run, and the good files after it were
    // not processed; FFmpeg's image2 skips it with a warning).
    auto image = ReadStill(paths_[next_], max_pixels_);
    SourceFrame f;
    if (image.ok()) {
      f.image = std::move(*image);
      // TRAP: only `image` and `infer` warned, so a sequence of phone photos taken upright
      // came out turned without a word. Once per source: its files come from one camera.
      if (!warned_orientation_) {
        if (std::string w = ExifOrientationWarning(paths_[next_]); !w.empty()) {
          warned_orientation_ = true;
          if (paths_.size() > 1) w += " (the sequence's later files are not checked)";
          f.warnings.push_back(std::move(w));
        }
      }
    } else {
      f.status = image.status();
    }
    f.index = next_++;
    // As FFmpeg's image2 times them: the n-th file at n / framerate. (Every frame of a sequence
    // had timestamp 0 in frames.csv, and the preview ran at the fallback 10 fps.)
    if (fps_ > 0) f.timestamp_us = static_cast<int64_t>(std::llround(f.index * 1e6 / fps_));
    return std::optional<SourceFrame>(std::move(f));
  }
  void Skip(int64_t n) override { next_ += n; }
  double fps() const override { return fps_; }
  int64_t frame_count() const override { return static_cast<int64_t>(paths_.size()); }
  std::string EndedEarly() const override {
    return next_ >= static_cast<int64_t>(paths_.size()) ? gap_ : "";
  }
  std::string FrameName(int64_t index) const override {
    return FrameSource::FrameName(first_number_ + index);
  }
  std::string FrameWhere(int64_t index) const override {
    return index >= 0 && index < static_cast<int64_t>(paths_.size())
               ? paths_[static_cast<size_t>(index)]
               : FrameSource::FrameWhere(index);
  }

 private:
  std::vector<std::string> paths_;
  int64_t first_number_ = 0;  // a sequence's first file's number: 0 to 4
  int64_t max_pixels_ = kDefaultMaxFramePixels;
  double fps_ = 0;  // a sequence's --framerate; 0 for a still
  int64_t next_ = 0;
  std::string gap_;  // a numbered file after the one that is missing
  bool warned_orientation_ = false;
};

// A source whose reads can block without end (a network stream, standard input, a camera),
// read on a thread of its own so that Ctrl-C is heard while it waits.
// TRAP: the read ran on the command's thread, inside FFmpeg, which only gives up at the stream's
// read timeout (and never on a pipe): Ctrl-C, even twice, did nothing until the sender sent
// again or the timeout passed (61 s with --stream-timeout 60; a pipe held open, for ever).
// Now an interrupt ends the wait at once (CANCELLED): the read in progress is abandoned, its
// thread left to finish with the source it owns (the process is about to exit), and every later
// read is CANCELLED too.
class InterruptibleReads : public FrameSource {
 public:
  explicit InterruptibleReads(std::unique_ptr<FrameSource> inner)
      : state_(std::make_shared<State>()) {
    name_ = inner->name();
    state_->inner = std::move(inner);
    worker_ = std::thread([state = state_] { Work(*state); });
  }
  ~InterruptibleReads() override {
    {
      std::lock_guard<std::mutex> lock(state_->mu);
      state_->stop = true;
    }
    state_->cv.notify_all();
    // A read still blocked keeps the thread; it owns the state (and the source) through its
    // own reference.
    if (abandoned_) {
      worker_.detach();
    } else {
      worker_.join();
    }
  }

  absl::StatusOr<std::optional<SourceFrame>> Read() override {
    if (!Run(Job::kRead, 0)) return Interrupted();
    std::lock_guard<std::mutex> lock(state_->mu);
    return std::move(state_->result);
  }
  void Skip(int64_t n) override {
    if (n > 0) (void)Run(Job::kSkip, n);
  }
  double fps() const override { return state_->inner->fps(); }
  int64_t frame_count() const override { return state_->inner->frame_count(); }
  bool live() const override { return state_->inner->live(); }
  int rotation() const override { return state_->inner->rotation(); }
  double sample_aspect() const override { return state_->inner->sample_aspect(); }
  std::string EndedEarly() const override {
    return abandoned_ ? std::string() : state_->inner->EndedEarly();
  }
  std::string FrameName(int64_t index) const override {
    return state_->inner->FrameName(index);
  }
  std::string FrameWhere(int64_t index) const override {
    return state_->inner->FrameWhere(index);
  }

 private:
  enum class Job { kNone, kRead, kSkip };
  struct State {
    std::unique_ptr<FrameSource> inner;
    std::mutex mu;
    std::condition_variable cv;
    Job job = Job::kNone;
    int64_t skip = 0;
    bool stop = false;
    absl::StatusOr<std::optional<SourceFrame>> result;
  };

  static void Work(State& s) {
    std::unique_lock<std::mutex> lock(s.mu);
    while (true) {
      s.cv.wait(lock, [&] { return s.stop || s.job != Job::kNone; });
      if (s.stop) return;
      const Job job = s.job;
      const int64_t n = s.skip;
      lock.unlock();
      absl::StatusOr<std::optional<SourceFrame>> r = std::optional<SourceFrame>();
      if (job == Job::kRead) {
        r = s.inner->Read();
      } else {
        s.inner->Skip(n);
      }
      lock.lock();
      s.result = std::move(r);
      s.job = Job::kNone;
      s.cv.notify_all();
    }
  }

  // Has the worker do `job` and waits for it: false if an interrupt came first.
  bool Run(Job job, int64_t n) {
    if (abandoned_ || InterruptCount() > 0) return false;  // the worker is idle (or lost)
    std::unique_lock<std::mutex> lock(state_->mu);
    state_->job = job;
    state_->skip = n;
    state_->cv.notify_all();
    while (!state_->cv.wait_for(lock, std::chrono::milliseconds(50),
                                [&] { return state_->job == Job::kNone; })) {
      if (InterruptCount() > 0) {
        abandoned_ = true;
        return false;
      }
    }
    return true;
  }
  absl::Status Interrupted() const {
    return absl::CancelledError(absl::StrCat("interrupted while waiting for ", name_));
  }

  std::shared_ptr<State> state_;
  std::thread worker_;
  bool abandoned_ = false;  // a read was left blocked: later reads are CANCELLED
};

}  // namespace

absl::StatusOr<std::unique_ptr<FrameSource>> Interruptible(
    absl::StatusOr<std::unique_ptr<FrameSource>> source) {
  if (!source.ok()) return source;
  return std::unique_ptr<FrameSource>(new InterruptibleReads(std::move(*source)));
}

absl::StatusOr<cv::Mat> ReadStillWithin(const std::string& path, int64_t max_pixels);

absl::StatusOr<cv::Mat> ReadStill(const std::string& path, int64_t max_pixels) {
  auto image = ReadStillWithin(path, max_pixels);
  if (absl::IsResourceExhausted(image.status())) {
    return absl::ResourceExhaustedError(
        absl::StrCat(image.status().message(), " (--max-frame-pixels raises it)"));
  }
  return image;
}

// TRAP: the pixels stay as stored, as the authors' loading (PIL, no exif_transpose) reads them
// and as the intrinsics of the stored grid mean them; but a phone photo taken upright is
// stored on its side with an EXIF orientation, so its depth came out turned from the photo
// the user sees, without a word. OpenCV reads the tag (no EXIF parser of our own): the file
// decoded at 1/8 size with and without it applied differs exactly when it turns or mirrors.
std::string ExifOrientationWarning(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const absl::string_view view(bytes.data(), bytes.size());
  if (SniffImageCodec(view) != ImageCodec::kJpeg || !absl::StrContains(view.substr(0, 1 << 16),
                                                                        "Exif")) {
    return "";
  }
  cv::Mat stored, shown;
  try {
    const cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8UC1, bytes.data());
    stored = cv::imdecode(buf, cv::IMREAD_REDUCED_GRAYSCALE_8 | cv::IMREAD_IGNORE_ORIENTATION);
    shown = cv::imdecode(buf, cv::IMREAD_REDUCED_GRAYSCALE_8);
  } catch (const cv::Exception&) {
    return "";
  }
  auto header = ReadImageHeader(view);
  if (stored.empty() || shown.empty() || !header.ok()) return "";
  const bool turned = stored.size() != shown.size();
  if (!turned && cv::norm(stored, shown, cv::NORM_INF) == 0) return "";
  return absl::StrCat(path, " has an EXIF orientation: viewers show it ",
                      turned ? "turned a quarter turn" : "turned half a turn or mirrored",
                      " from its stored ", header->width, "x", header->height,
                      " pixels; its depth is for the pixels as stored (as the authors' loading "
                      "reads them), and so are --fx/--fy (for depth as shown, turn the file "
                      "itself first: exiftran -ai or jhead -autorot)");
}

// An animated PNG (APNG): an acTL chunk before the first IDAT. TRAP: libpng reads its default
// image and says nothing, so `infer anim.png` took its first frame as a still, and `video
// anim.png` gave one frame where `video anim.apng` gave them all (FFmpeg's apng demuxer).
bool IsAnimatedPng(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  char signature[8];
  if (!in.read(signature, 8) || std::memcmp(signature, "\x89PNG\r\n\x1a\n", 8) != 0) return false;
  for (int chunks = 0; chunks < 64; ++chunks) {
    unsigned char header[8];
    if (!in.read(reinterpret_cast<char*>(header), 8)) return false;
    const uint32_t length = (uint32_t{header[0]} << 24) | (uint32_t{header[1]} << 16) |
                            (uint32_t{header[2]} << 8) | uint32_t{header[3]};
    const std::string type(reinterpret_cast<const char*>(header + 4), 4);
    if (type == "acTL") return true;
    if (type == "IDAT" || type == "IEND") return false;
    if (!in.seekg(static_cast<std::streamoff>(length) + 4, std::ios::cur)) return false;
  }
  return false;
}

absl::StatusOr<cv::Mat> ReadStillWithin(const std::string& path, int64_t max_pixels) {
  if (IsAnimatedPng(path)) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": an animated PNG, not a still (give it to sm4depth video)"));
  }
  std::string head(32, '\0');
  {
    std::ifstream in(path, std::ios::binary);
    in.read(head.data(), static_cast<std::streamsize>(head.size()));
    head.resize(in ? head.size() : static_cast<size_t>(std::max<std::streamsize>(in.gcount(), 0)));
  }
  // JPEG and PNG (and what cannot be read at all, for its message): the one decode path.
  if (head.empty() || SniffImageCodec(head) != ImageCodec::kUnknown) {
    return ReadImageFile(path, max_pixels);
  }
  // Another format: FFmpeg's decoders, as `video` reads such a still (OpenCV's imread printed
  // its own lines on stderr for a truncated BMP, PPM, JPEG 2000 or HDR, and wrote temporary
  // files for some formats). Exact for formats that store RGB (BMP, PPM, lossless WebP,
  // RGB TIFF); those that store YCbCr (lossy WebP, some TIFF) go through FFmpeg's conversion.
  cv::VideoCapture cap;
  cv::Mat image, second;
  bool read = false, more = false;
  try {
    read = cap.open(path, cv::CAP_FFMPEG) && cap.read(image) && !image.empty();
    more = read && cap.read(second);
  } catch (const cv::Exception&) {
    read = false;
  }
  if (!read) {
    // An animated WebP (the VP8X header's animation flag) is valid, but FFmpeg 5.1's decoder
    // does not take animations: it was called "corrupt or truncated".
    if (head.size() >= 21 && head.compare(0, 4, "RIFF") == 0 &&
        head.compare(8, 8, "WEBPVP8X") == 0 && (static_cast<unsigned char>(head[20]) & 0x02)) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": an animated WebP, which this FFmpeg cannot decode (give its frames as stills: "
          "webpmux -get frame N ", path, " -o frameN.webp, from the webp package)"));
    }
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": neither JPEG nor PNG, and FFmpeg cannot decode it (unknown format, corrupt or "
        "truncated; first bytes: ", absl::BytesToHexString(head.substr(0, 8)), ")"));
  }
  if (more) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": a video or animation, not a still (give it to sm4depth video)"));
  }
  if (static_cast<int64_t>(image.total()) > max_pixels) {
    return absl::ResourceExhaustedError(absl::StrCat(path, ": ", image.cols, "x", image.rows,
                                                     " = ", image.total(), " pixels, over the ",
                                                     max_pixels, "-pixel limit"));
  }
  return image;
}

std::string FrameSource::FrameName(int64_t index) const {
  return absl::StrFormat("%06d", index);
}

std::string FrameSource::FrameWhere(int64_t index) const {
  return absl::StrCat(name_, ": frame ", index);
}

absl::StatusOr<std::unique_ptr<FrameSource>> FrameSource::Open(const std::string& spec,
                                                               const SourceOptions& options) {
  if (spec.empty()) return absl::InvalidArgumentError("no input given");
  // A file that is there is that file, '%' in its name or not (my%20clip.mp4, as browsers save
  // it, was taken for a pattern and refused).
  const bool sequence =
      !IsUrl(spec) && spec != "-" && absl::StrContains(spec, '%') && !Exists(spec);
  if (options.sequence_fps > 0 && !sequence) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--framerate is for image sequences (a pattern such as frames/%06d.png); ", spec,
        " is not one and has its own timing"));
  }
  int camera = 0;
  if (std::all_of(spec.begin(), spec.end(), [](char c) { return absl::ascii_isdigit(c); }) &&
      absl::SimpleAtoi(spec, &camera)) {
    return Interruptible(VideoSource::OpenCamera(camera));
  }
  if (IsUrl(spec)) return Interruptible(VideoSource::OpenStream(spec, options));
  if (spec == "-") return Interruptible(VideoSource::OpenStream("pipe:0", options));
  if (sequence) {
    return ImageSource::OpenSequence(spec, options.max_still_pixels, options.sequence_fps);
  }
  const std::string lower = absl::AsciiStrToLower(spec);
  if (absl::EndsWith(lower, ".jpg") || absl::EndsWith(lower, ".jpeg") ||
      (absl::EndsWith(lower, ".png") && !IsAnimatedPng(spec))) {
    return ImageSource::OpenStill(spec, options.max_still_pixels);
  }
  return VideoSource::OpenFile(spec);
}

absl::StatusOr<std::optional<SourceFrame>> SelectedFrames::Next() {
  if (selection_.max_frames >= 0 && taken_ >= selection_.max_frames) {
    return std::optional<SourceFrame>();
  }
  source_->Skip(taken_ == 0 ? selection_.start : selection_.stride - 1);
  auto f = source_->Read();
  if (f.ok() && f->has_value()) ++taken_;
  return f;
}

int64_t SelectedFrames::expected() const {
  const int64_t n = source_->frame_count();
  int64_t e = -1;
  if (n >= 0) e = n <= selection_.start ? 0 : (n - selection_.start + selection_.stride - 1) /
                                                  selection_.stride;
  if (selection_.max_frames >= 0) e = e < 0 ? selection_.max_frames : std::min(e, selection_.max_frames);
  return e;
}

}  // namespace sm4depth::cli
