#include "depth_outputs.h"

#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/statvfs.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "sm4depth/atomic_file.h"
#include "sm4depth/depth_encoding.h"
#include "sm4depth/point_cloud.h"
#include "flag_checks.h"

namespace sm4depth::cli {

absl::StatusOr<std::pair<double, double>> ParseDepthRange(const std::string& text) {
  std::vector<std::string> parts = absl::StrSplit(text, ':');
  double lo, hi;
  if (parts.size() != 2 || !absl::SimpleAtod(parts[0], &lo) || !absl::SimpleAtod(parts[1], &hi) ||
      !(lo > 0) || !(hi > lo) || !std::isfinite(hi)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--colorize-range must be MIN:MAX metres with 0 < MIN < MAX, got '", text, "'"));
  }
  return std::make_pair(lo, hi);
}

std::string CsvField(const std::string& s) {
  if (s.find_first_of(",\"\n\r") == std::string::npos) return s;
  std::string q = "\"";
  for (char c : s) {
    if (c == '"') q.push_back('"');
    q.push_back(c == '\n' || c == '\r' ? ' ' : c);
  }
  q.push_back('"');
  return q;
}

void OutputFlags::Add(CLI::App* cmd, bool with_preview) {
  cmd->add_option("--out", out_dir, "output directory (created if missing)")
      ->required()
      ->check(NotEmpty());
  cmd->add_option("--depth-png16", depth_png16,
                  "16-bit PNG depth in DIR/depth/: mm (millimetres, to 65.5 m) or x256 (metres "
                  "x 256, the KITTI convention, to 256 m); 0 = invalid")
      ->check(CLI::IsMember({"mm", "x256"}));
  cmd->add_flag("--depth-exr", depth_exr, "float32 metres as OpenEXR in DIR/depth/");
  if (with_preview) {
    cmd->add_option("--preview", preview,
                    "a video of the input and its colour-mapped depth side by side (.mp4, H.264), "
                    "one fixed depth range for the whole video");
  }
  cmd->add_option("--colorize-range", colorize_range,
                  "MIN:MAX metres of the preview's colour scale (inverse depth, turbo)")
      ->capture_default_str();
  cmd->add_option("--frames-csv", frames_csv,
                  "one row per frame: index, timestamp, range-domain probabilities, median depth, "
                  "timings, status (- for standard output)")
      ->transform(DashIsStdout());
  cmd->add_flag("--mask", mask, "validity masks as PNG in DIR/mask/ (255 = depth from the image)");
  cmd->add_flag("--pointcloud", pointcloud,
                "a coloured point cloud per frame (binary PLY, metres) in DIR/pointcloud/");
}

absl::Status OutputFlags::Validate(const std::vector<FileFlag>& inputs,
                                   const std::vector<FileFlag>& also_written,
                                   const std::vector<FileFlag>& also_filled) const {
  if (auto r = ParseDepthRange(colorize_range); !r.ok()) return r.status();
  if (!preview.empty() && !absl::EndsWith(absl::AsciiStrToLower(preview), ".mp4") &&
      !absl::EndsWith(absl::AsciiStrToLower(preview), ".avi")) {
    return absl::InvalidArgumentError(
        absl::StrCat("--preview ", preview, ": use an .mp4 (or .avi) file"));
  }
  if (depth_png16.empty() && !depth_exr && preview.empty() && frames_csv.empty() && !mask &&
      !pointcloud) {
    return absl::InvalidArgumentError(
        "nothing to write: give any of --depth-png16 mm|x256, --depth-exr, --preview, "
        "--frames-csv, --mask, --pointcloud");
  }
  for (const std::string* file : {&frames_csv, &preview}) {
    struct stat st;
    if (!file->empty() && ::stat(file->c_str(), &st) == 0 && S_ISDIR(st.st_mode)) {
      return absl::InvalidArgumentError(absl::StrCat("cannot write ", *file, ": Is a directory"));
    }
  }
  // The command's own files first, so that a clash names the flag ("--frames-csv X is also
  // the SGBM comparison's metrics.csv").
  std::vector<FileFlag> written = also_written;
  written.push_back({"--frames-csv", frames_csv});
  written.push_back({"--preview", preview});
  if (absl::Status st = DistinctFiles(written, inputs); !st.ok()) return st;
  std::vector<FileFlag> filled = also_filled;
  if (!depth_png16.empty() || depth_exr) filled.push_back({"its depth files", out_dir + "/depth"});
  if (mask) filled.push_back({"its masks", out_dir + "/mask"});
  if (pointcloud) filled.push_back({"its point clouds", out_dir + "/pointcloud"});
  std::vector<FileFlag> named = {{"--frames-csv", frames_csv}, {"--preview", preview}};
  named.insert(named.end(), inputs.begin(), inputs.end());
  return OutsideDirectories(named, filled);
}

absl::Status OutputFlags::CreatePlaces() const {
  if (absl::Status st = MakeDirectories(out_dir); !st.ok()) return st;
  // Whether files can be made in it, before the network loads: a read-only directory that
  // existed was found at the first frame's depth, after the model loaded and a frame ran.
  if (!depth_png16.empty() || depth_exr || mask || pointcloud) {
    std::string probe = absl::StrCat(out_dir, "/.sm4depth-write-check-XXXXXX");
    const int fd = ::mkstemp(probe.data());
    if (fd < 0) {
      const int err = errno;
      const std::string what =
          absl::StrCat("cannot write in ", out_dir, ": ", std::strerror(err));
      return err == ENOSPC || err == EDQUOT || err == EIO ? absl::UnavailableError(what)
                                                            : absl::InvalidArgumentError(what);
    }
    ::close(fd);
    ::unlink(probe.c_str());
  }
  for (const std::string* file : {&frames_csv, &preview}) {
    if (file->empty()) continue;
    if (absl::Status st = CheckWritable(*file); !st.ok()) return st;
  }
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<FrameOutputs>> FrameOutputs::Open(const OutputFlags& flags,
                                                                 double preview_fps,
                                                                 std::vector<float> bounds,
                                                                 int64_t index_step) {
  if (absl::Status st = flags.Validate(); !st.ok()) return st;
  std::unique_ptr<FrameOutputs> o(new FrameOutputs());
  o->flags_ = flags;
  auto range = ParseDepthRange(flags.colorize_range);
  o->min_m_ = range->first;
  o->max_m_ = range->second;
  o->fps_ = preview_fps > 0 && std::isfinite(preview_fps) ? preview_fps : 10.0;
  o->bounds_ = std::move(bounds);
  o->index_step_ = std::max<int64_t>(1, index_step);
  if (absl::Status st = MakeDirectories(flags.out_dir); !st.ok()) return st;
  for (auto [wanted, sub] : {std::pair{!flags.depth_png16.empty() || flags.depth_exr, "depth"},
                             std::pair{flags.mask, "mask"},
                             std::pair{flags.pointcloud, "pointcloud"}}) {
    if (!wanted) continue;
    if (absl::Status st = MakeDirectories(absl::StrCat(flags.out_dir, "/", sub)); !st.ok()) {
      return st;
    }
  }
  if (!flags.frames_csv.empty()) {
    o->csv_tmp_ = TemporaryPathFor(flags.frames_csv);
    errno = 0;
    o->csv_.open(o->csv_tmp_, std::ios::trunc);
    if (!o->csv_) return WriteError(flags.frames_csv, errno);
    std::vector<std::string> cols = {"frame", "name", "timestamp_s", "status"};
    for (float b : o->bounds_) cols.push_back(absl::StrFormat("p_le_%gm", b));
    for (const char* c : {"median_depth_m", "valid_fraction", "preprocess_ms", "queue_ms",
                          "inference_ms", "postprocess_ms", "server_ms", "round_trip_ms",
                          "batch_size", "attempts", "raw_scale_m", "used_scale_m", "reset",
                          "reset_reason", "error"}) {
      cols.push_back(c);
    }
    o->csv_ << absl::StrJoin(cols, ",") << "\n";
  }
  if (!flags.preview.empty()) o->preview_tmp_ = TemporaryPathFor(flags.preview);
  return o;
}

FrameOutputs::~FrameOutputs() {
  if (!closed_) (void)Close();
}

absl::Status FrameOutputs::WritePreviewFrame(const DepthResult& r) {
  const cv::Mat& image = r.image;
  if (image.empty()) return absl::OkStatus();
  cv::Mat depth_view;
  if (r.ok() && r.depth.size() == image.size()) {
    depth_view = ColorizeDepth(r.depth, min_m_, max_m_);
  } else {
    depth_view = cv::Mat(image.size(), CV_8UC3, cv::Scalar(40, 40, 40));
    cv::putText(depth_view, absl::StrCat("no depth: ", absl::StatusCodeToString(r.status.code())),
                {10, depth_view.rows / 2}, cv::FONT_HERSHEY_SIMPLEX, 0.7, {0, 0, 255}, 2,
                cv::LINE_AA);
  }
  cv::putText(depth_view, absl::StrFormat("%g-%g m", min_m_, max_m_), {8, 20},
              cv::FONT_HERSHEY_SIMPLEX, 0.5, {255, 255, 255}, 1, cv::LINE_AA);
  cv::Mat side;
  cv::hconcat(image, depth_view, side);
  if (std::abs(preview_sar_ - 1) > 1e-3) {
    const int width = std::max(2, static_cast<int>(std::lround(side.cols * preview_sar_)));
    cv::resize(side, side, {width, side.rows}, 0, 0, cv::INTER_AREA);
  }
  // H.264 wants even sizes.
  if (side.cols % 2 || side.rows % 2) {
    cv::copyMakeBorder(side, side, 0, side.rows % 2, 0, side.cols % 2, cv::BORDER_CONSTANT);
  }
  if (!preview_.isOpened()) {
    preview_size_ = side.size();
    const bool avi = absl::EndsWith(absl::AsciiStrToLower(flags_.preview), ".avi");
    for (const char* fourcc : avi ? std::vector<const char*>{"MJPG"}
                                  : std::vector<const char*>{"avc1", "mp4v"}) {
      preview_.open(preview_tmp_, cv::CAP_FFMPEG,
                    cv::VideoWriter::fourcc(fourcc[0], fourcc[1], fourcc[2], fourcc[3]), fps_,
                    preview_size_);
      if (preview_.isOpened()) break;
    }
    if (!preview_.isOpened()) {
      return absl::InvalidArgumentError(
          absl::StrCat("cannot write the preview ", flags_.preview, " (no encoder for it)"));
    }
  }
  if (side.size() != preview_size_) cv::resize(side, side, preview_size_);
  // Source frames that were skipped (--skip-to-latest sends only the newest) show the last
  // frame held, so that the preview keeps the source's time: it played the frames sent one
  // after the other, at the source's rate, and ran several times too fast. At most a minute
  // is held (a source whose frame numbers jump).
  if (preview_last_index_ >= 0 && r.index > preview_last_index_) {
    const int64_t gap = (r.index - preview_last_index_) / index_step_ - 1;
    const int64_t hold = std::min<int64_t>(gap, static_cast<int64_t>(std::ceil(fps_ * 60)));
    for (int64_t k = 0; k < hold; ++k) {
      preview_.write(preview_last_);
      ++counts_.preview_frames;
      ++counts_.preview_held;
    }
  }
  preview_.write(side);
  ++counts_.preview_frames;
  preview_last_index_ = r.index;
  preview_last_ = side;
  return absl::OkStatus();
}

absl::Status FrameOutputs::Write(const DepthResult& r, const std::string& name) {
  ++counts_.frames;
  if (!r.ok()) ++counts_.failed;
  const std::string base = flags_.out_dir;
  if (r.ok()) {
    if (!flags_.depth_png16.empty()) {
      const DepthFileFormat f =
          flags_.depth_png16 == "mm" ? DepthFileFormat::kPngMm : DepthFileFormat::kPng256;
      if (absl::Status st = WriteDepthFile(absl::StrCat(base, "/depth/", name, ".png"), r.depth, f);
          !st.ok()) {
        return st;
      }
      ++counts_.depth_png;
    }
    if (flags_.depth_exr) {
      if (absl::Status st = WriteDepthFile(absl::StrCat(base, "/depth/", name, ".exr"), r.depth,
                                           DepthFileFormat::kExr);
          !st.ok()) {
        return st;
      }
      ++counts_.depth_exr;
    }
    if (flags_.mask) {
      std::vector<uchar> png;
      if (!cv::imencode(".png", r.valid_mask, png)) {
        return absl::InternalError("PNG encoding of a mask failed");
      }
      if (absl::Status st = WriteFileAtomically(absl::StrCat(base, "/mask/", name, ".png"),
                                                absl::string_view(reinterpret_cast<char*>(png.data()),
                                                                  png.size()));
          !st.ok()) {
        return st;
      }
      ++counts_.masks;
    }
    if (flags_.pointcloud) {
      const cv::Mat color = r.image.size() == r.depth.size() ? r.image : cv::Mat();
      auto n = WritePointCloudPly(absl::StrCat(base, "/pointcloud/", name, ".ply"), r.depth, color,
                                  r.intrinsics);
      if (!n.ok()) return n.status();
      ++counts_.pointclouds;
    }
  }
  // Frames cancelled by a second Ctrl-C stay out of the preview: it shows what was computed.
  if (!flags_.preview.empty() && !absl::IsCancelled(r.status)) {
    if (absl::Status st = WritePreviewFrame(r); !st.ok()) return st;
  }
  if (csv_.is_open()) {
    std::vector<std::string> f = {absl::StrCat(r.index), CsvField(name),
                                  absl::StrFormat("%.6f", r.timestamp_us / 1e6),
                                  r.ok() ? "ok" : absl::AsciiStrToLower(
                                                      absl::StatusCodeToString(r.status.code()))};
    for (size_t k = 0; k < bounds_.size(); ++k) {
      f.push_back(r.ok() && k < r.range_domain_probabilities.size()
                      ? absl::StrFormat("%.6f", r.range_domain_probabilities[k])
                      : "");
    }
    if (r.ok()) {
      const double valid = r.valid_mask.empty()
                               ? 0.0
                               : static_cast<double>(cv::countNonZero(r.valid_mask)) /
                                     r.valid_mask.total();
      f.push_back(absl::StrFormat("%.4f", r.MedianDepth()));
      f.push_back(absl::StrFormat("%.4f", valid));
    } else {
      f.push_back("");
      f.push_back("");
    }
    const DepthTimings& t = r.timings;
    for (double ms : {t.preprocess_ms, t.queue_ms, t.inference_ms, t.postprocess_ms, t.server_ms,
                      t.round_trip_ms}) {
      f.push_back(absl::StrFormat("%.2f", ms));
    }
    f.push_back(absl::StrCat(t.batch_size));
    f.push_back(absl::StrCat(r.attempts));
    // Video stabilisation: the medians of the network's own bin centres and of those the
    // decoder used, and whether the stabiliser's state was (re)started at this frame.
    if (r.ok() && r.stabilization) {
      const StabilizerReport& s = *r.stabilization;
      f.push_back(absl::StrFormat("%.4f", s.raw_median_m));
      f.push_back(absl::StrFormat("%.4f", s.used_median_m));
      f.push_back(s.reset ? "1" : "0");
      f.push_back(CsvField(s.reset_reason));
    } else {
      f.insert(f.end(), 4, "");
    }
    f.push_back(r.ok() ? "" : CsvField(std::string(r.status.message())));
    errno = 0;
    csv_ << absl::StrJoin(f, ",") << "\n";
    if (!csv_) {
      csv_failed_ = true;
      return WriteError(flags_.frames_csv, errno);
    }
    ++counts_.csv_rows;
  }
  return absl::OkStatus();
}

namespace {

// Why a file under `path` came out short, when the system can tell: its disk is (nearly) full,
// or the process's file size limit (ulimit -f) was reached. 0 when neither.
int WhyShort(const std::string& path) {
  const size_t slash = path.rfind('/');
  const std::string dir = slash == std::string::npos ? "." : path.substr(0, slash + 1);
  struct statvfs fs;
  if (::statvfs(dir.c_str(), &fs) == 0 &&
      static_cast<double>(fs.f_bavail) * static_cast<double>(fs.f_frsize) < (1 << 20)) {
    return ENOSPC;
  }
  struct rlimit limit;
  struct stat st;
  if (::getrlimit(RLIMIT_FSIZE, &limit) == 0 && limit.rlim_cur != RLIM_INFINITY &&
      ::stat(path.c_str(), &st) == 0 && static_cast<rlim_t>(st.st_size) + (1 << 16) >=
                                             limit.rlim_cur) {
    return EFBIG;
  }
  return 0;
}

// Trap: cv::VideoWriter reports no write error. A full disk or a file size limit left a
// truncated preview (an MP4 without its index, which plays not at all) while write() and
// release() said nothing and the run ended "preview N frames", exit 0. So the finished file is
// read back: it must open, hold every frame written, and its last frame must decode. That reads
// the container's index and one group of pictures, not the whole video.
absl::Status CheckPreview(const std::string& file, const std::string& name, int64_t frames) {
  int64_t have = 0;
  bool last = false;
  {
    cv::VideoCapture back(file, cv::CAP_FFMPEG);
    if (back.isOpened()) {
      have = static_cast<int64_t>(back.get(cv::CAP_PROP_FRAME_COUNT));
      if (have == frames && frames > 0 &&
          back.set(cv::CAP_PROP_POS_FRAMES, static_cast<double>(frames - 1))) {
        cv::Mat m;
        last = back.read(m) && !m.empty();
      }
    }
  }
  if (have == frames && last) return absl::OkStatus();
  if (const int err = WhyShort(file); err != 0) {
    return WriteError(absl::StrCat("the preview ", name), err);
  }
  return absl::UnavailableError(absl::StrCat(
      "cannot write the preview ", name, ": the encoded video is incomplete (",
      have == frames ? "its last frame does not decode" : absl::StrCat(have, " of ", frames,
                                                                        " frames read back"),
      ")"));
}

}  // namespace

absl::Status FrameOutputs::Close() {
  if (closed_) return absl::OkStatus();
  closed_ = true;
  absl::Status status;
  if (preview_.isOpened()) {
    preview_.release();  // writes the trailer: the file plays to its last frame
    absl::Status st = CheckPreview(preview_tmp_, flags_.preview, counts_.preview_frames);
    if (st.ok()) st = CommitTemporary(preview_tmp_, flags_.preview);
    if (!st.ok()) {
      std::remove(preview_tmp_.c_str());
      preview_failed_ = true;
    }
    status.Update(st);
  }
  if (csv_.is_open()) {
    errno = 0;
    csv_.close();
    absl::Status st = csv_ ? CommitTemporary(csv_tmp_, flags_.frames_csv)
                           : WriteError(flags_.frames_csv, errno);
    if (!st.ok()) {
      std::remove(csv_tmp_.c_str());
      csv_failed_ = true;
    }
    status.Update(st);
  }
  return status;
}

std::string FrameOutputs::Summary() const {
  std::vector<std::string> parts;
  if (!flags_.depth_png16.empty()) {
    parts.push_back(absl::StrCat(counts_.depth_png, " depth PNG16 (", flags_.depth_png16, ")"));
  }
  if (flags_.depth_exr) parts.push_back(absl::StrCat(counts_.depth_exr, " EXR"));
  if (flags_.mask) parts.push_back(absl::StrCat(counts_.masks, " masks"));
  if (flags_.pointcloud) parts.push_back(absl::StrCat(counts_.pointclouds, " point clouds"));
  // A preview or CSV that failed is not there: the summary says so rather than its count.
  if (!flags_.preview.empty()) {
    parts.push_back(
        preview_failed_ ? std::string("no preview (not written)")
        : counts_.preview_held == 0
            ? absl::StrCat("preview ", counts_.preview_frames, " frames")
            : absl::StrCat("preview ", counts_.preview_frames, " frames (",
                           counts_.preview_held, " of them held over skipped ones)"));
  }
  if (!flags_.frames_csv.empty()) {
    parts.push_back(csv_failed_ ? std::string("no CSV (not written)")
                                : absl::StrCat("CSV ", counts_.csv_rows, " rows"));
  }
  return absl::StrJoin(parts, ", ");
}

}  // namespace sm4depth::cli
