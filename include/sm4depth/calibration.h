// Camera calibrations as the tools that make them write them: OpenCV FileStorage YAML/XML (the
// calibration sample's camera_matrix / distortion_coefficients, the stereo_calib sample's
// M1 D1 M2 D2 and R T, K / D) and ZED SN<serial>.conf files (INI, per resolution).
#ifndef SM4DEPTH_CALIBRATION_H_
#define SM4DEPTH_CALIBRATION_H_

#include <string>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "sm4depth/fov_alignment.h"

namespace sm4depth {

// Whether images of sizes a and b have one aspect ratio (within 1 %): a calibration made at one
// is scaled to the other.
bool SameAspect(cv::Size a, cv::Size b);

struct CameraCalibration {
  cv::Mat camera_matrix;  // 3x3 CV_64F
  cv::Mat distortion;     // 1xN CV_64F, OpenCV's order (k1 k2 p1 p2 [k3 ...]); may be empty
  cv::Size image_size;    // the size it was made for; 0x0 when the file does not say

  Intrinsics intrinsics() const;  // fx, fy, cx, cy
  bool has_distortion() const;    // any coefficient non-zero
  // The calibration for images of `size`: scaled when the file's size differs by the same
  // factor both ways (a camera recording at a lower resolution), an error when the aspect
  // differs. Unchanged when the file gives no size.
  absl::StatusOr<CameraCalibration> ForImageSize(cv::Size size) const;
  // The same camera for its images turned `degrees` clockwise (90, 180 or 270; 0 is itself),
  // as cv::rotate turns them and as a video's display rotation turns its frames: fx and fy
  // swap at 90 and 270, the principal point moves with the pixels, radial terms stay and the
  // tangential ones turn with the image. `stored` is the size of the unturned images, used when
  // the calibration does not give its own. Errors: another angle, a skewed camera matrix, or
  // thin-prism or tilt terms (beyond k1 k2 p1 p2 k3 k4 k5 k6), which are not turned here.
  absl::StatusOr<CameraCalibration> Rotated(int degrees, cv::Size stored) const;
};

// A mono calibration: camera_matrix, K, M1 or K1 (the first found), with distortion from
// distortion_coefficients, D, D1, dist_coeffs or dist, and image_width/image_height (or
// image_size) when present. Errors name the file and what is missing.
absl::StatusOr<CameraCalibration> ReadCameraCalibration(const std::string& path);

struct StereoCalibration {
  CameraCalibration left, right;
  // The right camera's pose from the left's (X_right = R X_left + T), T in metres.
  cv::Mat R;  // 3x3 CV_64F
  cv::Mat T;  // 3x1 CV_64F
  cv::Size image_size;  // per eye; 0x0 when unknown
};

// M1 D1 M2 D2 (or K1/K2, D1/D2) and R T from one file, or from intrinsics_path and
// extrinsics_path as OpenCV's stereo_calib sample writes them (intrinsics.yml, extrinsics.yml).
// T is multiplied by translation_unit_m (the calibration's square size unit: 1 for metres,
// 0.001 for millimetres).
absl::StatusOr<StereoCalibration> ReadStereoCalibration(const std::string& intrinsics_path,
                                                        const std::string& extrinsics_path = "",
                                                        double translation_unit_m = 1.0);

// A ZED factory calibration (SN<serial>.conf): [LEFT_CAM_<RES>], [RIGHT_CAM_<RES>] with fx fy cx
// cy k1 k2 p1 p2 k3, and [STEREO] Baseline, TY, TZ (mm) and CV_, RX_, RZ_<RES> (radians). <RES>
// is chosen by the per-eye image size (2K 2208x1242, FHD 1920x1080, HD 1280x720, VGA 672x376,
// and the ZED 2/X sizes FHD1200 1920x1200, SVGA 960x600).
absl::StatusOr<StereoCalibration> ReadZedCalibration(const std::string& path, cv::Size eye_size);

}  // namespace sm4depth

#endif  // SM4DEPTH_CALIBRATION_H_
