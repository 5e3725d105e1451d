// Stereo depth as a reference for the monocular network, the way the paper's BUPT Depth
// evaluation compares against ZED 2 depth: rectification from a stereo calibration, OpenCV's
// StereoSGBM, depth = f * B / disparity, and agreement metrics over the pixels both have.
#ifndef SM4DEPTH_STEREO_H_
#define SM4DEPTH_STEREO_H_

#include <cstdint>
#include <vector>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "sm4depth/calibration.h"
#include "sm4depth/fov_alignment.h"

namespace sm4depth {

class StereoRectifier {
 public:
  // Rectifies images of `size` (both eyes the same size); the calibration is rescaled to it
  // when it was made at another resolution.
  static absl::StatusOr<StereoRectifier> Create(const StereoCalibration& calibration,
                                                cv::Size size);
  void Rectify(const cv::Mat& left, const cv::Mat& right, cv::Mat* left_rectified,
               cv::Mat* right_rectified) const;
  // The rectified left view's pinhole intrinsics (from P1) and the rectified baseline (metres).
  Intrinsics left_intrinsics() const;
  double baseline_m() const { return baseline_m_; }
  cv::Size size() const { return size_; }

 private:
  cv::Size size_;
  cv::Mat left_x_, left_y_, right_x_, right_y_;
  cv::Mat p1_;
  double baseline_m_ = 0;
};

struct SgbmOptions {
  int num_disparities = 0;  // a multiple of 16; 0: a quarter of the image width, rounded up
  int block_size = 5;
  int min_disparity = 0;
  int uniqueness_ratio = 10;
  double max_depth_m = 80.0;  // farther depth is left invalid
};

// Depth (CV_32F metres, 0 = invalid: no disparity, occluded, or beyond max_depth_m) of the left
// rectified view, from the rectified pair (8-bit BGR or grey).
absl::StatusOr<cv::Mat> SgbmDepth(const cv::Mat& left_rectified, const cv::Mat& right_rectified,
                                  double fx, double baseline_m, const SgbmOptions& options);

// Agreement of a predicted depth map with a reference, over the pixels where both are valid
// (> 0, finite) and the reference is at most max_depth_m.
struct DepthAgreement {
  double delta1 = 0;       // fraction with max(p / r, r / p) < 1.25
  double abs_rel = 0;      // mean |p - r| / r
  double rmse = 0;         // sqrt(mean (p - r)^2), metres
  double scale_ratio = 0;  // median of p / r: 1 when the metric scales agree
  double valid_fraction = 0;  // compared pixels / all pixels
  int64_t valid_pixels = 0;
};
DepthAgreement CompareDepth(const cv::Mat& predicted_m, const cv::Mat& reference_m,
                            double max_depth_m = 80.0);

// A line plot of values over frames, with axes, ticks and labels drawn with OpenCV (BGR).
cv::Mat PlotSeries(const std::vector<int64_t>& x, const std::vector<double>& y,
                   const std::string& title, const std::string& x_label,
                   const std::string& y_label, cv::Size size = cv::Size(800, 480));

}  // namespace sm4depth

#endif  // SM4DEPTH_STEREO_H_
