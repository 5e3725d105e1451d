// What the frei0r filter writes into the host's frame: 8-bit depth mattes from metric depth.
// Inverse depth between 1/far and 1/near, near = white (the convention editors use for depth
// mattes); pixels without depth are transparent black.
#ifndef SM4DEPTH_CLIENT_FREI0R_DEPTH_MATTE_H_
#define SM4DEPTH_CLIENT_FREI0R_DEPTH_MATTE_H_

#include <cstdint>
#include <string>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"

namespace sm4depth::frei0r_plugin {

enum class MatteStyle {
  kGrey,        // R = G = B = the inverse-depth level, alpha 255
  kColour,      // the level through the project's colour map (turbo), alpha 255
  kSideBySide,  // the input in the left half, the colour matte in the right, both scaled
};
absl::StatusOr<MatteStyle> ParseMatteStyle(const std::string& name);  // grey, colour, side-by-side

// round(255 * (1/d - 1/far) / (1/near - 1/far)), clamped to [0, 255]; d must be valid (> 0).
uint8_t InverseDepthLevel(float depth_m, double near_m, double far_m);

// depth_m: CV_32F metres at the frame's size (0 = invalid); input and output: CV_8UC4 RGBA of
// that size (output may be a view on the host's buffer).
void RenderMatte(const cv::Mat& depth_m, const cv::Mat& input_rgba, MatteStyle style,
                 double near_m, double far_m, cv::Mat* output_rgba);
// A frame without depth: transparent black.
void RenderNoDepth(cv::Mat* output_rgba);

}  // namespace sm4depth::frei0r_plugin

#endif  // SM4DEPTH_CLIENT_FREI0R_DEPTH_MATTE_H_
