#include "sm4depth/depth_encoding.h"

#include <gtest/gtest.h>

#include <cstdlib>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "test_support.h"

namespace sm4depth {
namespace {

cv::Mat SampleDepth() {
  cv::Mat d(7, 9, CV_32F);
  for (int y = 0; y < d.rows; ++y) {
    for (int x = 0; x < d.cols; ++x) d.at<float>(y, x) = 0.25f + 1.5f * x + 8.0f * y;  // up to 60.25 m
  }
  d.at<float>(0, 0) = 0.0f;  // invalid
  return d;
}

TEST(DepthEncoding, WireEncodingsRoundTrip) {
  cv::Mat d = SampleDepth();
  for (DepthEncoding e : {DepthEncoding::kFloat32, DepthEncoding::kFloat16,
                          DepthEncoding::kUint16Mm}) {
    std::string bytes = EncodeDepth(d, e);
    EXPECT_EQ(bytes.size(), d.total() * DepthEncodingBytesPerPixel(e));
    auto back = DecodeDepth(bytes, d.cols, d.rows, e);
    ASSERT_TRUE(back.ok());
    const double tol = e == DepthEncoding::kFloat32 ? 0 : e == DepthEncoding::kFloat16 ? 0.04 : 5e-4;
    EXPECT_LE(cv::norm(*back, d, cv::NORM_INF), tol) << DepthEncodingName(e);
    EXPECT_EQ(back->at<float>(0, 0), 0.0f);
  }
  EXPECT_FALSE(DecodeDepth("abc", 2, 2, DepthEncoding::kFloat32).ok());
}

TEST(DepthEncoding, MillimetresSaturateAndKeepZeroForInvalid) {
  cv::Mat d = (cv::Mat_<float>(1, 4) << 0.0f, -1.0f, 70.0f, 1.2344f);
  std::string bytes = EncodeDepth(d, DepthEncoding::kUint16Mm);
  const auto* v = reinterpret_cast<const uint16_t*>(bytes.data());
  EXPECT_EQ(v[0], 0);
  EXPECT_EQ(v[1], 0);
  EXPECT_EQ(v[2], 65535);
  EXPECT_EQ(v[3], 1234);
}

TEST(DepthFiles, PfmPngAndExrRoundTrip) {
  const std::string dir = testing::MakeTempDir("depthfiles");
  cv::Mat d = SampleDepth();
  for (const char* ext : {".pfm", ".png", ".exr"}) {
    const std::string path = dir + "/d" + ext;
    ASSERT_TRUE(WriteDepthFile(path, d).ok()) << ext;
    auto back = ReadDepthFile(path);
    ASSERT_TRUE(back.ok()) << back.status();
    const double tol = std::string(ext) == ".png" ? 0.5 / 256 : 0;
    EXPECT_LE(cv::norm(*back, d, cv::NORM_INF), tol) << ext;
  }
  // The PNG is 16-bit with depth x 256 (the KITTI convention).
  cv::Mat png = cv::imread(dir + "/d.png", cv::IMREAD_UNCHANGED);
  ASSERT_EQ(png.type(), CV_16U);
  EXPECT_EQ(png.at<uint16_t>(0, 1), static_cast<uint16_t>(std::lround(1.75 * 256)));
  EXPECT_EQ(png.at<uint16_t>(0, 0), 0);
  EXPECT_FALSE(WriteDepthFile(dir + "/d.jpg", d).ok());
  EXPECT_FALSE(WriteDepthFile("/nonexistent-dir/d.pfm", d).ok());
}

TEST(DepthFiles, ExrIsReadableByOpenExr) {
  // OpenCV's OpenEXR reader is an independent check of the hand-written EXR writer.
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 1);
  const std::string path = testing::MakeTempDir("exr") + "/d.exr";
  cv::Mat d = SampleDepth();
  ASSERT_TRUE(WriteDepthFile(path, d).ok());
  cv::Mat back = cv::imread(path, cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(back.empty()) << "OpenEXR could not read " << path;
  ASSERT_EQ(back.type(), CV_32F);
  EXPECT_EQ(cv::norm(back, d, cv::NORM_INF), 0.0);
}

TEST(Colorize, UsesTheFixedRangeNotTheFramesMinMax) {
  cv::Mat a(4, 4, CV_32F, cv::Scalar(2.0f)), b(4, 4, CV_32F, cv::Scalar(2.0f));
  b.at<float>(0, 0) = 50.0f;  // another frame with a far pixel
  cv::Mat ca = ColorizeDepth(a, 0.5, 80), cb = ColorizeDepth(b, 0.5, 80);
  // The same depth gets the same colour in both frames.
  EXPECT_EQ(ca.at<cv::Vec3b>(2, 2), cb.at<cv::Vec3b>(2, 2));
  EXPECT_NE(cb.at<cv::Vec3b>(0, 0), cb.at<cv::Vec3b>(2, 2));
  a.at<float>(1, 1) = 0.0f;
  EXPECT_EQ(ColorizeDepth(a, 0.5, 80).at<cv::Vec3b>(1, 1), cv::Vec3b(0, 0, 0));
}

}  // namespace
}  // namespace sm4depth
