#include "sm4depth/fov_alignment.h"

#include <cstring>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include <cmath>
#include <limits>

#include <opencv2/core.hpp>

#include "sm4depth/depth_encoding.h"

namespace sm4depth {
namespace {

// A test image whose pixel value encodes its coordinates (BGR: x & 255, y & 255, 77).
cv::Mat CoordinateImage(int w, int h) {
  cv::Mat m(h, w, CV_8UC3);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) m.at<cv::Vec3b>(y, x) = cv::Vec3b(x & 255, y & 255, 77);
  }
  return m;
}

TEST(FovAlignment, CropsCentredWindowWhenImageIsWiderThanTheCanonicalView) {
  // 640x480 Kinect-like camera: the window fits inside the image.
  auto a = ComputeFovAlignment(640, 480, Intrinsics(518.86, 519.47));
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->source, (PixelRect{70, 64, 510, 383}));
  EXPECT_FALSE(a->needs_padding());
  EXPECT_EQ(a->valid_region(), a->source);
  // The aligned frame's focal length is the canonical one (about 574.6 px).
  EXPECT_NEAR(a->aligned_fx(518.86), 573.8, 1.0);
  EXPECT_NEAR(a->aligned_fy(519.47), 575.1, 1.0);
}

TEST(FovAlignment, FollowsAnOffCentrePrincipalPoint) {
  auto centred = ComputeFovAlignment(640, 480, Intrinsics(518.86, 519.47));
  auto shifted = ComputeFovAlignment(640, 480, Intrinsics(518.86, 519.47, 325.6, 253.7));
  ASSERT_TRUE(centred.ok() && shifted.ok());
  EXPECT_EQ(shifted->source, (PixelRect{76, 78, 510, 383}));
  EXPECT_EQ(shifted->source.width, centred->source.width);
  EXPECT_EQ(shifted->source.x - centred->source.x, 6);
  EXPECT_EQ(shifted->source.y - centred->source.y, 14);
}

TEST(FovAlignment, PadsWhiteWhereWindowExceedsImage) {
  // A long focal length on a small image: the window is far larger than the image.
  auto a = ComputeFovAlignment(100, 80, Intrinsics(5000, 5000));
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->source, (PixelRect{-2354, -1650, 4912, 3693}));
  EXPECT_TRUE(a->needs_padding());
  EXPECT_EQ(a->valid_region(), (PixelRect{0, 0, 100, 80}));
  auto aligned = AlignImage(CoordinateImage(100, 80), PixelOrder::kBgr, *a);
  ASSERT_TRUE(aligned.ok());
  ASSERT_EQ(aligned->size(), cv::Size(kAlignedWidth, kAlignedHeight));
  // Corners are outside the image: white (1.0) in every channel.
  for (const cv::Point& p : {cv::Point(0, 0), cv::Point(563, 423), cv::Point(0, 423)}) {
    const cv::Vec3f v = aligned->at<cv::Vec3f>(p);
    EXPECT_FLOAT_EQ(v[0], 1.0f);
    EXPECT_FLOAT_EQ(v[1], 1.0f);
    EXPECT_FLOAT_EQ(v[2], 1.0f);
  }
  // The image lands at aligned x in [270, 282), y in [189, 199) (the window is not centred on
  // the principal point: 44/640 margin on the left, 32/640 on the right). Its red channel
  // (BGR's third) is 77/255.
  EXPECT_NEAR(aligned->at<cv::Vec3f>(194, 275)[0], 77 / 255.0f, 1e-6);
  EXPECT_FLOAT_EQ(aligned->at<cv::Vec3f>(194, 290)[0], 1.0f);
}

TEST(FovAlignment, PadsOnlyTheSideTheWindowCrosses) {
  // KITTI-like: wide and short; the window crosses the top and bottom only.
  auto a = ComputeFovAlignment(1242, 375, Intrinsics(721.5377, 721.5377, 609.56, 172.85));
  ASSERT_TRUE(a.ok());
  EXPECT_EQ(a->source, (PixelRect{263, -72, 708, 533}));
  EXPECT_EQ(a->valid_region(), (PixelRect{263, 0, 708, 375}));
}

TEST(FovAlignment, ConvertsBgrToRgbAndScalesToUnitRange) {
  cv::Mat img(480, 640, CV_8UC3, cv::Scalar(10, 128, 255));  // B, G, R
  auto a = ComputeFovAlignment(640, 480, Intrinsics(518.86, 519.47));
  auto bgr = AlignImage(img, PixelOrder::kBgr, *a);
  auto rgb = AlignImage(img, PixelOrder::kRgb, *a);
  ASSERT_TRUE(bgr.ok() && rgb.ok());
  EXPECT_NEAR(bgr->at<cv::Vec3f>(100, 100)[0], 1.0f, 1e-6);        // R first
  EXPECT_NEAR(bgr->at<cv::Vec3f>(100, 100)[2], 10 / 255.0f, 1e-6);
  EXPECT_NEAR(rgb->at<cv::Vec3f>(100, 100)[0], 10 / 255.0f, 1e-6);  // taken as given
}

TEST(FovAlignment, InverseMappingRoundTripsAndMarksOutsideInvalid) {
  auto a = ComputeFovAlignment(1242, 375, Intrinsics(721.5377, 721.5377, 609.56, 172.85));
  ASSERT_TRUE(a.ok());
  // An aligned map that is a smooth function of the source position.
  cv::Mat aligned(kAlignedHeight, kAlignedWidth, CV_32F);
  for (int y = 0; y < aligned.rows; ++y) {
    for (int x = 0; x < aligned.cols; ++x) {
      const double sx = a->source.x + (x + 0.5) / a->scale_x();
      const double sy = a->source.y + (y + 0.5) / a->scale_y();
      aligned.at<float>(y, x) = static_cast<float>(1.0 + 0.01 * sx + 0.02 * sy);
    }
  }
  cv::Mat original = MapToOriginal(aligned, *a);
  cv::Mat mask = ValidityMask(*a);
  ASSERT_EQ(original.size(), cv::Size(1242, 375));
  const PixelRect v = a->valid_region();
  double worst = 0;
  for (int y = 0; y < 375; ++y) {
    for (int x = 0; x < 1242; ++x) {
      const bool inside = x >= v.x && x < v.right() && y >= v.y && y < v.bottom();
      EXPECT_EQ(mask.at<uint8_t>(y, x) != 0, inside);
      if (!inside) {
        ASSERT_EQ(original.at<float>(y, x), 0.0f) << x << "," << y;
      } else {
        const double expect = 1.0 + 0.01 * (x + 0.5) + 0.02 * (y + 0.5);
        worst = std::max(worst, std::abs(original.at<float>(y, x) - expect));
      }
    }
  }
  // Two linear resamplings of a linear function: exact but for the clamped borders.
  EXPECT_LT(worst, 0.03);
}

TEST(FovAlignment, AlignedMaskMarksThePaddingInvalid) {
  auto a = ComputeFovAlignment(100, 80, Intrinsics(5000, 5000));
  ASSERT_TRUE(a.ok());
  cv::Mat mask = AlignedValidityMask(*a);
  ASSERT_EQ(mask.size(), cv::Size(kAlignedWidth, kAlignedHeight));
  EXPECT_EQ(mask.at<uint8_t>(194, 275), 255);  // the image
  EXPECT_EQ(mask.at<uint8_t>(0, 0), 0);        // padding
  const int valid = cv::countNonZero(mask);
  EXPECT_NEAR(valid, 100.0 * 80 * a->scale_x() * a->scale_y(), 40);
  auto full = ComputeFovAlignment(640, 480, Intrinsics(518.86, 519.47));
  EXPECT_EQ(cv::countNonZero(AlignedValidityMask(*full)), kAlignedWidth * kAlignedHeight);
}

TEST(FovAlignment, RefusesBadIntrinsicsBeforeAllocating) {
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const double inf = std::numeric_limits<double>::infinity();
  for (const Intrinsics& k : {Intrinsics(0, 500), Intrinsics(-3, 500), Intrinsics(500, nan),
                              Intrinsics(inf, 500), Intrinsics(500, 500, nan, 10.0)}) {
    auto a = ComputeFovAlignment(640, 480, k);
    EXPECT_EQ(a.status().code(), absl::StatusCode::kInvalidArgument) << k.fx << " " << k.fy;
  }
  // A focal length so long that the window would hold ~10^16 pixels: refused by arithmetic.
  auto huge = ComputeFovAlignment(640, 480, Intrinsics(1e8, 1e8));
  EXPECT_EQ(huge.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(huge.status().message().find("far too large for any frame"), std::string::npos);
  // Tiny focal lengths give an empty window.
  auto tiny = ComputeFovAlignment(640, 480, Intrinsics(0.5, 0.5));
  EXPECT_NE(tiny.status().message().find("empty field-of-view window"), std::string::npos);
  // Principal point far outside the image.
  auto outside = ComputeFovAlignment(640, 480, Intrinsics(500, 500, 1e5, 240.0));
  EXPECT_EQ(outside.status().code(), absl::StatusCode::kInvalidArgument);
  // So far outside that the window's arithmetic is bounded: the principal point is named, not
  // the focal lengths.
  auto far = ComputeFovAlignment(640, 480, Intrinsics(500, 500, 1e9, 240.0));
  EXPECT_EQ(far.status().message(),
            "principal point (1e+09, 240) lies far outside the 640x480 image (are cx/cy in "
            "pixels of the sent image?)");
  EXPECT_EQ(ComputeFovAlignment(0, 480, Intrinsics(500, 500)).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(FovAlignment, HonoursTheConfigurablePixelLimit) {
  auto ok = ComputeFovAlignment(1920, 1080, Intrinsics(1091.517, 1091.517), 2'000'000);
  EXPECT_TRUE(ok.ok());
  auto over = ComputeFovAlignment(1920, 1080, Intrinsics(1091.517, 1091.517), 500'000);
  EXPECT_FALSE(over.ok());
}

TEST(FovAlignment, AlignImageRejectsMismatchedImage) {
  auto a = ComputeFovAlignment(640, 480, Intrinsics(500, 500));
  ASSERT_TRUE(a.ok());
  EXPECT_FALSE(AlignImage(cv::Mat(479, 640, CV_8UC3), PixelOrder::kBgr, *a).ok());
  EXPECT_FALSE(AlignImage(cv::Mat(480, 640, CV_8UC1), PixelOrder::kBgr, *a).ok());
  EXPECT_FALSE(AlignImage(cv::Mat(), PixelOrder::kBgr, *a).ok());
}

}  // namespace
}  // namespace sm4depth

namespace sm4depth {
namespace {

// The straightforward alignment the direct sampler replaced: cut the whole window (white
// padding), convert to float, resize. Kept here as the definition the fast one must equal.
cv::Mat CanvasAlign(const cv::Mat& image, PixelOrder order, const FovAlignment& a) {
  const PixelRect& src = a.source;
  const PixelRect in = a.valid_region();
  cv::Mat cut(static_cast<int>(src.height), static_cast<int>(src.width), CV_8UC3,
              cv::Scalar(255, 255, 255));
  const cv::Rect inside(static_cast<int>(in.x), static_cast<int>(in.y),
                        static_cast<int>(in.width), static_cast<int>(in.height));
  image(inside).copyTo(cut(cv::Rect(static_cast<int>(in.x - src.x),
                                    static_cast<int>(in.y - src.y), inside.width,
                                    inside.height)));
  cv::Mat rgb = cut;
  if (order == PixelOrder::kBgr) cv::cvtColor(cut, rgb, cv::COLOR_BGR2RGB);
  cv::Mat f, out;
  rgb.convertTo(f, CV_32FC3, 1.0 / 255.0);
  cv::resize(f, out, cv::Size(a.aligned_width, a.aligned_height), 0, 0, cv::INTER_LINEAR);
  return out;
}

cv::Mat CanvasToOriginal(const cv::Mat& aligned, const FovAlignment& a) {
  cv::Mat out = cv::Mat::zeros(a.image_height, a.image_width, CV_32F);
  const PixelRect& src = a.source;
  const PixelRect in = a.valid_region();
  cv::Mat resized;
  cv::resize(aligned, resized, cv::Size(static_cast<int>(src.width), static_cast<int>(src.height)),
             0, 0, cv::INTER_LINEAR);
  const cv::Rect inside(static_cast<int>(in.x), static_cast<int>(in.y),
                        static_cast<int>(in.width), static_cast<int>(in.height));
  resized(cv::Rect(static_cast<int>(in.x - src.x), static_cast<int>(in.y - src.y), inside.width,
                   inside.height))
      .copyTo(out(inside));
  return out;
}

double MaxAbs(const cv::Mat& a, const cv::Mat& b) {
  EXPECT_EQ(a.size(), b.size());
  EXPECT_EQ(a.type(), b.type());
  return cv::norm(a, b, cv::NORM_INF);
}

TEST(FovAlignment, DirectSamplingEqualsResizingTheWholeWindow) {
  struct Case {
    int w, h;
    Intrinsics k;
  };
  const std::vector<Case> cases = {
      {1282, 1110, Intrinsics(3740, 3740)},                   // aloe: padded far past the image
      {1920, 1080, Intrinsics(1000, 1000)},                   // window inside the image
      {1242, 375, Intrinsics(721.5377, 721.5377, 609.56, 172.85)},  // crosses top and bottom
      {640, 480, Intrinsics(518.86, 519.47)},                 // about the canonical camera
      {100, 80, Intrinsics(5000, 5000)},                      // a tiny image in a huge window
      {1129, 847, Intrinsics(1010, 1010)},                    // odd sizes
      {777, 555, Intrinsics(700, 650, 10, 500)},              // principal point near an edge
      {1128, 848, Intrinsics(1128 / 1.0183, 848 / 0.8389)},    // about a 2x downscale
  };
  cv::RNG rng(5);
  for (const Case& c : cases) {
    cv::Mat img(c.h, c.w, CV_8UC3);
    rng.fill(img, cv::RNG::UNIFORM, 0, 256);
    auto a = ComputeFovAlignment(c.w, c.h, c.k);
    ASSERT_TRUE(a.ok()) << a.status();
    for (PixelOrder order : {PixelOrder::kBgr, PixelOrder::kRgb}) {
      auto fast = AlignImage(img, order, *a);
      ASSERT_TRUE(fast.ok());
      // At most an ulp apart (OpenCV's vector paths round some sums differently).
      EXPECT_LE(MaxAbs(*fast, CanvasAlign(img, order, *a)), 2e-7)
          << c.w << "x" << c.h << " fx " << c.k.fx;
      // The service's path, straight into the network's input: the same bits as aligning,
      // then normalising.
      const size_t n = size_t{3} * kAlignedWidth * kAlignedHeight;
      std::vector<float> two_passes(n), one_pass(n, -1.0f);
      NormalizeToChw(*fast, two_passes.data());
      ASSERT_TRUE(AlignImageToInput(img, order, *a, one_pass.data()).ok());
      EXPECT_EQ(std::memcmp(two_passes.data(), one_pass.data(), n * sizeof(float)), 0)
          << c.w << "x" << c.h << " fx " << c.k.fx;
    }
    cv::Mat depth(kAlignedHeight, kAlignedWidth, CV_32F);
    rng.fill(depth, cv::RNG::UNIFORM, 0.5f, 80.0f);
    depth.at<float>(7, 9) = 0;  // an invalid pixel, and one past every encoding's range
    depth.at<float>(100, 200) = 1e6f;
    const cv::Mat original = MapToOriginal(depth, *a);
    EXPECT_LE(MaxAbs(original, CanvasToOriginal(depth, *a)), 1e-5)
        << c.w << "x" << c.h << " fx " << c.k.fx << " (metres)";
    // The answer's bytes encoded row by row from the aligned map: the same as encoding the
    // map put back on the image grid.
    for (DepthEncoding e : {DepthEncoding::kFloat32, DepthEncoding::kFloat16,
                            DepthEncoding::kUint16Mm}) {
      std::string direct = "stale bytes from an earlier answer";
      EncodeDepthOnOriginal(depth, *a, e, &direct);
      EXPECT_TRUE(direct == EncodeDepth(original, e))
          << c.w << "x" << c.h << " fx " << c.k.fx << " " << DepthEncodingName(e);
    }
  }
}

TEST(FovAlignment, AlignImageToInputRefusesWhatAlignImageRefuses) {
  auto a = ComputeFovAlignment(640, 480, Intrinsics(500, 500));
  ASSERT_TRUE(a.ok());
  std::vector<float> input(size_t{3} * kAlignedWidth * kAlignedHeight);
  EXPECT_FALSE(AlignImageToInput(cv::Mat(479, 640, CV_8UC3), PixelOrder::kBgr, *a, input.data()).ok());
  EXPECT_FALSE(AlignImageToInput(cv::Mat(480, 640, CV_8UC1), PixelOrder::kBgr, *a, input.data()).ok());
  EXPECT_FALSE(AlignImageToInput(cv::Mat(), PixelOrder::kBgr, *a, input.data()).ok());
}

}  // namespace
}  // namespace sm4depth
