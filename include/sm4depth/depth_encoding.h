// The one depth encoder of the project: wire encodings for the service and the file formats of
// the CLI. Depth is metres in a CV_32F map; 0 marks invalid pixels in every encoding.
#ifndef SM4DEPTH_DEPTH_ENCODING_H_
#define SM4DEPTH_DEPTH_ENCODING_H_

#include <cstdint>
#include <string>

#include <opencv2/core/mat.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "sm4depth/fov_alignment.h"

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
// The same bytes written into *out (its capacity reused): EncodeDepth(depth_m, encoding).
void EncodeDepthInto(const cv::Mat& depth_m, DepthEncoding encoding, std::string* out);
// EncodeDepth(MapToOriginal(aligned_depth, alignment), encoding), bit for bit, without the
// image-sized float map: each row of the image grid is sampled and encoded straight into
// *out (a response's bytes).
void EncodeDepthOnOriginal(const cv::Mat& aligned_depth, const FovAlignment& alignment,
                           DepthEncoding encoding, std::string* out);
// The inverse: a CV_32F map in metres. Errors when the byte count disagrees with the size.
absl::StatusOr<cv::Mat> DecodeDepth(absl::string_view bytes, int width, int height,
                                    DepthEncoding encoding);

// Depth file formats. 0 marks invalid pixels in all of them.
enum class DepthFileFormat {
  kPfm,       // float32 metres (OpenCV's PFM writer)
  kPng256,    // 16-bit PNG, depth x 256: the KITTI convention the authors use (to 255.996 m)
  kPngMm,     // 16-bit PNG, millimetres (to 65.535 m)
  kExr,       // float32 metres, one FLOAT channel "Y", single part, uncompressed scanlines,
              // written with the OpenEXR library. Uncompressed on purpose: ZIP would halve the
              // file (2.8 instead of 5.7 MB at 1282 x 1110) but took 150 ms of CPU per such
              // frame against 13 ms on the 2-core development machine, and the streaming
              // commands write one per frame on the cores the network runs on. Recompress
              // afterwards where disk matters.
};
const char* DepthFileExtension(DepthFileFormat f);  // .pfm, .png, .png, .exr
// The file's bytes.
absl::StatusOr<std::string> EncodeDepthFile(const cv::Mat& depth_m, DepthFileFormat format);

// Files, chosen by extension: .pfm, .png (x256), .exr as above. Written atomically (a
// temporary beside the file, renamed over it): a reader never sees half a file. Errors name
// the path.
absl::Status WriteDepthFile(const std::string& path, const cv::Mat& depth_m);
absl::Status WriteDepthFile(const std::string& path, const cv::Mat& depth_m,
                            DepthFileFormat format);
// Reads what WriteDepthFile wrote (.pfm, .png x256) back to metres. An .exr may be any file
// the OpenEXR library reads (scanline or tiled, any compression, the first part of a
// multi-part file) whose depth is a FLOAT or HALF channel "Y" or its only channel; the map is
// its data window. Anything else is a one-line InvalidArgument error naming the path.
// (Millimetre PNGs read as x256 would be wrong: read those with cv::imread and divide.)
absl::StatusOr<cv::Mat> ReadDepthFile(const std::string& path);
bool IsDepthFileExtension(absl::string_view path);

// The valid pixels (> 0, finite) of a depth map: how many, their median, min and max (0 when
// there are none).
struct DepthSummary {
  int64_t valid_pixels = 0;
  double median_m = 0, min_m = 0, max_m = 0;
};
DepthSummary SummarizeDepth(const cv::Mat& depth_m);

// A colour preview with one fixed depth range (not per-frame min-max, so frames of a video
// compare): inverse depth between 1/max_m and 1/min_m mapped through the turbo colour map,
// near = warm; invalid pixels black. CV_8UC3 BGR.
cv::Mat ColorizeDepth(const cv::Mat& depth_m, double min_m, double max_m);

}  // namespace sm4depth

#endif  // SM4DEPTH_DEPTH_ENCODING_H_
