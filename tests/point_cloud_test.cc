// Point clouds: back-projection through the depth map's intrinsics, invalid pixels left out,
// binary PLY; and `sm4depth infer --pointcloud`.
#include <gtest/gtest.h>

#include <cstring>

#include <opencv2/imgcodecs.hpp>

#include "sm4depth/point_cloud.h"
#include "test_support.h"

namespace sm4depth {
namespace {

struct Vertex {
  float x, y, z;
  uint8_t r, g, b;
};

std::vector<Vertex> ParsePly(const std::string& bytes, std::string* header_out = nullptr) {
  const size_t end = bytes.find("end_header\n");
  EXPECT_NE(end, std::string::npos);
  const std::string header = bytes.substr(0, end);
  if (header_out) *header_out = header;
  const size_t at = header.find("element vertex ");
  const long n = std::stol(header.substr(at + 15));
  const char* p = bytes.data() + end + 11;
  EXPECT_EQ(bytes.size() - (end + 11), static_cast<size_t>(n) * 15);
  std::vector<Vertex> v(n);
  for (long i = 0; i < n; ++i, p += 15) {
    std::memcpy(&v[i].x, p, 12);
    v[i].r = p[12];
    v[i].g = p[13];
    v[i].b = p[14];
  }
  return v;
}

TEST(PointCloud, BackProjectsValidPixelsWithTheirColours) {
  cv::Mat depth(3, 4, CV_32F, cv::Scalar(2.0f));
  depth.at<float>(0, 0) = 0;  // invalid
  depth.at<float>(1, 1) = std::numeric_limits<float>::quiet_NaN();
  cv::Mat color(3, 4, CV_8UC3, cv::Scalar(10, 20, 30));  // BGR
  color.at<cv::Vec3b>(2, 3) = cv::Vec3b(1, 2, 3);
  int64_t n = 0;
  auto ply = EncodePointCloudPly(depth, color, PinholeIntrinsics{100, 50, 1.5, 1.0}, &n);
  ASSERT_TRUE(ply.ok()) << ply.status();
  EXPECT_EQ(n, 10);
  std::string header;
  auto v = ParsePly(*ply, &header);
  EXPECT_NE(header.find("format binary_little_endian 1.0"), std::string::npos);
  ASSERT_EQ(v.size(), 10u);
  const Vertex& last = v.back();  // pixel (u=3, v=2)
  EXPECT_FLOAT_EQ(last.z, 2.0f);
  EXPECT_FLOAT_EQ(last.x, (3 - 1.5f) * 2.0f / 100);
  EXPECT_FLOAT_EQ(last.y, (2 - 1.0f) * 2.0f / 50);
  EXPECT_EQ(last.r, 3);
  EXPECT_EQ(last.b, 1);
  EXPECT_EQ(v.front().r, 30);
  EXPECT_FALSE(EncodePointCloudPly(depth, color, PinholeIntrinsics{0, 50, 1, 1}).ok());
  EXPECT_FALSE(EncodePointCloudPly(depth, cv::Mat(2, 2, CV_8UC3), PinholeIntrinsics{1, 1, 0, 0})
                   .ok());
}

TEST(PointCloud, InferWritesOnePointPerValidPixel) {
  const std::string dir = testing::MakeTempDir("ply");
  cv::Mat img(120, 160, CV_8UC3);
  cv::randu(img, 0, 255);
  cv::imwrite(dir + "/in.png", img);
  std::string out;
  // A wide camera: the window is inside the image, whose border then has no depth.
  ASSERT_EQ(testing::RunCommand(testing::BinaryDir() +
                                    "/sm4depth infer --random-weights tiny:3 --image " + dir +
                                    "/in.png --fx 100 --fy 100 --out " + dir + "/d.exr --mask " +
                                    dir + "/m.png --pointcloud " + dir + "/c.ply",
                                &out),
            0)
      << out;
  cv::Mat mask = cv::imread(dir + "/m.png", cv::IMREAD_GRAYSCALE);
  auto v = ParsePly(testing::ReadFileBytes(dir + "/c.ply"));
  EXPECT_EQ(static_cast<int>(v.size()), cv::countNonZero(mask));
  EXPECT_LT(static_cast<int>(v.size()), 160 * 120);
  for (const Vertex& p : v) ASSERT_GT(p.z, 0);
  std::string bad;
  EXPECT_EQ(testing::RunCommand(testing::BinaryDir() +
                                    "/sm4depth infer --random-weights tiny --image " + dir +
                                    "/in.png --fx 300 --fy 300 --out " + dir +
                                    "/d.exr --pointcloud " + dir + "/c.txt",
                                &bad),
            2)
      << bad;
}

}  // namespace
}  // namespace sm4depth
