// The files a streaming command writes for each answered frame, shared by image, video and
// stereo: DIR/depth/NAME.png (16-bit, mm or x256) and .exr (float32 metres), DIR/mask/NAME.png,
// DIR/pointcloud/NAME.ply, a side-by-side preview video with one fixed depth range for the whole
// run, and a CSV row per frame. Every file appears complete under its final name or not at all:
// per-frame files are written atomically; the preview and the CSV are written under temporary
// names and renamed by Close().
#ifndef SM4DEPTH_CLIENT_CLI_DEPTH_OUTPUTS_H_
#define SM4DEPTH_CLIENT_CLI_DEPTH_OUTPUTS_H_

#include <CLI/CLI.hpp>

#include <cmath>
#include <cstdint>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include <opencv2/videoio.hpp>

#include "absl/status/statusor.h"
#include "flag_checks.h"
#include "sm4depth/client.h"

namespace sm4depth::cli {

struct OutputFlags {
  std::string out_dir;
  std::string depth_png16;  // "", "mm" or "x256"
  bool depth_exr = false;
  std::string preview;      // .mp4 (or .avi)
  std::string colorize_range = "0.5:80";
  std::string frames_csv;
  bool mask = false;
  bool pointcloud = false;

  void Add(CLI::App* cmd, bool with_preview);
  // Bad values, "nothing to write", and --frames-csv or --preview on the same file as each
  // other, as one of the command's inputs or as a file the command also writes
  // (`also_written`: stereo's metrics.csv), and any of them in a directory the run fills with
  // per-frame files (DIR/depth, DIR/mask, DIR/pointcloud and `also_filled`), as
  // InvalidArgument.
  absl::Status Validate(const std::vector<FileFlag>& inputs = {},
                        const std::vector<FileFlag>& also_written = {},
                        const std::vector<FileFlag>& also_filled = {}) const;
  // Creates --out and checks that the single files (--frames-csv, --preview) can be written
  // there, before a network loads or a server is reached for nothing.
  absl::Status CreatePlaces() const;
};

struct OutputCounts {
  int64_t frames = 0;   // results handled
  int64_t failed = 0;   // results without depth
  int64_t depth_png = 0, depth_exr = 0, masks = 0, pointclouds = 0;
  int64_t preview_frames = 0, csv_rows = 0;
  int64_t preview_held = 0;  // of preview_frames: a frame held over skipped source frames
};

class FrameOutputs {
 public:
  // upper_bounds: the model's range-domain bounds (the CSV's probability columns).
  // index_step: source frames between two frames sent (--stride), so that the preview, at
  // preview_fps, holds a frame over source frames that were skipped (--skip-to-latest) and
  // keeps the source's time.
  static absl::StatusOr<std::unique_ptr<FrameOutputs>> Open(const OutputFlags& flags,
                                                            double preview_fps,
                                                            std::vector<float> upper_bounds,
                                                            int64_t index_step = 1);
  ~FrameOutputs();

  // The source's pixel aspect (width / height of one pixel): an anamorphic video's preview is
  // stretched to square pixels, as players show the source. (OpenCV's writer cannot tag a
  // sample aspect ratio, and the preview played 720x480 16:9 video at 3:2.)
  void SetPreviewSampleAspect(double sar) {
    if (sar > 0 && std::isfinite(sar)) preview_sar_ = sar;
  }
  // One result's files. name: the files' stem (NNNNNN, or an image's name).
  absl::Status Write(const DepthResult& result, const std::string& name);
  // Finishes the preview and the CSV and gives them their final names.
  absl::Status Close();
  const OutputCounts& counts() const { return counts_; }
  // "24 depth PNG16, 24 EXR, preview 24 frames, CSV 24 rows"
  std::string Summary() const;

 private:
  FrameOutputs() = default;
  absl::Status WritePreviewFrame(const DepthResult& result);

  OutputFlags flags_;
  double min_m_ = 0.5, max_m_ = 80;
  double fps_ = 10;
  double preview_sar_ = 1;
  std::vector<float> bounds_;
  cv::VideoWriter preview_;
  std::string preview_tmp_;
  cv::Size preview_size_;
  int64_t index_step_ = 1;
  int64_t preview_last_index_ = -1;
  cv::Mat preview_last_;  // the last frame written, held over the skipped ones
  std::ofstream csv_;
  std::string csv_tmp_;
  bool closed_ = false;
  bool preview_failed_ = false, csv_failed_ = false;  // not written: Close() removed them
  OutputCounts counts_;
};

// "MIN:MAX" metres with 0 < MIN < MAX.
absl::StatusOr<std::pair<double, double>> ParseDepthRange(const std::string& text);

// A CSV field, quoted when it needs to be.
std::string CsvField(const std::string& s);

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_DEPTH_OUTPUTS_H_
