#include "sm4depth/point_cloud.h"

#include <cmath>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "sm4depth/atomic_file.h"

namespace sm4depth {

absl::StatusOr<std::string> EncodePointCloudPly(const cv::Mat& depth_m, const cv::Mat& color_bgr,
                                                const PinholeIntrinsics& k, int64_t* points) {
  if (depth_m.empty() || depth_m.type() != CV_32F) {
    return absl::InvalidArgumentError("point cloud: depth must be a non-empty CV_32F map");
  }
  if (!color_bgr.empty() && (color_bgr.type() != CV_8UC3 || color_bgr.size() != depth_m.size())) {
    return absl::InvalidArgumentError(absl::StrCat(
        "point cloud: colour image must be 8-bit BGR of the depth's size ", depth_m.cols, "x",
        depth_m.rows));
  }
  if (!(k.fx > 0) || !(k.fy > 0) || !std::isfinite(k.fx) || !std::isfinite(k.fy) ||
      !std::isfinite(k.cx) || !std::isfinite(k.cy)) {
    return absl::InvalidArgumentError("point cloud: intrinsics must be finite with fx, fy > 0");
  }
  int64_t n = 0;
  for (int v = 0; v < depth_m.rows; ++v) {
    const float* d = depth_m.ptr<float>(v);
    for (int u = 0; u < depth_m.cols; ++u) n += (d[u] > 0 && std::isfinite(d[u])) ? 1 : 0;
  }
  std::string out = absl::StrCat(
      "ply\nformat binary_little_endian 1.0\ncomment sm4depth metric depth, metres, camera "
      "frame (x right, y down, z forward)\nelement vertex ",
      n,
      "\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n"
      "property uchar green\nproperty uchar blue\nend_header\n");
  static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__, "little-endian host assumed");
  constexpr size_t kVertexBytes = 3 * sizeof(float) + 3;
  size_t at = out.size();
  out.resize(at + static_cast<size_t>(n) * kVertexBytes);
  char* p = out.data() + at;
  const double inv_fx = 1.0 / k.fx, inv_fy = 1.0 / k.fy;
  for (int v = 0; v < depth_m.rows; ++v) {
    const float* d = depth_m.ptr<float>(v);
    const cv::Vec3b* c = color_bgr.empty() ? nullptr : color_bgr.ptr<cv::Vec3b>(v);
    for (int u = 0; u < depth_m.cols; ++u) {
      const float z = d[u];
      if (!(z > 0) || !std::isfinite(z)) continue;
      const float xyz[3] = {static_cast<float>((u - k.cx) * z * inv_fx),
                            static_cast<float>((v - k.cy) * z * inv_fy), z};
      std::memcpy(p, xyz, sizeof(xyz));
      p += sizeof(xyz);
      const cv::Vec3b bgr = c ? c[u] : cv::Vec3b(255, 255, 255);
      *p++ = static_cast<char>(bgr[2]);
      *p++ = static_cast<char>(bgr[1]);
      *p++ = static_cast<char>(bgr[0]);
    }
  }
  if (points) *points = n;
  return out;
}

absl::StatusOr<int64_t> WritePointCloudPly(const std::string& path, const cv::Mat& depth_m,
                                           const cv::Mat& color_bgr, const PinholeIntrinsics& k) {
  int64_t n = 0;
  auto bytes = EncodePointCloudPly(depth_m, color_bgr, k, &n);
  if (!bytes.ok()) return bytes.status();
  if (absl::Status st = WriteFileAtomically(path, *bytes); !st.ok()) return st;
  return n;
}

}  // namespace sm4depth
