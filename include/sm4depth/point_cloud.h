// Coloured point clouds from metric depth: every valid pixel (depth > 0 and finite) back-projected
// through the pinhole intrinsics of the depth map's own grid, in metres, camera coordinates
// (x right, y down, z forward, OpenCV's convention). Written as binary little-endian PLY, which
// MeshLab, CloudCompare, Open3D and Blender read.
#ifndef SM4DEPTH_POINT_CLOUD_H_
#define SM4DEPTH_POINT_CLOUD_H_

#include <cstdint>
#include <string>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "sm4depth/fov_alignment.h"

namespace sm4depth {

// depth_m: CV_32F metres, 0 = invalid. color_bgr: CV_8UC3 of the same size, or empty (white
// points). Pixel (u, v) is the centre of column u, row v: X = (u - cx) Z / fx, Y = (v - cy) Z / fy.
// Returns the PLY bytes; points counts the vertices written.
absl::StatusOr<std::string> EncodePointCloudPly(const cv::Mat& depth_m, const cv::Mat& color_bgr,
                                                const PinholeIntrinsics& k,
                                                int64_t* points = nullptr);

// The same, written atomically to path. Returns the number of points.
absl::StatusOr<int64_t> WritePointCloudPly(const std::string& path, const cv::Mat& depth_m,
                                           const cv::Mat& color_bgr, const PinholeIntrinsics& k);

}  // namespace sm4depth

#endif  // SM4DEPTH_POINT_CLOUD_H_
