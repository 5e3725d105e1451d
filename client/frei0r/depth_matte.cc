#include "depth_matte.h"

#include <algorithm>
#include <cmath>

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "sm4depth/depth_encoding.h"

namespace sm4depth::frei0r_plugin {

absl::StatusOr<MatteStyle> ParseMatteStyle(const std::string& name) {
  if (name == "grey" || name == "gray") return MatteStyle::kGrey;
  if (name == "colour" || name == "color") return MatteStyle::kColour;
  if (name == "side-by-side") return MatteStyle::kSideBySide;
  return absl::InvalidArgumentError(
      absl::StrCat("output must be grey, colour or side-by-side, got '", name, "'"));
}

uint8_t InverseDepthLevel(float d, double near_m, double far_m) {
  const double inv_near = 1.0 / near_m, inv_far = 1.0 / far_m;
  const double t = (1.0 / d - inv_far) / (inv_near - inv_far);
  return static_cast<uint8_t>(std::lround(255.0 * std::clamp(t, 0.0, 1.0)));
}

namespace {

bool Valid(float d) { return d > 0 && std::isfinite(d); }

// The colour matte as RGBA: the project's one colour map (ColorizeDepth), transparent where
// there is no depth.
cv::Mat ColourRgba(const cv::Mat& depth_m, double near_m, double far_m) {
  cv::Mat bgr = ColorizeDepth(depth_m, near_m, far_m);
  cv::Mat rgba;
  cv::cvtColor(bgr, rgba, cv::COLOR_BGR2RGBA);
  for (int y = 0; y < depth_m.rows; ++y) {
    const float* d = depth_m.ptr<float>(y);
    cv::Vec4b* o = rgba.ptr<cv::Vec4b>(y);
    for (int x = 0; x < depth_m.cols; ++x) {
      if (!Valid(d[x])) o[x] = cv::Vec4b(0, 0, 0, 0);
    }
  }
  return rgba;
}

}  // namespace

void RenderNoDepth(cv::Mat* out) { out->setTo(cv::Scalar(0, 0, 0, 0)); }

void RenderMatte(const cv::Mat& depth_m, const cv::Mat& input_rgba, MatteStyle style,
                 double near_m, double far_m, cv::Mat* out) {
  switch (style) {
    case MatteStyle::kGrey:
      for (int y = 0; y < depth_m.rows; ++y) {
        const float* d = depth_m.ptr<float>(y);
        cv::Vec4b* o = out->ptr<cv::Vec4b>(y);
        for (int x = 0; x < depth_m.cols; ++x) {
          if (!Valid(d[x])) {
            o[x] = cv::Vec4b(0, 0, 0, 0);
          } else {
            const uint8_t v = InverseDepthLevel(d[x], near_m, far_m);
            o[x] = cv::Vec4b(v, v, v, 255);
          }
        }
      }
      return;
    case MatteStyle::kColour:
      ColourRgba(depth_m, near_m, far_m).copyTo(*out);
      return;
    case MatteStyle::kSideBySide: {
      // A preview: keep the frame size, halves scaled, opaque.
      const int left = out->cols / 2, right = out->cols - left;
      out->setTo(cv::Scalar(0, 0, 0, 255));
      if (left > 0) {
        cv::Mat half = (*out)(cv::Rect(0, 0, left, out->rows));
        cv::resize(input_rgba, half, half.size(), 0, 0, cv::INTER_AREA);
      }
      cv::Mat colour = ColourRgba(depth_m, near_m, far_m);
      cv::Mat half = (*out)(cv::Rect(left, 0, right, out->rows));
      cv::resize(colour, half, half.size(), 0, 0, cv::INTER_AREA);
      // Opaque everywhere: the left half kept the input's alpha, and the resized colour half
      // had partial alpha where valid and invalid pixels met (its invalid ones are black).
      cv::insertChannel(cv::Mat(out->size(), CV_8U, cv::Scalar(255)), *out, 3);
      return;
    }
  }
}

}  // namespace sm4depth::frei0r_plugin
