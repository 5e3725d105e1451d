#include "sm4depth/fov_alignment.h"

#include <algorithm>
#include <cmath>

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"

namespace sm4depth {

absl::Status ValidateIntrinsics(const Intrinsics& k) {
  if (!std::isfinite(k.fx) || !std::isfinite(k.fy) || k.fx <= 0 || k.fy <= 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "focal lengths must be positive and finite, got fx=", k.fx, " fy=", k.fy));
  }
  if ((k.cx && !std::isfinite(*k.cx)) || (k.cy && !std::isfinite(*k.cy))) {
    return absl::InvalidArgumentError("principal point must be finite");
  }
  return absl::OkStatus();
}

PixelRect PixelRect::Intersect(const PixelRect& o) const {
  PixelRect r;
  r.x = std::max(x, o.x);
  r.y = std::max(y, o.y);
  r.width = std::max<int64_t>(0, std::min(right(), o.right()) - r.x);
  r.height = std::max<int64_t>(0, std::min(bottom(), o.bottom()) - r.y);
  return r;
}

PixelRect FovAlignment::valid_region() const {
  return source.Intersect(PixelRect{0, 0, image_width, image_height});
}

PinholeIntrinsics ImageIntrinsics(const FovAlignment& a, const Intrinsics& k) {
  return PinholeIntrinsics{k.fx, k.fy, k.cx.value_or(a.image_width / 2.0),
                           k.cy.value_or(a.image_height / 2.0)};
}

PinholeIntrinsics AlignedFrameIntrinsics(const FovAlignment& a, const Intrinsics& k) {
  const PinholeIntrinsics image = ImageIntrinsics(a, k);
  return PinholeIntrinsics{a.aligned_fx(k.fx), a.aligned_fy(k.fy),
                           (image.cx - a.source.x + 0.5) * a.scale_x() - 0.5,
                           (image.cy - a.source.y + 0.5) * a.scale_y() - 0.5};
}

bool FovAlignment::needs_padding() const {
  return !(valid_region() == source);
}

absl::StatusOr<FovAlignment> ComputeFovAlignment(int image_width, int image_height,
                                                 const Intrinsics& k, int64_t max_pixels,
                                                 int aligned_width, int aligned_height) {
  if (image_width <= 0 || image_height <= 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("image is empty (", image_width, "x", image_height, ")"));
  }
  if (absl::Status st = ValidateIntrinsics(k); !st.ok()) return st;
  const double cx = k.cx.value_or(image_width / 2.0);
  const double cy = k.cy.value_or(image_height / 2.0);
  const double win_w_real = k.fx * 2.0 * std::tan(kCanonicalFovX / 2.0);
  const double win_h_real = k.fy * 2.0 * std::tan(kCanonicalFovY / 2.0);
  // Bound before converting to integers: a window beyond the pixel limit is refused anyway.
  const double limit = std::sqrt(static_cast<double>(max_pixels)) * 64.0 + 1e6;
  if (win_w_real > limit || win_h_real > limit || std::abs(cx) > limit || std::abs(cy) > limit) {
    return absl::InvalidArgumentError(absl::StrCat(
        "intrinsics fx=", k.fx, " fy=", k.fy, " give a field-of-view window far beyond the ",
        max_pixels, "-pixel limit (are fx/fy in pixels of the sent image?)"));
  }
  const int64_t win_w = static_cast<int64_t>(win_w_real);  // int(): truncation
  const int64_t win_h = static_cast<int64_t>(win_h_real);
  const int64_t wx0 = static_cast<int64_t>(std::floor(cx - win_w / 2.0 + 0.5));
  const int64_t wy0 = static_cast<int64_t>(std::floor(cy - win_h / 2.0 + 0.5));
  FovAlignment a;
  a.image_width = image_width;
  a.image_height = image_height;
  a.aligned_width = aligned_width;
  a.aligned_height = aligned_height;
  const int64_t x0 = wx0 + (44 * win_w) / 640, x1 = wx0 + (608 * win_w) / 640;
  const int64_t y0 = wy0 + (46 * win_h) / 480, y1 = wy0 + (470 * win_h) / 480;
  a.source = PixelRect{x0, y0, x1 - x0, y1 - y0};
  if (a.source.width < 2 || a.source.height < 2) {
    return absl::InvalidArgumentError(absl::StrCat(
        "intrinsics fx=", k.fx, " fy=", k.fy, " give an empty field-of-view window (",
        a.source.width, "x", a.source.height, " pixels)"));
  }
  if (a.source.area() > max_pixels) {
    return absl::InvalidArgumentError(absl::StrCat(
        "intrinsics fx=", k.fx, " fy=", k.fy, " give a ", a.source.width, "x", a.source.height,
        " field-of-view window, over the ", max_pixels, "-pixel limit"));
  }
  if (a.valid_region().empty()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "principal point (", cx, ", ", cy, ") puts the field-of-view window outside the ",
        image_width, "x", image_height, " image"));
  }
  return a;
}

absl::StatusOr<cv::Mat> AlignImage(const cv::Mat& image, PixelOrder order,
                                   const FovAlignment& a) {
  if (image.empty() || image.type() != CV_8UC3) {
    return absl::InvalidArgumentError("alignment needs a non-empty 8-bit 3-channel image");
  }
  if (image.cols != a.image_width || image.rows != a.image_height) {
    return absl::InvalidArgumentError(absl::StrCat(
        "image is ", image.cols, "x", image.rows, " but the alignment was computed for ",
        a.image_width, "x", a.image_height));
  }
  const PixelRect& src = a.source;
  const PixelRect in = a.valid_region();
  // Cut and pad in 8 bits (white = 255, which converts to exactly 1.0), then convert: the same
  // floats as converting first, at a quarter of the memory.
  cv::Mat cut;
  cv::Rect inside(static_cast<int>(in.x), static_cast<int>(in.y), static_cast<int>(in.width),
                  static_cast<int>(in.height));
  if (in == src) {
    cut = image(inside);
  } else {
    cut.create(static_cast<int>(src.height), static_cast<int>(src.width), CV_8UC3);
    cut.setTo(cv::Scalar(255, 255, 255));
    image(inside).copyTo(cut(cv::Rect(static_cast<int>(in.x - src.x),
                                      static_cast<int>(in.y - src.y), inside.width,
                                      inside.height)));
  }
  cv::Mat rgb;
  if (order == PixelOrder::kBgr) {
    cv::cvtColor(cut, rgb, cv::COLOR_BGR2RGB);
  } else {
    rgb = cut;
  }
  cv::Mat f;
  rgb.convertTo(f, CV_32FC3, 1.0 / 255.0);
  cv::Mat out;
  cv::resize(f, out, cv::Size(a.aligned_width, a.aligned_height), 0, 0, cv::INTER_LINEAR);
  return out;
}

cv::Mat MapToOriginal(const cv::Mat& aligned_depth, const FovAlignment& a) {
  cv::Mat out = cv::Mat::zeros(a.image_height, a.image_width, CV_32F);
  const PixelRect& src = a.source;
  const PixelRect in = a.valid_region();
  if (in.empty()) return out;
  cv::Mat resized;
  cv::resize(aligned_depth, resized, cv::Size(static_cast<int>(src.width),
                                              static_cast<int>(src.height)),
             0, 0, cv::INTER_LINEAR);
  cv::Rect inside(static_cast<int>(in.x), static_cast<int>(in.y), static_cast<int>(in.width),
                  static_cast<int>(in.height));
  resized(cv::Rect(static_cast<int>(in.x - src.x), static_cast<int>(in.y - src.y), inside.width,
                   inside.height))
      .copyTo(out(inside));
  return out;
}

cv::Mat ValidityMask(const FovAlignment& a) {
  cv::Mat mask = cv::Mat::zeros(a.image_height, a.image_width, CV_8U);
  const PixelRect in = a.valid_region();
  if (!in.empty()) {
    mask(cv::Rect(static_cast<int>(in.x), static_cast<int>(in.y), static_cast<int>(in.width),
                  static_cast<int>(in.height)))
        .setTo(255);
  }
  return mask;
}

}  // namespace sm4depth

namespace sm4depth {

cv::Mat AlignedValidityMask(const FovAlignment& a) {
  const PixelRect in = a.valid_region();
  cv::Mat inside = cv::Mat::zeros(static_cast<int>(a.source.height),
                                  static_cast<int>(a.source.width), CV_32F);
  if (!in.empty()) {
    inside(cv::Rect(static_cast<int>(in.x - a.source.x), static_cast<int>(in.y - a.source.y),
                    static_cast<int>(in.width), static_cast<int>(in.height)))
        .setTo(1.0f);
  }
  cv::Mat resized;
  cv::resize(inside, resized, cv::Size(a.aligned_width, a.aligned_height), 0, 0,
             cv::INTER_LINEAR);
  return resized >= 0.5f;
}

}  // namespace sm4depth
