// Where the streaming commands read frames: video files (anything OpenCV's FFmpeg backend
// opens), network streams (a URL FFmpeg opens: rtsp://, http://, tcp://, udp://, srt://...),
// cameras (a device index), still images (ReadStill: JPEG/PNG through the project's one decode
// path, other formats through FFmpeg) and image sequences (a printf pattern such as
// left%02d.jpg or %04d.tif).
#ifndef SM4DEPTH_CLIENT_CLI_FRAME_SOURCE_H_
#define SM4DEPTH_CLIENT_CLI_FRAME_SOURCE_H_

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core/mat.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "sm4depth/limits.h"

namespace sm4depth::cli {

struct SourceFrame {
  cv::Mat image;         // 8-bit BGR
  int64_t index = 0;     // position in the source, 0-based
  int64_t timestamp_us = 0;
  // Not OK: a frame the source has but cannot give (an image sequence's file that is corrupt):
  // no image; it fails alone and the frames after it follow. Its message names the file.
  absl::Status status;
  // To print before the frame is sent (ExifOrientationWarning for the first file of an image
  // sequence, or a still given to video/stereo, that has an orientation turning it).
  std::vector<std::string> warnings;
};

// The name of `-`, a video on standard input, in messages.
inline constexpr char kStandardInputName[] = "standard input";

// FFmpeg's image2 demuxer reads a sequence at 25 frames per second unless told (-framerate).
inline constexpr double kDefaultSequenceFps = 25;

struct SourceOptions {
  // How long a network stream may take to open, and to deliver each next frame. A stream that
  // sends nothing for longer has stalled: Read() fails (UNAVAILABLE, exit 1) rather than
  // ending as if the sender had finished. (Standard input waits while its writer keeps it open,
  // as pipes do; the timeout bounds only its opening.)
  double stream_timeout_s = 10;
  // Stills and image sequences: larger images are refused (--max-frame-pixels).
  int64_t max_still_pixels = kDefaultMaxFramePixels;
  // Image sequences: frames per second (--framerate), for their timestamps and the preview's
  // rate; 0: 25, FFmpeg's image2 default. Given for any other source, Open refuses it.
  double sequence_fps = 0;
};

class FrameSource {
 public:
  // By the spec's form: all digits, a camera; SCHEME://..., a network stream; "-", a video on
  // standard input; with '%' (and no file of that name), an image sequence; .jpg/.jpeg/.png,
  // one still; anything else, a video file. Errors (exit 2): missing, unreadable, not a video;
  // (exit 1) a stream that does not open within options.stream_timeout_s.
  static absl::StatusOr<std::unique_ptr<FrameSource>> Open(const std::string& spec,
                                                           const SourceOptions& options = {});
  virtual ~FrameSource() = default;

  // The next frame, or nullopt at the end. A camera that stops delivering, or a stream that
  // stalls past its timeout, is an error (UNAVAILABLE), not the end: the frames read before it
  // stay good.
  virtual absl::StatusOr<std::optional<SourceFrame>> Read() = 0;
  // Passes over n frames (without decoding where the source allows).
  virtual void Skip(int64_t n) = 0;
  virtual double fps() const = 0;            // 0 when unknown
  virtual int64_t frame_count() const = 0;   // -1 when unknown (cameras, live streams)
  virtual bool live() const { return false; }
  // Degrees (0, 90, 180, 270) by which the frames were turned clockwise from how the video
  // stores them, by its display rotation: the calibration of the camera is for the unturned
  // frames unless its size says otherwise.
  virtual int rotation() const { return 0; }
  // Width / height of a stored pixel (the video's sample aspect ratio): 1 for square pixels;
  // anamorphic video (DV, some broadcast) has others, and --fx/--fy are in stored pixels.
  virtual double sample_aspect() const { return 1; }
  // Once Read() has given the end: why it came before the length the file announces (a video
  // truncated or damaged past some frame), or "" when it did not.
  virtual std::string EndedEarly() const { return ""; }
  // The name of the outputs of the frame at `index` (its position in the source): six digits
  // of the source's own number for it. For an image sequence that is the files' number, so
  // that depth/000001.exr is the depth of 0001.png (FFmpeg numbers extracted frames from 1);
  // for everything else, the position.
  virtual std::string FrameName(int64_t index) const;
  // The frame at `index` as messages name it: "clip.mp4: frame 4", or an image sequence's
  // file ("seq/f5.jpg").
  virtual std::string FrameWhere(int64_t index) const;
  // The spec as messages show it (a URL's password replaced by ***).
  const std::string& name() const { return name_; }

 protected:
  std::string name_;
};

// One still image: JPEG and PNG through the project's one decode path (ReadImageFile, as a
// server decodes them), any other image format FFmpeg reads (WebP, TIFF, BMP, PPM, JPEG 2000,
// ...) through FFmpeg, as `video` reads it. 8-bit BGR, as stored (no EXIF orientation).
// Messages name the file. InvalidArgument: unreadable, corrupt, a video or animation;
// ResourceExhausted: over max_pixels; NotFound: no such file.
absl::StatusOr<cv::Mat> ReadStill(const std::string& path, int64_t max_pixels);

// A warning for a JPEG whose EXIF orientation has viewers show it turned or mirrored (phone
// photos taken upright), which ReadStill does not apply; empty for any other file.
std::string ExifOrientationWarning(const std::string& path);

// --start, --stride, --max-frames over a source: the first frame is source frame `start`, then
// every stride-th; at most max_frames of them (-1: all).
struct FrameSelection {
  int64_t start = 0;
  int64_t stride = 1;
  int64_t max_frames = -1;
};

class SelectedFrames {
 public:
  SelectedFrames(FrameSource* source, FrameSelection selection)
      : source_(source), selection_(selection) {}
  absl::StatusOr<std::optional<SourceFrame>> Next();
  // Frames this selection will give, when the source's length is known; else -1.
  int64_t expected() const;

 private:
  FrameSource* source_;
  FrameSelection selection_;
  int64_t taken_ = 0;
};

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_FRAME_SOURCE_H_
