// The one image decode path of the project (server, client and CLI): JPEG and PNG only,
// recognised by their magic bytes before any decoder runs, with the pixel count read from the
// header and checked against a limit before the decoder allocates.
#ifndef SM4DEPTH_IMAGE_DECODE_H_
#define SM4DEPTH_IMAGE_DECODE_H_

#include <cstdint>
#include <string>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "sm4depth/limits.h"

namespace sm4depth {

enum class ImageCodec { kUnknown, kJpeg, kPng };
const char* ImageCodecName(ImageCodec c);

// By magic bytes only.
ImageCodec SniffImageCodec(absl::string_view bytes);

struct ImageHeader {
  ImageCodec codec = ImageCodec::kUnknown;
  int width = 0;
  int height = 0;
};

// Reads the size from the PNG IHDR chunk or the JPEG SOF segment without decoding.
absl::StatusOr<ImageHeader> ReadImageHeader(absl::string_view bytes);

// Decodes to 8-bit BGR (CV_8UC3; grey and alpha images are converted, 16-bit PNGs scaled to
// 8 bits). EXIF orientation is ignored: pixels stay on the grid the intrinsics refer to.
// Errors: InvalidArgument (not JPEG/PNG, corrupt, truncated) or ResourceExhausted (over the
// pixel limit), each naming the problem. With `reuse`, the image is decoded into *reuse (its
// memory kept when the size matches: no allocation per frame) and the result shares it.
absl::StatusOr<cv::Mat> DecodeImage(absl::string_view bytes, int64_t max_pixels,
                                    cv::Mat* reuse = nullptr);

// Reads a file and decodes it as above; NotFound when it does not exist.
absl::StatusOr<cv::Mat> ReadImageFile(const std::string& path, int64_t max_pixels);

}  // namespace sm4depth

#endif  // SM4DEPTH_IMAGE_DECODE_H_
