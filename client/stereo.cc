#include "sm4depth/stereo.h"

#include <algorithm>
#include <cmath>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace sm4depth {

absl::StatusOr<StereoRectifier> StereoRectifier::Create(const StereoCalibration& calibration,
                                                        cv::Size size) {
  if (size.width <= 0 || size.height <= 0) {
    return absl::InvalidArgumentError("stereo images are empty");
  }
  CameraCalibration left = calibration.left, right = calibration.right;
  if (left.image_size.area() == 0) left.image_size = calibration.image_size;
  if (right.image_size.area() == 0) right.image_size = calibration.image_size;
  auto l = left.ForImageSize(size);
  if (!l.ok()) return l.status();
  auto r = right.ForImageSize(size);
  if (!r.ok()) return r.status();
  StereoRectifier out;
  out.size_ = size;
  cv::Mat r1, r2, p2, q;
  try {
    // alpha 0: the rectified views hold image pixels only (no black borders to compare).
    cv::stereoRectify(l->camera_matrix, l->distortion, r->camera_matrix, r->distortion, size,
                      calibration.R, calibration.T, r1, r2, out.p1_, p2, q,
                      cv::CALIB_ZERO_DISPARITY, 0.0, size);
    cv::initUndistortRectifyMap(l->camera_matrix, l->distortion, r1, out.p1_, size, CV_32FC1,
                                out.left_x_, out.left_y_);
    cv::initUndistortRectifyMap(r->camera_matrix, r->distortion, r2, p2, size, CV_32FC1,
                                out.right_x_, out.right_y_);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("stereo rectification failed: ", e.err));
  }
  // P2 = [f 0 cx' Tx*f; ...]: the rectified baseline is -Tx.
  out.baseline_m_ = std::abs(p2.at<double>(0, 3) / p2.at<double>(0, 0));
  if (!(out.baseline_m_ > 0) || !std::isfinite(out.baseline_m_) ||
      !(out.p1_.at<double>(0, 0) > 0)) {
    return absl::InvalidArgumentError("stereo rectification gave no usable baseline");
  }
  return out;
}

void StereoRectifier::Rectify(const cv::Mat& left, const cv::Mat& right, cv::Mat* left_out,
                              cv::Mat* right_out) const {
  cv::remap(left, *left_out, left_x_, left_y_, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
  cv::remap(right, *right_out, right_x_, right_y_, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
}

Intrinsics StereoRectifier::left_intrinsics() const {
  return Intrinsics(p1_.at<double>(0, 0), p1_.at<double>(1, 1), p1_.at<double>(0, 2),
                    p1_.at<double>(1, 2));
}

absl::StatusOr<cv::Mat> SgbmDepth(const cv::Mat& left, const cv::Mat& right, double fx,
                                  double baseline_m, const SgbmOptions& o) {
  if (left.empty() || left.size() != right.size() || left.type() != right.type()) {
    return absl::InvalidArgumentError("SGBM needs two rectified images of one size and type");
  }
  int disparities = o.num_disparities;
  if (disparities == 0) disparities = std::max(16, (left.cols / 4 + 15) / 16 * 16);
  if (disparities % 16 != 0 || disparities < 16) {
    return absl::InvalidArgumentError(
        absl::StrCat("SGBM disparities must be a positive multiple of 16, got ", disparities));
  }
  if (disparities >= left.cols) {
    return absl::InvalidArgumentError(absl::StrCat("SGBM disparities (", disparities,
                                                   ") must be below the image width (",
                                                   left.cols, ")"));
  }
  if (o.block_size < 1 || o.block_size % 2 == 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("SGBM block size must be odd, got ", o.block_size));
  }
  cv::Mat gl = left, gr = right;
  if (left.channels() == 3) {
    cv::cvtColor(left, gl, cv::COLOR_BGR2GRAY);
    cv::cvtColor(right, gr, cv::COLOR_BGR2GRAY);
  }
  const int area = o.block_size * o.block_size;
  cv::Ptr<cv::StereoSGBM> sgbm = cv::StereoSGBM::create(
      o.min_disparity, disparities, o.block_size, 8 * area, 32 * area, /*disp12MaxDiff=*/1,
      /*preFilterCap=*/63, o.uniqueness_ratio, /*speckleWindowSize=*/100, /*speckleRange=*/2,
      cv::StereoSGBM::MODE_SGBM);
  cv::Mat disparity16;
  try {
    sgbm->compute(gl, gr, disparity16);
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("SGBM failed: ", e.err));
  }
  cv::Mat depth(left.rows, left.cols, CV_32F, cv::Scalar(0));
  const double fb = fx * baseline_m;
  for (int y = 0; y < depth.rows; ++y) {
    const int16_t* d = disparity16.ptr<int16_t>(y);
    float* z = depth.ptr<float>(y);
    for (int x = 0; x < depth.cols; ++x) {
      // Fixed point with 4 fractional bits; (min_disparity - 1) * 16 marks "no match".
      if (d[x] <= 0) continue;
      const double depth_m = fb / (d[x] / 16.0);
      if (depth_m > 0 && depth_m <= o.max_depth_m && std::isfinite(depth_m)) {
        z[x] = static_cast<float>(depth_m);
      }
    }
  }
  return depth;
}

DepthAgreement CompareDepth(const cv::Mat& predicted, const cv::Mat& reference,
                            double max_depth_m) {
  DepthAgreement a;
  if (predicted.size() != reference.size() || predicted.type() != CV_32F ||
      reference.type() != CV_32F || predicted.empty()) {
    return a;
  }
  std::vector<float> ratios;
  ratios.reserve(predicted.total() / 2);
  double abs_rel = 0, sq = 0;
  int64_t within = 0;
  for (int y = 0; y < predicted.rows; ++y) {
    const float* p = predicted.ptr<float>(y);
    const float* r = reference.ptr<float>(y);
    for (int x = 0; x < predicted.cols; ++x) {
      if (!(p[x] > 0) || !(r[x] > 0) || !std::isfinite(p[x]) || !std::isfinite(r[x]) ||
          r[x] > max_depth_m) {
        continue;
      }
      const double ratio = static_cast<double>(p[x]) / r[x];
      within += std::max(ratio, 1.0 / ratio) < 1.25 ? 1 : 0;
      abs_rel += std::abs(p[x] - r[x]) / r[x];
      sq += (static_cast<double>(p[x]) - r[x]) * (static_cast<double>(p[x]) - r[x]);
      ratios.push_back(static_cast<float>(ratio));
    }
  }
  a.valid_pixels = static_cast<int64_t>(ratios.size());
  a.valid_fraction = static_cast<double>(a.valid_pixels) / predicted.total();
  if (ratios.empty()) return a;
  const double n = static_cast<double>(ratios.size());
  a.delta1 = within / n;
  a.abs_rel = abs_rel / n;
  a.rmse = std::sqrt(sq / n);
  std::nth_element(ratios.begin(), ratios.begin() + ratios.size() / 2, ratios.end());
  a.scale_ratio = ratios[ratios.size() / 2];
  return a;
}

namespace {

std::string Tick(double v, double step) {
  if (step >= 1 && std::abs(v - std::round(v)) < 1e-9) return absl::StrFormat("%.0f", v);
  return step >= 0.1 ? absl::StrFormat("%.1f", v) : absl::StrFormat("%.3g", v);
}

// 1, 2 or 5 times a power of ten, so that about `n` steps span `range`.
double NiceStep(double range, int n) {
  const double raw = range / n;
  const double p = std::pow(10.0, std::floor(std::log10(raw)));
  for (double m : {1.0, 2.0, 5.0, 10.0}) {
    if (m * p >= raw) return m * p;
  }
  return 10 * p;
}

}  // namespace

cv::Mat PlotSeries(const std::vector<int64_t>& xs, const std::vector<double>& ys,
                   const std::string& title, const std::string& x_label,
                   const std::string& y_label, cv::Size size) {
  cv::Mat img(size, CV_8UC3, cv::Scalar(255, 255, 255));
  const int left = 90, right = 24, top = 44, bottom = 64;
  const cv::Rect area(left, top, size.width - left - right, size.height - top - bottom);
  const cv::Scalar black(0, 0, 0), grey(210, 210, 210), blue(180, 90, 20);
  const int font = cv::FONT_HERSHEY_SIMPLEX;
  // Ranges: x over the frames, y from 0 to the largest finite value.
  double x0 = xs.empty() ? 0 : static_cast<double>(*std::min_element(xs.begin(), xs.end()));
  double x1 = xs.empty() ? 1 : static_cast<double>(*std::max_element(xs.begin(), xs.end()));
  if (x1 - x0 < 1) {
    x0 -= 1;
    x1 += 1;
  }
  double y1 = 0;
  for (double y : ys) {
    if (std::isfinite(y)) y1 = std::max(y1, y);
  }
  if (!(y1 > 0)) y1 = 1;
  const double ystep = NiceStep(y1, 5);
  y1 = std::ceil(y1 / ystep) * ystep;
  const double xstep = std::max(1.0, NiceStep(x1 - x0, 8));
  auto px = [&](double x) { return area.x + (x - x0) / (x1 - x0) * area.width; };
  auto py = [&](double y) { return area.y + area.height - y / y1 * area.height; };

  for (double y = 0; y <= y1 + 1e-9; y += ystep) {
    const int v = static_cast<int>(std::lround(py(y)));
    cv::line(img, {area.x, v}, {area.x + area.width, v}, grey, 1);
    const std::string t = Tick(y, ystep);
    int base = 0;
    cv::Size ts = cv::getTextSize(t, font, 0.45, 1, &base);
    cv::putText(img, t, {area.x - 8 - ts.width, v + ts.height / 2}, font, 0.45, black, 1,
                cv::LINE_AA);
  }
  for (double x = std::ceil(x0 / xstep) * xstep; x <= x1 + 1e-9; x += xstep) {
    const int u = static_cast<int>(std::lround(px(x)));
    cv::line(img, {u, area.y + area.height}, {u, area.y + area.height + 5}, black, 1);
    const std::string t = Tick(x, xstep);
    int base = 0;
    cv::Size ts = cv::getTextSize(t, font, 0.45, 1, &base);
    cv::putText(img, t, {u - ts.width / 2, area.y + area.height + 8 + ts.height}, font, 0.45,
                black, 1, cv::LINE_AA);
  }
  cv::rectangle(img, area, black, 1);

  std::vector<cv::Point> points;
  for (size_t i = 0; i < xs.size() && i < ys.size(); ++i) {
    if (!std::isfinite(ys[i])) continue;
    points.emplace_back(static_cast<int>(std::lround(px(static_cast<double>(xs[i])))),
                        static_cast<int>(std::lround(py(ys[i]))));
  }
  if (points.size() > 1) cv::polylines(img, points, false, blue, 2, cv::LINE_AA);
  for (const cv::Point& p : points) cv::circle(img, p, 3, blue, -1, cv::LINE_AA);

  int base = 0;
  cv::Size ts = cv::getTextSize(title, font, 0.6, 1, &base);
  cv::putText(img, title, {(size.width - ts.width) / 2, 28}, font, 0.6, black, 1, cv::LINE_AA);
  ts = cv::getTextSize(x_label, font, 0.5, 1, &base);
  cv::putText(img, x_label, {area.x + (area.width - ts.width) / 2, size.height - 16}, font, 0.5,
              black, 1, cv::LINE_AA);
  // The y label, drawn horizontally and turned a quarter to the left.
  ts = cv::getTextSize(y_label, font, 0.5, 1, &base);
  cv::Mat label(ts.height + base + 4, ts.width + 4, CV_8UC3, cv::Scalar(255, 255, 255));
  cv::putText(label, y_label, {2, ts.height + 2}, font, 0.5, black, 1, cv::LINE_AA);
  cv::rotate(label, label, cv::ROTATE_90_COUNTERCLOCKWISE);
  const int ly = std::max(0, area.y + (area.height - label.rows) / 2);
  if (label.rows + ly <= img.rows && label.cols + 12 <= left) {
    label.copyTo(img(cv::Rect(12, ly, label.cols, label.rows)));
  }
  return img;
}

}  // namespace sm4depth
