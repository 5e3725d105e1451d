#include "sm4depth/depth_encoding.h"

#include <gtest/gtest.h>

#include <cstdlib>
#include <utility>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include <half.h>
#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfInputFile.h>
#include <ImfOutputFile.h>
#include <ImfTiledOutputFile.h>
#include <ImfVersion.h>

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

// The PFM is OpenCV's byte for byte (its reader and other tools read it the same), made in
// memory: OpenCV's writer goes through an unchecked temporary file (depth_encoding.cc).
TEST(DepthFiles, PfmIsOpenCvsBytesWithNoTemporaryFile) {
  const cv::Mat d = SampleDepth();
  const cv::Mat roi = d(cv::Rect(2, 1, 5, 4));  // not continuous
  for (const cv::Mat& m : {d, roi}) {
    std::vector<uchar> opencv;
    ASSERT_TRUE(cv::imencode(".pfm", m, opencv));
    auto ours = EncodeDepthFile(m, DepthFileFormat::kPfm);
    ASSERT_TRUE(ours.ok()) << ours.status();
    EXPECT_EQ(*ours, std::string(opencv.begin(), opencv.end()));
  }
}

TEST(DepthFiles, ExrIsReadableByOpenExr) {
  // OpenCV's EXR reader: the way other tools open these files.
  setenv("OPENCV_IO_ENABLE_OPENEXR", "1", 1);
  const std::string path = testing::MakeTempDir("exr") + "/d.exr";
  cv::Mat d = SampleDepth();
  ASSERT_TRUE(WriteDepthFile(path, d).ok());
  cv::Mat back = cv::imread(path, cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(back.empty()) << "OpenEXR could not read " << path;
  ASSERT_EQ(back.type(), CV_32F);
  EXPECT_EQ(cv::norm(back, d, cv::NORM_INF), 0.0);
}

TEST(DepthFiles, ExrIsOneFloatChannelYInUncompressedScanlines) {
  const std::string path = testing::MakeTempDir("exr_format") + "/d.exr";
  ASSERT_TRUE(WriteDepthFile(path, SampleDepth()).ok());
  Imf::InputFile file(path.c_str());
  EXPECT_FALSE(Imf::isMultiPart(file.version()));
  EXPECT_FALSE(Imf::isTiled(file.version()));
  EXPECT_EQ(file.header().compression(), Imf::NO_COMPRESSION);
  const Imf::ChannelList& channels = file.header().channels();
  ASSERT_NE(channels.findChannel("Y"), nullptr);
  EXPECT_EQ(channels.findChannel("Y")->type, Imf::FLOAT);
  int count = 0;
  for (auto it = channels.begin(); it != channels.end(); ++it) ++count;
  EXPECT_EQ(count, 1);
  EXPECT_EQ(file.header().dataWindow(), file.header().displayWindow());
  EXPECT_EQ(file.header().dataWindow().max, Imath::V2i(8, 6));
}

// An EXR as other tools write them, with OpenEXR directly: each channel holds `depth` in its
// own type, over `window`. (OpenEXR converts pixel types when it reads, not when it writes: the
// frame buffer must hold the channel's type.)
void WriteOtherExr(const std::string& path,
                   const std::vector<std::pair<const char*, Imf::PixelType>>& channels,
                   const cv::Mat& depth, Imath::V2i origin, bool tiled) {
  const Imath::Box2i window(origin, origin + Imath::V2i(depth.cols - 1, depth.rows - 1));
  Imf::Header header(Imath::Box2i(Imath::V2i(0, 0), window.max + Imath::V2i(2, 2)), window);
  header.compression() = tiled ? Imf::PIZ_COMPRESSION : Imf::NO_COMPRESSION;
  const cv::Mat floats = depth.clone();  // continuous
  std::vector<Imath::half> halves(floats.ptr<float>(), floats.ptr<float>() + floats.total());
  std::vector<uint32_t> uints(floats.ptr<float>(), floats.ptr<float>() + floats.total());
  Imf::FrameBuffer frame;
  for (const auto& [name, type] : channels) {
    header.channels().insert(name, Imf::Channel(type));
    const void* data = type == Imf::HALF   ? static_cast<const void*>(halves.data())
                       : type == Imf::UINT ? static_cast<const void*>(uints.data())
                                           : static_cast<const void*>(floats.data);
    const size_t size = type == Imf::HALF ? sizeof(Imath::half) : 4;
    frame.insert(name, Imf::Slice::Make(type, data, window, size, size * depth.cols));
  }
  if (tiled) {
    header.setTileDescription(Imf::TileDescription(4, 4));
    Imf::TiledOutputFile file(path.c_str(), header);
    file.setFrameBuffer(frame);
    file.writeTiles(0, file.numXTiles() - 1, 0, file.numYTiles() - 1);
  } else {
    Imf::OutputFile file(path.c_str(), header);
    file.setFrameBuffer(frame);
    file.writePixels(depth.rows);
  }
}

TEST(DepthFiles, ReadsOtherToolsExrWithADepthChannel) {
  const std::string dir = testing::MakeTempDir("exr_other");
  const cv::Mat d = SampleDepth();
  // HALF "Y" in PIZ tiles, its data window away from the origin: the map is the data window.
  WriteOtherExr(dir + "/half.exr", {{"Y", Imf::HALF}}, d, Imath::V2i(3, 5), true);
  auto half = ReadDepthFile(dir + "/half.exr");
  ASSERT_TRUE(half.ok()) << half.status();
  ASSERT_EQ(half->size(), d.size());
  EXPECT_LE(cv::norm(*half, d, cv::NORM_INF), 0.04);  // half has 11 significant bits
  EXPECT_EQ(half->at<float>(0, 0), 0.0f);
  // One FLOAT channel of another name.
  WriteOtherExr(dir + "/z.exr", {{"Z", Imf::FLOAT}}, d, Imath::V2i(0, 0), false);
  auto z = ReadDepthFile(dir + "/z.exr");
  ASSERT_TRUE(z.ok()) << z.status();
  EXPECT_EQ(cv::norm(*z, d, cv::NORM_INF), 0.0);
  // "Y" among others.
  WriteOtherExr(dir + "/ya.exr", {{"A", Imf::HALF}, {"Y", Imf::FLOAT}}, d, Imath::V2i(0, 0),
                false);
  auto ya = ReadDepthFile(dir + "/ya.exr");
  ASSERT_TRUE(ya.ok()) << ya.status();
  EXPECT_EQ(cv::norm(*ya, d, cv::NORM_INF), 0.0);
}

TEST(DepthFiles, ExrWithoutADepthChannelOrBrokenIsAOneLineError) {
  const std::string dir = testing::MakeTempDir("exr_bad");
  const cv::Mat d = SampleDepth();
  auto expect_error = [](const std::string& path, const std::string& what) {
    auto r = ReadDepthFile(path);
    ASSERT_FALSE(r.ok()) << path;
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
    EXPECT_NE(r.status().message().find(path), absl::string_view::npos) << r.status();
    EXPECT_NE(r.status().message().find(what), absl::string_view::npos) << r.status();
    EXPECT_EQ(r.status().message().find('\n'), absl::string_view::npos) << r.status();
  };
  WriteOtherExr(dir + "/rgb.exr", {{"R", Imf::HALF}, {"G", Imf::HALF}, {"B", Imf::HALF}}, d,
                Imath::V2i(0, 0), false);
  expect_error(dir + "/rgb.exr", "unsupported EXR (no channel Y and 3 channels (B, G, R)");
  WriteOtherExr(dir + "/uint.exr", {{"Y", Imf::UINT}}, d, Imath::V2i(0, 0), false);
  expect_error(dir + "/uint.exr", "channel Y holds integers");
  // Not an EXR, and this writer's file cut short: OpenEXR's exceptions become errors.
  testing::WriteFileBytes(dir + "/text.exr", "not an EXR file at all");
  expect_error(dir + "/text.exr", "not a readable EXR file");
  auto bytes = EncodeDepthFile(d, DepthFileFormat::kExr);
  ASSERT_TRUE(bytes.ok());
  testing::WriteFileBytes(dir + "/cut.exr", bytes->substr(0, bytes->size() - 20));
  expect_error(dir + "/cut.exr", "not a readable EXR file");
  EXPECT_EQ(ReadDepthFile(dir + "/missing.exr").status().code(), absl::StatusCode::kNotFound);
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
