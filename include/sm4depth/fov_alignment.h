// Field-of-view alignment (MODEL.md, "FOV alignment"): the rectangle of the source image that
// the canonical camera sees, its cut-out resized to the network's input, and the inverse that
// puts an aligned depth map back on the source pixel grid.
#ifndef SM4DEPTH_FOV_ALIGNMENT_H_
#define SM4DEPTH_FOV_ALIGNMENT_H_

#include <cstddef>
#include <cstdint>
#include <functional>
#include <optional>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "sm4depth/limits.h"

namespace sm4depth {

inline constexpr int kAlignedWidth = 564;
inline constexpr int kAlignedHeight = 424;
// The canonical camera's field of view, in radians.
inline constexpr double kCanonicalFovX = 1.017153;
inline constexpr double kCanonicalFovY = 0.792055;

// Pixel focal lengths and principal point of the image as sent. Without cx/cy the principal
// point is the image centre.
struct Intrinsics {
  Intrinsics() = default;
  Intrinsics(double fx_px, double fy_px) : fx(fx_px), fy(fy_px) {}
  Intrinsics(double fx_px, double fy_px, double cx_px, double cy_px)
      : fx(fx_px), fy(fy_px), cx(cx_px), cy(cy_px) {}

  double fx = 0;
  double fy = 0;
  std::optional<double> cx;
  std::optional<double> cy;
};

// Rejects non-positive or non-finite focal lengths and non-finite principal points.
absl::Status ValidateIntrinsics(const Intrinsics& k);

// Intrinsics with the principal point resolved: of a depth map's own pixel grid.
struct PinholeIntrinsics {
  double fx = 0, fy = 0, cx = 0, cy = 0;
};

struct PixelRect {
  int64_t x = 0, y = 0, width = 0, height = 0;
  int64_t right() const { return x + width; }
  int64_t bottom() const { return y + height; }
  int64_t area() const { return width * height; }
  bool empty() const { return width <= 0 || height <= 0; }
  PixelRect Intersect(const PixelRect& o) const;
  bool operator==(const PixelRect& o) const {
    return x == o.x && y == o.y && width == o.width && height == o.height;
  }
};

// The alignment of one frame, as a value: post-processing inverts it.
struct FovAlignment {
  int image_width = 0;
  int image_height = 0;
  PixelRect source;  // [x0, x1) x [y0, y1) in source pixels; may extend past the image
  int aligned_width = kAlignedWidth;
  int aligned_height = kAlignedHeight;

  // Aligned pixels per source pixel.
  double scale_x() const { return static_cast<double>(aligned_width) / source.width; }
  double scale_y() const { return static_cast<double>(aligned_height) / source.height; }
  // The part of the image the network sees: source rectangle intersected with the image.
  PixelRect valid_region() const;
  // Focal lengths of the aligned frame (about 574.6 px for the canonical camera).
  double aligned_fx(double fx) const { return fx * scale_x(); }
  double aligned_fy(double fy) const { return fy * scale_y(); }
  bool needs_padding() const;
};

// The intrinsics of the image's own grid (principal point defaulting to the centre), and of the
// aligned frame's grid (INTER_LINEAR maps pixel centres: dst = (src + 0.5) * scale - 0.5).
PinholeIntrinsics ImageIntrinsics(const FovAlignment& alignment, const Intrinsics& k);
PinholeIntrinsics AlignedFrameIntrinsics(const FovAlignment& alignment, const Intrinsics& k);

// Computes the rectangle exactly as MODEL.md states. Errors: bad intrinsics, an empty window,
// or a window of more than max_pixels source pixels (checked before anything is allocated).
absl::StatusOr<FovAlignment> ComputeFovAlignment(int image_width, int image_height,
                                                 const Intrinsics& k,
                                                 int64_t max_pixels = kDefaultMaxFramePixels,
                                                 int aligned_width = kAlignedWidth,
                                                 int aligned_height = kAlignedHeight);

enum class PixelOrder { kRgb, kBgr };

// Cuts the rectangle out of an 8-bit 3-channel image as float RGB in [0, 1], white (1.0)
// outside the image, and resizes it with INTER_LINEAR: CV_32FC3 aligned_height x aligned_width.
absl::StatusOr<cv::Mat> AlignImage(const cv::Mat& image, PixelOrder order,
                                   const FovAlignment& alignment);

// The network's input normalisation: ImageNet's mean and standard deviation, R, G, B.
inline constexpr float kInputMean[3] = {0.485f, 0.456f, 0.406f};
inline constexpr float kInputStd[3] = {0.229f, 0.224f, 0.225f};

// One aligned RGB row (width x 3 floats) normalised into the network's planes: out[x] (R),
// out[plane + x] (G), out[2 plane + x] (B), each (value - mean) / std.
void NormalizeRowToChw(const float* rgb, int width, size_t plane, float* out);

// The network's input for one aligned image: 3 planes of H x W, ImageNet mean/std normalised.
// With mirror, columns are reversed (the flip-TTA pass).
void NormalizeToChw(const cv::Mat& aligned_rgb, float* out, bool mirror = false);

// The grey image of a network input (3 planes as NormalizeToChw writes them, the
// normalisation undone): CV_32F, 0..255, OpenCV's RGB2GRAY luma (0.299 R + 0.587 G + 0.114 B)
// of the aligned image, to float rounding. Written into *grey, which keeps its memory when it
// is height x width CV_32F already (what a stabilised stream's frames reuse).
void GreyFromInput(const float* chw, int height, int width, cv::Mat* grey);

// AlignImage and the normalisation in one pass, straight into the network's input: 3 planes
// of aligned_height x aligned_width floats at chw (an InputBuffer, model_input.h). Bit for bit
// NormalizeToChw(AlignImage(...)), without the aligned image in between. Errors as AlignImage.
absl::Status AlignImageToInput(const cv::Mat& image, PixelOrder order,
                               const FovAlignment& alignment, float* chw);

// Puts an aligned map (CV_32F, aligned size) back on the image grid: resized to the
// rectangle (INTER_LINEAR), placed at its origin, 0 where the rectangle does not reach.
cv::Mat MapToOriginal(const cv::Mat& aligned_depth, const FovAlignment& alignment);
// MapToOriginal's rows one at a time, without the image-sized map: sink(y, values) for each
// image row y of valid_region(), values being its width floats from its left edge (the
// buffer is reused for the next row). Rows and columns outside the region are not visited.
void MapToOriginalRows(const cv::Mat& aligned_depth, const FovAlignment& alignment,
                       const std::function<void(int64_t y, const float* values)>& sink);
// 255 inside valid_region(), 0 elsewhere (CV_8U, image size).
cv::Mat ValidityMask(const FovAlignment& alignment);
// The same in the aligned frame (CV_8U, aligned size): 255 where the aligned pixel is at least
// half image, 0 where it is white padding.
cv::Mat AlignedValidityMask(const FovAlignment& alignment);

}  // namespace sm4depth

#endif  // SM4DEPTH_FOV_ALIGNMENT_H_
