#include "sm4depth/image_decode.h"

#include <gtest/gtest.h>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "test_support.h"

namespace sm4depth {
namespace {

std::string Encode(const std::string& ext, const cv::Mat& img) {
  std::vector<uchar> buf;
  EXPECT_TRUE(cv::imencode(ext, img, buf));
  return std::string(buf.begin(), buf.end());
}

cv::Mat Gradient(int w, int h) {
  cv::Mat m(h, w, CV_8UC3);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) m.at<cv::Vec3b>(y, x) = cv::Vec3b(x % 256, y % 256, 128);
  }
  return m;
}

TEST(ImageDecode, DecodesJpegAndPngToBgr) {
  cv::Mat img = Gradient(64, 48);
  for (const char* ext : {".png", ".jpg"}) {
    auto d = DecodeImage(Encode(ext, img), kDefaultMaxFramePixels);
    ASSERT_TRUE(d.ok()) << ext << ": " << d.status();
    EXPECT_EQ(d->size(), cv::Size(64, 48));
    EXPECT_EQ(d->type(), CV_8UC3);
  }
  auto png = DecodeImage(Encode(".png", img), kDefaultMaxFramePixels);
  EXPECT_EQ(cv::norm(*png, img, cv::NORM_INF), 0.0);
}

TEST(ImageDecode, ConvertsGreyAndSixteenBitPng) {
  cv::Mat grey(10, 12, CV_8UC1, cv::Scalar(200));
  auto g = DecodeImage(Encode(".png", grey), kDefaultMaxFramePixels);
  ASSERT_TRUE(g.ok());
  EXPECT_EQ(g->type(), CV_8UC3);
  cv::Mat deep(10, 12, CV_16UC3, cv::Scalar(65535, 0, 256 * 100));
  auto d = DecodeImage(Encode(".png", deep), kDefaultMaxFramePixels);
  ASSERT_TRUE(d.ok());
  EXPECT_EQ((d->at<cv::Vec3b>(0, 0)), cv::Vec3b(255, 0, 100));
}

TEST(ImageDecode, ReadsSizeFromHeadersWithoutDecoding) {
  auto h = ReadImageHeader(Encode(".jpg", Gradient(321, 123)));
  ASSERT_TRUE(h.ok());
  EXPECT_EQ(h->codec, ImageCodec::kJpeg);
  EXPECT_EQ(h->width, 321);
  EXPECT_EQ(h->height, 123);
  h = ReadImageHeader(Encode(".png", Gradient(77, 55)));
  ASSERT_TRUE(h.ok());
  EXPECT_EQ(h->codec, ImageCodec::kPng);
  EXPECT_EQ(h->width, 77);
}

TEST(ImageDecode, RefusesOtherCodecsByMagicBytes) {
  for (const char* ext : {".bmp", ".tiff", ".webp", ".ppm"}) {
    auto d = DecodeImage(Encode(ext, Gradient(8, 8)), kDefaultMaxFramePixels);
    EXPECT_EQ(d.status().code(), absl::StatusCode::kInvalidArgument) << ext;
    EXPECT_NE(d.status().message().find("neither JPEG nor PNG"), std::string::npos) << ext;
  }
  EXPECT_FALSE(DecodeImage("", kDefaultMaxFramePixels).ok());
  EXPECT_FALSE(DecodeImage("GIF89a....", kDefaultMaxFramePixels).ok());
}

TEST(ImageDecode, RefusesTruncatedAndCorruptImages) {
  std::string jpg = Encode(".jpg", Gradient(200, 150));
  std::string png = Encode(".png", Gradient(200, 150));
  for (const std::string& cut : {jpg.substr(0, jpg.size() / 2), png.substr(0, png.size() / 2),
                                 jpg.substr(0, 40), png.substr(0, 30)}) {
    auto d = DecodeImage(cut, kDefaultMaxFramePixels);
    EXPECT_EQ(d.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(d.status().message().find("truncated"), std::string::npos) << d.status();
  }
  // Garbage after a valid PNG header: libpng's CRC and zlib checks fail.
  std::string bad_png = png;
  for (size_t i = 40; i < bad_png.size() - 20; ++i) bad_png[i] = static_cast<char>(i * 7);
  EXPECT_EQ(DecodeImage(bad_png, kDefaultMaxFramePixels).status().code(),
            absl::StatusCode::kInvalidArgument);
  // A JPEG whose markers are destroyed.
  std::string bad_jpg = jpg;
  for (size_t i = 2; i < 200; ++i) bad_jpg[i] = '\x11';
  EXPECT_EQ(DecodeImage(bad_jpg, kDefaultMaxFramePixels).status().code(),
            absl::StatusCode::kInvalidArgument);
}

// One damaged byte in a PNG's image data: this frame's error, said once, with nothing on stderr.
// libpng's own handler printed "libpng error: IDAT: CRC error" there (a second line beside the
// CLI's, a raw line in the server's JSON log). Bytes after IEND are left alone, as libpng does.
TEST(ImageDecode, ADamagedPngChunkIsNamedWithNothingOnStderr) {
  const std::string png = Encode(".png", Gradient(200, 150));
  std::string damaged = png;
  damaged[damaged.size() / 2] ^= 0x10;  // inside IDAT
  ::testing::internal::CaptureStderr();
  auto d = DecodeImage(damaged, kDefaultMaxFramePixels);
  const std::string err = ::testing::internal::GetCapturedStderr();
  EXPECT_EQ(d.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(d.status().message().find("corrupt PNG: its IDAT chunk"), std::string::npos)
      << d.status();
  EXPECT_NE(d.status().message().find("fails its CRC check"), std::string::npos) << d.status();
  EXPECT_EQ(err, "");
  auto trailing = DecodeImage(png + "trailing bytes", kDefaultMaxFramePixels);
  ASSERT_TRUE(trailing.ok()) << trailing.status();
  EXPECT_EQ(cv::norm(*trailing, Gradient(200, 150), cv::NORM_INF), 0);
}

TEST(ImageDecode, PixelLimitIsCheckedFromTheHeaderBeforeDecoding) {
  // A PNG whose IHDR claims 100000 x 100000 pixels followed by no data at all: refused from
  // the header (an allocation of 30 GB would be the alternative).
  std::string png = Encode(".png", Gradient(4, 4));
  png[16] = 0; png[17] = 1; png[18] = static_cast<char>(0x86); png[19] = static_cast<char>(0xA0);
  png[20] = 0; png[21] = 1; png[22] = static_cast<char>(0x86); png[23] = static_cast<char>(0xA0);
  auto d = DecodeImage(png, kDefaultMaxFramePixels);
  EXPECT_EQ(d.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(d.status().message().find("100000x100000"), std::string::npos) << d.status();
  // The configured limit applies to real images too.
  auto small = DecodeImage(Encode(".jpg", Gradient(200, 100)), 19'999);
  EXPECT_EQ(small.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_TRUE(DecodeImage(Encode(".jpg", Gradient(200, 100)), 20'000).ok());
}

TEST(ImageDecode, ReadImageFileNamesThePath) {
  auto missing = ReadImageFile("/nonexistent/x.png", kDefaultMaxFramePixels);
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_NE(missing.status().message().find("/nonexistent/x.png"), std::string::npos);
}

}  // namespace
}  // namespace sm4depth
