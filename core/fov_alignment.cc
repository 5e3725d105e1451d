#include "sm4depth/fov_alignment.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <functional>
#include <vector>

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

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
  if (std::abs(cx) > limit || std::abs(cy) > limit) {
    return absl::InvalidArgumentError(absl::StrCat(
        "principal point (", cx, ", ", cy, ") lies far outside the ", image_width, "x",
        image_height, " image (are cx/cy in pixels of the sent image?)"));
  }
  if (win_w_real > limit || win_h_real > limit) {
    // Not naming max_pixels: a client checks for such windows with a bound of its own
    // (it said "far beyond the 1099511627776-pixel limit").
    return absl::InvalidArgumentError(absl::StrFormat(
        "intrinsics fx=%g fy=%g give a field-of-view window of about %.3g x %.3g pixels, far "
        "too large for any frame (are fx/fy in pixels of the sent image?)",
        k.fx, k.fy, win_w_real, win_h_real));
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
    // A resource limit, as docs/API.md says (a narrow lens on a large sensor reaches it; the
    // server's --max-frame-pixels raises it), not a bad input like the absurd windows above.
    return absl::ResourceExhaustedError(absl::StrCat(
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

namespace {

// One output position of cv::resize's INTER_LINEAR along an axis: the two source samples and
// their weights, computed as OpenCV computes them (resize.cpp: fx = (float)((dx + 0.5) * scale
// - 0.5), floor, clamped at both ends with the fraction set to 0), so that sampling directly
// gives the numbers resizing the whole canvas gave.
struct LinearTap {
  int i0, i1;
  float w0, w1;
};

std::vector<LinearTap> LinearTaps(int64_t src_len, int dst_len) {
  std::vector<LinearTap> taps(static_cast<size_t>(dst_len));
  const double inv_scale = static_cast<double>(dst_len) / static_cast<double>(src_len);
  const double scale = 1.0 / inv_scale;
  for (int d = 0; d < dst_len; ++d) {
    float f = static_cast<float>((d + 0.5) * scale - 0.5);
    int s = static_cast<int>(std::floor(f));
    f -= static_cast<float>(s);
    if (s < 0) {
      f = 0;
      s = 0;
    }
    if (s >= src_len - 1) {
      f = 0;
      s = static_cast<int>(src_len - 1);
    }
    taps[d] = LinearTap{s, static_cast<int>(std::min<int64_t>(s + 1, src_len - 1)), 1.f - f, f};
  }
  return taps;
}

// INTER_LINEAR's vertical pass over the output rows `taps` (from `first`, `count` of them):
// horizontal(source_row, buffer) fills one horizontally resampled source row (each computed
// once: the two in use are kept, as OpenCV keeps them); out(j) is output row j's destination
// for row_width floats, blended as OpenCV blends them (row0 * w0 + row1 * w1); done(j, row)
// is called once row j is written there.
template <typename Horizontal, typename Out, typename Done>
void VerticalPass(const std::vector<LinearTap>& taps, int64_t first, int64_t count,
                  size_t row_width, const Horizontal& horizontal, const Out& out,
                  const Done& done) {
  std::vector<float> row0(row_width), row1(row_width);
  int have0 = -1, have1 = -1;
  for (int64_t j = 0; j < count; ++j) {
    const LinearTap& t = taps[static_cast<size_t>(first + j)];
    if (have0 != t.i0) {
      if (have1 == t.i0) {
        std::swap(row0, row1);
        std::swap(have0, have1);
      } else {
        horizontal(t.i0, row0.data());
        have0 = t.i0;
      }
    }
    if (have1 != t.i1) {
      horizontal(t.i1, row1.data());
      have1 = t.i1;
    }
    float* o = out(j);
    for (size_t i = 0; i < row_width; ++i) o[i] = row0[i] * t.w0 + row1[i] * t.w1;
    done(j, static_cast<const float*>(o));
  }
}

constexpr auto kNothingMore = [](int64_t, const float*) {};

}  // namespace

// TRAP (speed): the window of a narrow field of view is many times the image (aloe at
// fx = 3740: a 3675 x 2762 canvas for a 1282 x 1110 image); cutting, padding, converting and
// resizing that canvas cost 0.35-0.6 s a frame. INTER_LINEAR reads two samples per axis per
// output pixel, so sampling them straight from the 8-bit image (white outside it) gives the
// same numbers for 564 x 424 x 4 reads: horizontal pass, then vertical, in float, as OpenCV
// does (HResizeLinear, VResizeLinear).
namespace {

// AlignImage's sampling, its rows given to out(y) and done(y, row) (VerticalPass).
template <typename Out, typename Done>
absl::Status AlignRows(const cv::Mat& image, PixelOrder order, const FovAlignment& a,
                       const Out& out_row, const Done& done) {
  if (image.empty() || image.type() != CV_8UC3) {
    return absl::InvalidArgumentError("alignment needs a non-empty 8-bit 3-channel image");
  }
  if (image.cols != a.image_width || image.rows != a.image_height) {
    return absl::InvalidArgumentError(absl::StrCat(
        "image is ", image.cols, "x", image.rows, " but the alignment was computed for ",
        a.image_width, "x", a.image_height));
  }
  const PixelRect& src = a.source;
  const std::vector<LinearTap> tx = LinearTaps(src.width, a.aligned_width);
  const std::vector<LinearTap> ty = LinearTaps(src.height, a.aligned_height);
  // u8 -> float as convertTo(CV_32F, 1 / 255.) computes it: x * (float)(1 / 255.).
  float unit[256];
  const float scale = static_cast<float>(1.0 / 255.0);
  for (int v = 0; v < 256; ++v) unit[v] = static_cast<float>(v) * scale;
  const float white = unit[255];
  // Source channel of each output channel (RGB out).
  const int ch[3] = {order == PixelOrder::kBgr ? 2 : 0, 1, order == PixelOrder::kBgr ? 0 : 2};
  // Image column of each tap's samples, or -1 outside the image (white).
  std::vector<int> col0(tx.size()), col1(tx.size());
  for (size_t d = 0; d < tx.size(); ++d) {
    const int64_t c0 = src.x + tx[d].i0, c1 = src.x + tx[d].i1;
    col0[d] = c0 >= 0 && c0 < image.cols ? static_cast<int>(c0) : -1;
    col1[d] = c1 >= 0 && c1 < image.cols ? static_cast<int>(c1) : -1;
  }
  // The horizontal pass of one canvas row.
  auto horizontal = [&](int64_t canvas_row, float* b) {
    const int64_t r = src.y + canvas_row;
    if (r < 0 || r >= image.rows) {
      for (size_t d = 0; d < tx.size(); ++d) {
        for (int k = 0; k < 3; ++k) b[d * 3 + k] = white * tx[d].w0 + white * tx[d].w1;
      }
      return;
    }
    const uint8_t* p = image.ptr<uint8_t>(static_cast<int>(r));
    for (size_t d = 0; d < tx.size(); ++d) {
      for (int k = 0; k < 3; ++k) {
        const float s0 = col0[d] >= 0 ? unit[p[col0[d] * 3 + ch[k]]] : white;
        const float s1 = col1[d] >= 0 ? unit[p[col1[d] * 3 + ch[k]]] : white;
        b[d * 3 + k] = s0 * tx[d].w0 + s1 * tx[d].w1;
      }
    }
  };
  VerticalPass(ty, 0, a.aligned_height, tx.size() * 3, horizontal, out_row, done);
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<cv::Mat> AlignImage(const cv::Mat& image, PixelOrder order,
                                   const FovAlignment& a) {
  cv::Mat out;
  if (!image.empty() && image.type() == CV_8UC3) out.create(a.aligned_height, a.aligned_width, CV_32FC3);
  absl::Status st = AlignRows(
      image, order, a, [&](int64_t y) { return out.ptr<float>(static_cast<int>(y)); },
      kNothingMore);
  if (!st.ok()) return st;
  return out;
}

void NormalizeRowToChw(const float* rgb, int width, size_t plane, float* out) {
  float* r = out;
  float* g = r + plane;
  float* b = g + plane;
  for (int x = 0; x < width; ++x) {
    const float* px = rgb + 3 * x;
    r[x] = (px[0] - kInputMean[0]) / kInputStd[0];
    g[x] = (px[1] - kInputMean[1]) / kInputStd[1];
    b[x] = (px[2] - kInputMean[2]) / kInputStd[2];
  }
}

void NormalizeToChw(const cv::Mat& aligned, float* out, bool mirror) {
  const int h = aligned.rows, w = aligned.cols;
  const size_t plane = static_cast<size_t>(h) * w;
  for (int y = 0; y < h; ++y) {
    const float* row = aligned.ptr<float>(y);
    float* r = out + static_cast<size_t>(y) * w;
    if (!mirror) {
      NormalizeRowToChw(row, w, plane, r);  // AlignImageToInput's normalisation, the same code
      continue;
    }
    float* g = r + plane;
    float* b = g + plane;
    for (int x = 0; x < w; ++x) {
      const float* px = row + 3 * (w - 1 - x);
      r[x] = (px[0] - kInputMean[0]) / kInputStd[0];
      g[x] = (px[1] - kInputMean[1]) / kInputStd[1];
      b[x] = (px[2] - kInputMean[2]) / kInputStd[2];
    }
  }
}

void GreyFromInput(const float* chw, int height, int width, cv::Mat* grey) {
  grey->create(height, width, CV_32F);
  // 255 (w_R R + w_G G + w_B B) with each channel x * std + mean: one multiply-add per plane.
  constexpr float kLuma[3] = {0.299f, 0.587f, 0.114f};
  float gain[3];
  float offset = 0;
  for (int c = 0; c < 3; ++c) {
    gain[c] = 255.0f * kLuma[c] * kInputStd[c];
    offset += 255.0f * kLuma[c] * kInputMean[c];
  }
  const size_t plane = static_cast<size_t>(height) * width;
  for (int y = 0; y < height; ++y) {
    const float* r = chw + static_cast<size_t>(y) * width;
    const float* g = r + plane;
    const float* b = g + plane;
    float* out = grey->ptr<float>(y);
    for (int x = 0; x < width; ++x) {
      out[x] = gain[0] * r[x] + gain[1] * g[x] + gain[2] * b[x] + offset;
    }
  }
}

absl::Status AlignImageToInput(const cv::Mat& image, PixelOrder order, const FovAlignment& a,
                               float* chw) {
  // One aligned row at a time, normalised into the planes as soon as it is blended: the
  // values are AlignImage's, stored as floats before the normalisation reads them, so the
  // input is bit for bit NormalizeToChw(AlignImage(...)).
  std::vector<float> row(static_cast<size_t>(a.aligned_width) * 3);
  const size_t plane = static_cast<size_t>(a.aligned_width) * a.aligned_height;
  return AlignRows(
      image, order, a, [&](int64_t) { return row.data(); },
      [&](int64_t y, const float* rgb) {
        NormalizeRowToChw(rgb, a.aligned_width, plane,
                          chw + static_cast<size_t>(y) * a.aligned_width);
      });
}

// The same direct sampling the other way: only the image's valid region of the resized map is
// computed, never the whole window.
void MapToOriginalRows(const cv::Mat& aligned_depth, const FovAlignment& a,
                       const std::function<void(int64_t y, const float* values)>& sink) {
  const PixelRect& src = a.source;
  const PixelRect in = a.valid_region();
  if (in.empty()) return;
  CV_Assert(aligned_depth.type() == CV_32F);
  const std::vector<LinearTap> tx = LinearTaps(aligned_depth.cols, static_cast<int>(src.width));
  const std::vector<LinearTap> ty = LinearTaps(aligned_depth.rows, static_cast<int>(src.height));
  const int64_t u0 = in.x - src.x, v0 = in.y - src.y;  // the valid region in canvas pixels
  const int w = static_cast<int>(in.width);
  auto horizontal = [&](int r, float* b) {
    const float* p = aligned_depth.ptr<float>(r);
    for (int i = 0; i < w; ++i) {
      const LinearTap& t = tx[static_cast<size_t>(u0 + i)];
      b[i] = p[t.i0] * t.w0 + p[t.i1] * t.w1;
    }
  };
  std::vector<float> row(static_cast<size_t>(w));
  VerticalPass(
      ty, v0, in.height, static_cast<size_t>(w), horizontal, [&](int64_t) { return row.data(); },
      [&](int64_t j, const float* values) { sink(in.y + j, values); });
}

cv::Mat MapToOriginal(const cv::Mat& aligned_depth, const FovAlignment& a) {
  cv::Mat out = cv::Mat::zeros(a.image_height, a.image_width, CV_32F);
  const int64_t x0 = a.valid_region().x, w = a.valid_region().width;
  MapToOriginalRows(aligned_depth, a, [&](int64_t y, const float* values) {
    std::memcpy(out.ptr<float>(static_cast<int>(y)) + x0, values, sizeof(float) * w);
  });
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
