#include "sm4depth/calibration.h"

#include <CLI/CLI.hpp>

#include <cmath>
#include <filesystem>
#include <limits>
#include <map>
#include <optional>

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "sm4depth/readable_file.h"

namespace sm4depth {
namespace {

absl::Status Bad(const std::string& path, const std::string& why) {
  return absl::InvalidArgumentError(absl::StrCat("calibration ", path, ": ", why));
}

// Opens an OpenCV FileStorage file; FileStorage throws on malformed text.
absl::StatusOr<cv::FileStorage> OpenStorage(const std::string& path) {
  // Checked here: FileStorage would also print its own error line for a missing file, and
  // says only "(buf)" for a directory.
  if (absl::Status st = CheckReadableFile(path, "calibration"); !st.ok()) return st;
  // FileStorage's word for an empty file is "(buf)".
  if (std::error_code ec; std::filesystem::file_size(path, ec) == 0 && !ec) {
    return Bad(path, "the file is empty (an OpenCV YAML/XML calibration was expected)");
  }
  try {
    cv::FileStorage fs(path, cv::FileStorage::READ);
    if (!fs.isOpened()) {
      return absl::InvalidArgumentError(absl::StrCat(
          "cannot read calibration ", path, " (missing, or not OpenCV YAML/XML)"));
    }
    return fs;
  } catch (const cv::Exception& e) {
    return Bad(path, absl::StrCat("not a readable OpenCV YAML/XML file (", e.err, ")"));
  }
}

// The first of `names` that is present, as a CV_64F matrix; nullopt when none is.
absl::StatusOr<std::optional<cv::Mat>> ReadMatrix(const cv::FileStorage& fs,
                                                  const std::string& path,
                                                  std::initializer_list<const char*> names) {
  for (const char* name : names) {
    cv::FileNode node = fs[name];
    if (node.empty() || node.isNone()) continue;
    cv::Mat m;
    try {
      node >> m;
    } catch (const cv::Exception& e) {
      return Bad(path, absl::StrCat(name, " is not a matrix (", e.err, ")"));
    }
    if (m.empty()) return Bad(path, absl::StrCat(name, " is empty or not a matrix"));
    cv::Mat d;
    m.convertTo(d, CV_64F);
    return std::optional<cv::Mat>(d);
  }
  return std::optional<cv::Mat>();
}

absl::Status CheckCameraMatrix(const cv::Mat& k, const std::string& path, const char* what) {
  if (k.rows != 3 || k.cols != 3) {
    return Bad(path, absl::StrCat(what, " is ", k.rows, "x", k.cols, ", not 3x3"));
  }
  const double fx = k.at<double>(0, 0), fy = k.at<double>(1, 1);
  if (!(fx > 0) || !(fy > 0) || !std::isfinite(fx) || !std::isfinite(fy) ||
      !std::isfinite(k.at<double>(0, 2)) || !std::isfinite(k.at<double>(1, 2))) {
    return Bad(path, absl::StrCat(what, " has no positive, finite focal lengths"));
  }
  return absl::OkStatus();
}

cv::Size ReadSize(const cv::FileStorage& fs) {
  int w = 0, h = 0;
  if (!fs["image_width"].empty() && !fs["image_height"].empty()) {
    fs["image_width"] >> w;
    fs["image_height"] >> h;
  } else if (!fs["image_size"].empty()) {
    std::vector<int> s;
    fs["image_size"] >> s;
    if (s.size() == 2) {
      w = s[0];
      h = s[1];
    }
  }
  return w > 0 && h > 0 ? cv::Size(w, h) : cv::Size();
}

absl::StatusOr<cv::Mat> Distortion(std::optional<cv::Mat> d, const std::string& path,
                                   const char* what) {
  if (!d) return cv::Mat();
  cv::Mat row = d->reshape(1, 1);
  if (row.cols != 4 && row.cols != 5 && row.cols != 8 && row.cols != 12 && row.cols != 14) {
    return Bad(path, absl::StrCat(what, " has ", row.cols,
                                  " coefficients (OpenCV takes 4, 5, 8, 12 or 14)"));
  }
  return row.clone();
}

}  // namespace

Intrinsics CameraCalibration::intrinsics() const {
  return Intrinsics(camera_matrix.at<double>(0, 0), camera_matrix.at<double>(1, 1),
                    camera_matrix.at<double>(0, 2), camera_matrix.at<double>(1, 2));
}

bool CameraCalibration::has_distortion() const {
  return !distortion.empty() && cv::countNonZero(distortion != 0) > 0;
}

bool SameAspect(cv::Size a, cv::Size b) {
  const double sx = static_cast<double>(b.width) / a.width;
  const double sy = static_cast<double>(b.height) / a.height;
  return std::abs(sx - sy) <= 0.01 * std::max(sx, sy);
}

absl::StatusOr<CameraCalibration> CameraCalibration::ForImageSize(cv::Size size) const {
  if (image_size.area() == 0 || image_size == size) return *this;
  const double sx = static_cast<double>(size.width) / image_size.width;
  const double sy = static_cast<double>(size.height) / image_size.height;
  if (!SameAspect(image_size, size)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "the calibration is for ", image_size.width, "x", image_size.height,
        " images but the frames are ", size.width, "x", size.height,
        " (another aspect ratio: recalibrate at this resolution)"));
  }
  CameraCalibration c = *this;
  c.camera_matrix = camera_matrix.clone();
  c.camera_matrix.at<double>(0, 0) *= sx;
  c.camera_matrix.at<double>(0, 2) = (camera_matrix.at<double>(0, 2) + 0.5) * sx - 0.5;
  c.camera_matrix.at<double>(1, 1) *= sy;
  c.camera_matrix.at<double>(1, 2) = (camera_matrix.at<double>(1, 2) + 0.5) * sy - 0.5;
  c.image_size = size;
  return c;
}

absl::StatusOr<CameraCalibration> CameraCalibration::Rotated(int degrees, cv::Size stored) const {
  if (degrees % 90 != 0 || degrees < 0 || degrees >= 360) {
    return absl::InvalidArgumentError(
        absl::StrCat("a calibration turns by 0, 90, 180 or 270 degrees, not ", degrees));
  }
  if (degrees == 0) return *this;
  if (camera_matrix.at<double>(0, 1) != 0) {
    return absl::InvalidArgumentError(
        "the calibration's camera matrix is skewed and cannot be turned with the frames: "
        "calibrate on the frames as they are displayed");
  }
  cv::Mat dist;
  if (!distortion.empty()) distortion.reshape(1, 1).convertTo(dist, CV_64F);
  if (dist.total() > 8 && cv::countNonZero(dist.colRange(8, dist.cols) != 0) > 0) {
    return absl::InvalidArgumentError(
        "the calibration has thin-prism or tilt terms, which are not turned with the frames: "
        "calibrate on the frames as they are displayed");
  }
  CameraCalibration c = *this;
  c.camera_matrix = camera_matrix.clone();
  c.distortion = dist;
  cv::Size size = image_size.area() > 0 ? image_size : stored;
  // One quarter turn clockwise at a time: pixel (u, v) of a W x H image goes to (H-1-v, u), so
  // in normalised coordinates x' = -y, y' = x. Then fx' = fy, fy' = fx, cx' = H-1-cy,
  // cy' = cx; r is unchanged (radial terms stay) and Brown's tangential terms become
  // p1' = p2, p2' = -p1. calibration_test checks each turn against projected points.
  for (int turn = 0; turn < degrees / 90; ++turn) {
    cv::Mat& k = c.camera_matrix;
    const double fx = k.at<double>(0, 0), fy = k.at<double>(1, 1);
    const double cx = k.at<double>(0, 2), cy = k.at<double>(1, 2);
    k.at<double>(0, 0) = fy;
    k.at<double>(1, 1) = fx;
    k.at<double>(0, 2) = size.height - 1 - cy;
    k.at<double>(1, 2) = cx;
    if (c.distortion.total() >= 4) {
      double* d = c.distortion.ptr<double>();
      const double p1 = d[2], p2 = d[3];
      d[2] = p2;
      d[3] = -p1;
    }
    size = cv::Size(size.height, size.width);
  }
  if (image_size.area() > 0) c.image_size = size;
  return c;
}

absl::StatusOr<CameraCalibration> ReadCameraCalibration(const std::string& path) {
  auto fs = OpenStorage(path);
  if (!fs.ok()) return fs.status();
  auto k = ReadMatrix(*fs, path, {"camera_matrix", "K", "M1", "K1", "cameraMatrix"});
  if (!k.ok()) return k.status();
  if (!*k) {
    return Bad(path, "no camera matrix (camera_matrix, K, M1 or K1)");
  }
  if (absl::Status st = CheckCameraMatrix(**k, path, "the camera matrix"); !st.ok()) return st;
  auto d = ReadMatrix(*fs, path,
                      {"distortion_coefficients", "D", "D1", "dist_coeffs", "dist", "distCoeffs"});
  if (!d.ok()) return d.status();
  auto dist = Distortion(*d, path, "the distortion");
  if (!dist.ok()) return dist.status();
  CameraCalibration c;
  c.camera_matrix = **k;
  c.distortion = *dist;
  c.image_size = ReadSize(*fs);
  return c;
}

absl::StatusOr<StereoCalibration> ReadStereoCalibration(const std::string& intrinsics_path,
                                                        const std::string& extrinsics_path,
                                                        double translation_unit_m) {
  auto fs = OpenStorage(intrinsics_path);
  if (!fs.ok()) return fs.status();
  StereoCalibration s;
  struct Eye {
    CameraCalibration* out;
    std::initializer_list<const char*> k;
    std::initializer_list<const char*> d;
    const char* what;
  };
  for (const Eye& eye : {Eye{&s.left, {"M1", "K1"}, {"D1"}, "left camera matrix (M1)"},
                         Eye{&s.right, {"M2", "K2"}, {"D2"}, "right camera matrix (M2)"}}) {
    auto k = ReadMatrix(*fs, intrinsics_path, eye.k);
    if (!k.ok()) return k.status();
    if (!*k) return Bad(intrinsics_path, absl::StrCat("no ", eye.what, ": not a stereo calibration"));
    if (absl::Status st = CheckCameraMatrix(**k, intrinsics_path, absl::StrCat("the ", eye.what).c_str());
        !st.ok()) {
      return st;
    }
    auto d = ReadMatrix(*fs, intrinsics_path, eye.d);
    if (!d.ok()) return d.status();
    auto dist = Distortion(*d, intrinsics_path, "the distortion");
    if (!dist.ok()) return dist.status();
    eye.out->camera_matrix = **k;
    eye.out->distortion = *dist;
  }
  s.image_size = ReadSize(*fs);
  const std::string& rt_path = extrinsics_path.empty() ? intrinsics_path : extrinsics_path;
  auto ext = extrinsics_path.empty() ? std::move(fs) : OpenStorage(extrinsics_path);
  if (!ext.ok()) return ext.status();
  auto r = ReadMatrix(*ext, rt_path, {"R"});
  if (!r.ok()) return r.status();
  auto t = ReadMatrix(*ext, rt_path, {"T"});
  if (!t.ok()) return t.status();
  if (!*r || !*t) {
    return Bad(rt_path, extrinsics_path.empty()
                            ? "no R and T (pass the extrinsics file too)"
                            : "no R and T");
  }
  cv::Mat rot = **r;
  if (rot.total() == 3) {
    cv::Mat m;
    cv::Rodrigues(rot.reshape(1, 3), m);
    rot = m;
  }
  if (rot.rows != 3 || rot.cols != 3) return Bad(rt_path, "R is not 3x3 (or a rotation vector)");
  if ((*t)->total() != 3) return Bad(rt_path, "T does not have 3 elements");
  s.R = rot;
  s.T = (*t)->reshape(1, 3) * translation_unit_m;
  if (!(cv::norm(s.T) > 0)) return Bad(rt_path, "T is zero: no baseline");
  s.left.image_size = s.right.image_size = s.image_size;
  return s;
}

absl::StatusOr<StereoCalibration> ReadZedCalibration(const std::string& path, cv::Size eye) {
  if (absl::Status st = CheckReadableFile(path, "ZED calibration"); !st.ok()) return st;
  std::vector<CLI::ConfigItem> items;
  try {
    items = CLI::ConfigINI().from_file(path);
  } catch (const CLI::Error& e) {
    return absl::InvalidArgumentError(
        absl::StrCat("cannot read ZED calibration ", path, ": ", e.what()));
  }
  // section -> key -> value, both as written.
  std::map<std::string, std::map<std::string, std::string>> ini;
  for (const CLI::ConfigItem& item : items) {
    if (item.parents.empty() || item.inputs.size() != 1) continue;
    ini[absl::AsciiStrToUpper(item.parents.front())][absl::AsciiStrToLower(item.name)] =
        item.inputs[0];
  }
  const std::map<std::pair<int, int>, std::string> resolutions = {
      {{2208, 1242}, "2K"},      {{1920, 1080}, "FHD"},     {{1920, 1200}, "FHD1200"},
      {{1280, 720}, "HD"},       {{960, 600}, "SVGA"},      {{672, 376}, "VGA"}};
  auto res = resolutions.find({eye.width, eye.height});
  if (res == resolutions.end()) {
    return Bad(path, absl::StrCat("no ZED resolution is ", eye.width, "x", eye.height,
                                  " per eye (2K, FHD, FHD1200, HD, SVGA, VGA)"));
  }
  const std::string& r = res->second;
  auto number = [&](const std::string& section, const std::string& key,
                    std::optional<double> fallback) -> absl::StatusOr<double> {
    auto s = ini.find(section);
    if (s != ini.end()) {
      auto v = s->second.find(key);
      double x;
      if (v != s->second.end()) {
        if (!absl::SimpleAtod(v->second, &x) || !std::isfinite(x)) {
          return Bad(path, absl::StrCat("[", section, "] ", key, " is not a number"));
        }
        return x;
      }
    }
    if (fallback) return *fallback;
    return Bad(path, absl::StrCat("no ", key, " in [", section, "] (a ZED SN<serial>.conf?)"));
  };
  StereoCalibration s;
  s.image_size = eye;
  for (auto [side, cam] : {std::pair{"LEFT_CAM_", &s.left}, std::pair{"RIGHT_CAM_", &s.right}}) {
    const std::string section = absl::StrCat(side, r);
    double v[9];
    const char* keys[9] = {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"};
    for (int i = 0; i < 9; ++i) {
      auto x = number(section, keys[i], i < 4 ? std::nullopt : std::optional<double>(0.0));
      if (!x.ok()) return x.status();
      v[i] = *x;
    }
    cam->camera_matrix = (cv::Mat_<double>(3, 3) << v[0], 0, v[2], 0, v[1], v[3], 0, 0, 1);
    cam->distortion = (cv::Mat_<double>(1, 5) << v[4], v[5], v[6], v[7], v[8]);
    cam->image_size = eye;
    if (absl::Status st = CheckCameraMatrix(cam->camera_matrix, path, section.c_str()); !st.ok()) {
      return st;
    }
  }
  auto baseline = number("STEREO", "baseline", std::nullopt);
  if (!baseline.ok()) return baseline.status();
  // Per-resolution keys where the file has them, else the plain ones.
  // A per-resolution value that is there but not a number is an error, not a reason to use the
  // plain key (it was, and the rectification came out silently wrong).
  auto stereo = [&](const std::string& key) -> absl::StatusOr<double> {
    constexpr double kAbsent = std::numeric_limits<double>::quiet_NaN();
    auto x = number("STEREO", absl::AsciiStrToLower(absl::StrCat(key, "_", r)), kAbsent);
    if (!x.ok() || !std::isnan(*x)) return x;
    return number("STEREO", absl::AsciiStrToLower(key), 0.0);
  };
  auto ty = stereo("TY"), tz = stereo("TZ"), rx = stereo("RX"), cv_ = stereo("CV"),
       rz = stereo("RZ");
  for (const auto* x : {&ty, &tz, &rx, &cv_, &rz}) {
    if (!x->ok()) return x->status();
  }
  // ZED's convention, as its own OpenCV samples use it: T = (-Baseline, TY, TZ) in millimetres,
  // rotation vector (RX, CV, RZ).
  s.T = (cv::Mat_<double>(3, 1) << -*baseline, *ty, *tz) * 1e-3;
  cv::Mat rvec = (cv::Mat_<double>(3, 1) << *rx, *cv_, *rz);
  cv::Rodrigues(rvec, s.R);
  if (!(cv::norm(s.T) > 0)) return Bad(path, "Baseline is zero");
  return s;
}

}  // namespace sm4depth
