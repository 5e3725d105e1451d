// Reduced precision (bf16 on this CPU) against fp32: on the parity fixture's image with its
// tiny network, and on three vtest.avi frames with seeded base07 weights. Both: mean relative
// difference <= 1 % and delta1 agreement (max(a/b, b/a) < 1.25) on >= 99 % of pixels. Also the
// errors for a precision this machine cannot run.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <iostream>
#include <string>
#include <vector>

#include <opencv2/videoio.hpp>

#include "sm4depth/depth_model.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/image_decode.h"
#include "test_support.h"

namespace sm4depth {
namespace {

constexpr double kMaxMeanRelative = 0.01;
constexpr double kMinDelta1Agreement = 0.99;
const char kVideo[] = "/usr/share/doc/opencv-doc/examples/data/vtest.avi";

struct Agreement {
  double mean_relative = 0;  // mean |low - fp32| / fp32
  double delta1 = 0;         // share of pixels with max(low/fp32, fp32/low) < 1.25
  double max_relative = 0;
};

Agreement Compare(const cv::Mat& low, const cv::Mat& ref) {
  Agreement a;
  size_t n = 0, within = 0;
  double sum = 0;
  for (int y = 0; y < ref.rows; ++y) {
    const float* l = low.ptr<float>(y);
    const float* r = ref.ptr<float>(y);
    for (int x = 0; x < ref.cols; ++x, ++n) {
      const double rel = std::abs(l[x] - r[x]) / std::max(std::abs(r[x]), 1e-6f);
      sum += rel;
      a.max_relative = std::max(a.max_relative, rel);
      const double ratio = std::max(l[x] / r[x], r[x] / l[x]);
      if (l[x] > 0 && r[x] > 0 && ratio < 1.25) ++within;
    }
  }
  a.mean_relative = sum / n;
  a.delta1 = static_cast<double>(within) / n;
  return a;
}

void ExpectAgree(const std::string& what, const cv::Mat& low, const cv::Mat& ref) {
  ASSERT_EQ(low.size(), ref.size());
  Agreement a = Compare(low, ref);
  std::cout << "  " << what << ": mean rel " << a.mean_relative << ", max rel " << a.max_relative
            << ", delta1 agreement " << a.delta1 << "\n";
  EXPECT_LE(a.mean_relative, kMaxMeanRelative) << what;
  EXPECT_GE(a.delta1, kMinDelta1Agreement) << what;
}

ModelOptions WithPrecision(Precision p) {
  ModelOptions o;
  o.precision = p;
  return o;
}

#define SM4DEPTH_REQUIRE_BF16()                                                     \
  if (!CpuSupportsBf16()) {                                                         \
    GTEST_SKIP() << "this CPU has neither AVX512-BF16 nor AMX: bf16 not checked"; \
  }

TEST(Bf16, FixtureImageAgreesWithFp32) {
  SM4DEPTH_REQUIRE_BF16();
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  auto fp32 = DepthModel::Load(dir + "/checkpoint.pth", WithPrecision(Precision::kFloat32));
  auto bf16 = DepthModel::Load(dir + "/checkpoint.pth", WithPrecision(Precision::kBFloat16));
  ASSERT_TRUE(fp32.ok()) << fp32.status();
  ASSERT_TRUE(bf16.ok()) << bf16.status();
  EXPECT_EQ((*bf16)->info().precision, Precision::kBFloat16);
  auto image = ReadImageFile(dir + "/aloe_left.png", kDefaultMaxFramePixels);
  ASSERT_TRUE(image.ok()) << image.status();
  auto alignment = ComputeFovAlignment(image->cols, image->rows, Intrinsics{1000, 1000});
  ASSERT_TRUE(alignment.ok());
  auto aligned = AlignImage(*image, PixelOrder::kBgr, *alignment);
  ASSERT_TRUE(aligned.ok());
  PredictOptions stages;
  stages.stage_depths = true;
  auto a = (*fp32)->Predict({*aligned}, {stages});
  auto b = (*bf16)->Predict({*aligned}, {stages});
  ASSERT_TRUE(a.ok() && b.ok());
  std::cout << "parity fixture (tiny), aloe:\n";
  ExpectAgree("depth", (*b)[0].depth, (*a)[0].depth);
  for (int s = 0; s < 4; ++s) {
    ExpectAgree("stage r" + std::to_string(4 - s), (*b)[0].stage_depths[s],
                (*a)[0].stage_depths[s]);
  }
  // The range-domain head and the bins stay fp32; their inputs come from the backbone's
  // stage 4 in bf16, so they agree closely but not exactly.
  for (size_t k = 0; k < (*a)[0].range_domain_probabilities.size(); ++k) {
    EXPECT_NEAR((*b)[0].range_domain_probabilities[k], (*a)[0].range_domain_probabilities[k],
                0.02);
  }
  // The fp32 network is untouched by a bf16 one in the same process: still the reference.
  auto ref = testing::ReadFloats(dir + "/depth.f32");
  auto again = (*fp32)->Predict({*aligned});
  ASSERT_TRUE(again.ok());
  auto e = testing::CompareRelative((*again)[0].depth, ref);
  EXPECT_LE(e.mean, 1e-5);
}

TEST(Bf16, ThreeVtestFramesAgreeWithFp32) {
  SM4DEPTH_REQUIRE_BF16();
  cv::VideoCapture video(kVideo);
  if (!video.isOpened()) GTEST_SKIP() << kVideo << " not found (Debian's opencv-doc)";
  auto fp32 = DepthModel::CreateRandom("base07:0", WithPrecision(Precision::kFloat32));
  auto bf16 = DepthModel::CreateRandom("base07:0", WithPrecision(Precision::kBFloat16));
  ASSERT_TRUE(fp32.ok()) << fp32.status();
  ASSERT_TRUE(bf16.ok()) << bf16.status();
  std::vector<cv::Mat> frames;
  cv::Mat frame;
  for (int i = 0; i < 60 && video.read(frame); ++i) {
    if (i % 25 == 0) frames.push_back(frame.clone());  // frames 0, 25, 50
  }
  ASSERT_EQ(frames.size(), 3u);
  std::cout << "base07:0 (seeded random weights), vtest.avi frames 0, 25, 50:\n";
  for (size_t i = 0; i < frames.size(); ++i) {
    auto alignment = ComputeFovAlignment(frames[i].cols, frames[i].rows, Intrinsics{700, 700});
    ASSERT_TRUE(alignment.ok());
    auto aligned = AlignImage(frames[i], PixelOrder::kBgr, *alignment);
    ASSERT_TRUE(aligned.ok());
    auto a = (*fp32)->Predict({*aligned});
    auto b = (*bf16)->Predict({*aligned});
    ASSERT_TRUE(a.ok() && b.ok());
    ExpectAgree("frame " + std::to_string(25 * i), (*b)[0].depth, (*a)[0].depth);
  }
}

TEST(Bf16, BatchedEqualsOneByOne) {
  SM4DEPTH_REQUIRE_BF16();
  auto bf16 = DepthModel::CreateRandom("tiny:3", WithPrecision(Precision::kBFloat16));
  ASSERT_TRUE(bf16.ok()) << bf16.status();
  cv::Mat x(kAlignedHeight, kAlignedWidth, CV_32FC3), y = x.clone();
  cv::randu(x, 0.0f, 1.0f);
  cv::randu(y, 0.0f, 1.0f);
  auto both = (*bf16)->Predict({x, y});
  auto only_y = (*bf16)->Predict({y});
  ASSERT_TRUE(both.ok() && only_y.ok());
  ExpectAgree("second of a batch of two vs alone", (*both)[1].depth, (*only_y)[0].depth);
}

TEST(PrecisionErrors, Fp16OnTheCpuAndBf16WithoutTheInstructions) {
  auto fp16 = DepthModel::CreateRandom("tiny", WithPrecision(Precision::kFloat16));
  ASSERT_FALSE(fp16.ok());
  EXPECT_EQ(fp16.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(fp16.status().message().find("fp16 runs on CUDA only"), std::string::npos)
      << fp16.status();

  setenv("SM4DEPTH_DISABLE_CPU_BF16", "1", 1);
  EXPECT_FALSE(CpuSupportsBf16());
  auto bf16 = DepthModel::CreateRandom("tiny", WithPrecision(Precision::kBFloat16));
  unsetenv("SM4DEPTH_DISABLE_CPU_BF16");
  ASSERT_FALSE(bf16.ok());
  EXPECT_EQ(bf16.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(bf16.status().message().find("needs a CPU with AVX512-BF16 or AMX"),
            std::string::npos)
      << bf16.status();
}

}  // namespace
}  // namespace sm4depth
