// The one depth encoder of the project: wire encodings for the service and the file formats of
// the CLI. Depth is metres in a CV_32F map; 0 marks invalid pixels in every encoding.
#ifndef SM4DEPTH_DEPTH_ENCODING_H_
#define SM4DEPTH_DEPTH_ENCODING_H_

#include <string>

#include <opencv2/core/mat.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

enum class DepthEncoding {
  kFloat32,   // little-endian float32 metres
  kFloat16,   // little-endian IEEE half metres
  kUint16Mm,  // little-endian uint16 millimetres, saturating at 65.535 m
};
const char* DepthEncodingName(DepthEncoding e);
int DepthEncodingBytesPerPixel(DepthEncoding e);

// Row-major little-endian bytes of the map.
std::string EncodeDepth(const cv::Mat& depth_m, DepthEncoding encoding);
// The inverse: a CV_32F map in metres. Errors when the byte count disagrees with the size.
absl::StatusOr<cv::Mat> DecodeDepth(absl::string_view bytes, int width, int height,
                                    DepthEncoding encoding);

// Files, chosen by extension: .pfm (float32, OpenCV's PFM writer), .png (16-bit, depth x 256:
// the KITTI convention the authors use; 0 invalid, saturating at 255.996 m), .exr (float32,
// one channel "Y", uncompressed scanlines). Errors name the path.
absl::Status WriteDepthFile(const std::string& path, const cv::Mat& depth_m);
// Reads what WriteDepthFile wrote (.pfm, .png x256; .exr of this writer) back to metres.
absl::StatusOr<cv::Mat> ReadDepthFile(const std::string& path);
bool IsDepthFileExtension(absl::string_view path);

// A colour preview with one fixed depth range (not per-frame min-max, so frames of a video
// compare): inverse depth between 1/max_m and 1/min_m mapped through the turbo colour map,
// near = warm; invalid pixels black. CV_8UC3 BGR.
cv::Mat ColorizeDepth(const cv::Mat& depth_m, double min_m, double max_m);

}  // namespace sm4depth

#endif  // SM4DEPTH_DEPTH_ENCODING_H_
