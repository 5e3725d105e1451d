// Reduced precision against fp32 (bf16 on this CPU; fp16 and bf16 on CUDA when
// SM4DEPTH_TEST_DEVICE=cuda, as tests/gpu/run.sh runs it): on the parity fixture's image with its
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
  o.device = testing::TestDevice();
  o.precision = p;
  return o;
}

// The reduced precisions the test device runs.
std::vector<Precision> LowPrecisions() {
  if (testing::TestDevice() != "cpu") return {Precision::kFloat16, Precision::kBFloat16};
  if (CpuSupportsBf16()) return {Precision::kBFloat16};
  return {};
}

#define SM4DEPTH_REQUIRE_LOW_PRECISION()                                             \
  if (LowPrecisions().empty()) {                                                    \
    GTEST_SKIP() << "this CPU has neither AVX512-BF16 nor AMX: bf16 not checked"; \
  }

TEST(ReducedPrecision, FixtureImageAgreesWithFp32) {
  SM4DEPTH_REQUIRE_LOW_PRECISION();
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  auto fp32 = DepthModel::Load(dir + "/checkpoint.pth", WithPrecision(Precision::kFloat32));
  ASSERT_TRUE(fp32.ok()) << fp32.status();
  auto image = ReadImageFile(dir + "/aloe_left.png", kDefaultMaxFramePixels);
  ASSERT_TRUE(image.ok()) << image.status();
  auto alignment = ComputeFovAlignment(image->cols, image->rows, Intrinsics{1000, 1000});
  ASSERT_TRUE(alignment.ok());
  auto aligned = AlignImage(*image, PixelOrder::kBgr, *alignment);
  ASSERT_TRUE(aligned.ok());
  PredictOptions stages;
  stages.stage_depths = true;
  auto a = (*fp32)->Predict({*aligned}, {stages});
  ASSERT_TRUE(a.ok()) << a.status();
  for (Precision p : LowPrecisions()) {
    auto low = DepthModel::Load(dir + "/checkpoint.pth", WithPrecision(p));
    ASSERT_TRUE(low.ok()) << low.status();
    EXPECT_EQ((*low)->info().precision, p);
    auto b = (*low)->Predict({*aligned}, {stages});
    ASSERT_TRUE(b.ok()) << b.status();
    std::cout << "parity fixture (tiny), aloe, " << PrecisionName(p) << " on "
              << testing::TestDevice() << ":\n";
    ExpectAgree("depth", (*b)[0].depth, (*a)[0].depth);
    for (int s = 0; s < 4; ++s) {
      ExpectAgree("stage r" + std::to_string(4 - s), (*b)[0].stage_depths[s],
                  (*a)[0].stage_depths[s]);
    }
    // The range-domain head and the bins stay fp32; their inputs come from the backbone's
    // stage 4 in the low type, so they agree closely but not exactly.
    for (size_t k = 0; k < (*a)[0].range_domain_probabilities.size(); ++k) {
      EXPECT_NEAR((*b)[0].range_domain_probabilities[k], (*a)[0].range_domain_probabilities[k],
                  0.02);
    }
  }
  // The fp32 network is untouched by low-precision ones in the same process: still the reference.
  auto ref = testing::ReadFloats(dir + "/depth.f32");
  auto again = (*fp32)->Predict({*aligned});
  ASSERT_TRUE(again.ok());
  auto e = testing::CompareRelative((*again)[0].depth, ref);
  EXPECT_LE(e.mean, 1e-5);
}

TEST(ReducedPrecision, ThreeVtestFramesAgreeWithFp32) {
  SM4DEPTH_REQUIRE_LOW_PRECISION();
  cv::VideoCapture video(kVideo);
  if (!video.isOpened()) GTEST_SKIP() << kVideo << " not found (Debian's opencv-doc)";
  std::vector<cv::Mat> aligned;
  cv::Mat frame;
  for (int i = 0; i < 60 && video.read(frame); ++i) {
    if (i % 25 != 0) continue;  // frames 0, 25, 50
    auto alignment = ComputeFovAlignment(frame.cols, frame.rows, Intrinsics{700, 700});
    ASSERT_TRUE(alignment.ok());
    auto a = AlignImage(frame, PixelOrder::kBgr, *alignment);
    ASSERT_TRUE(a.ok());
    aligned.push_back(*a);
  }
  ASSERT_EQ(aligned.size(), 3u);
  std::vector<cv::Mat> ref;
  {
    auto fp32 = DepthModel::CreateRandom("base07:0", WithPrecision(Precision::kFloat32));
    ASSERT_TRUE(fp32.ok()) << fp32.status();
    for (const cv::Mat& a : aligned) {
      auto r = (*fp32)->Predict({a});
      ASSERT_TRUE(r.ok()) << r.status();
      ref.push_back((*r)[0].depth);
    }
  }
  for (Precision p : LowPrecisions()) {
    auto low = DepthModel::CreateRandom("base07:0", WithPrecision(p));
    ASSERT_TRUE(low.ok()) << low.status();
    std::cout << "base07:0 (seeded random weights), vtest.avi frames 0, 25, 50, "
              << PrecisionName(p) << " on " << testing::TestDevice() << ":\n";
    for (size_t i = 0; i < aligned.size(); ++i) {
      auto b = (*low)->Predict({aligned[i]});
      ASSERT_TRUE(b.ok()) << b.status();
      ExpectAgree("frame " + std::to_string(25 * i), (*b)[0].depth, ref[i]);
    }
  }
}

TEST(ReducedPrecision, BatchedEqualsOneByOne) {
  SM4DEPTH_REQUIRE_LOW_PRECISION();
  cv::Mat x(kAlignedHeight, kAlignedWidth, CV_32FC3), y = x.clone();
  cv::randu(x, 0.0f, 1.0f);
  cv::randu(y, 0.0f, 1.0f);
  for (Precision p : LowPrecisions()) {
    auto low = DepthModel::CreateRandom("tiny:3", WithPrecision(p));
    ASSERT_TRUE(low.ok()) << low.status();
    auto both = (*low)->Predict({x, y});
    auto only_y = (*low)->Predict({y});
    ASSERT_TRUE(both.ok() && only_y.ok());
    ExpectAgree(std::string(PrecisionName(p)) + ": second of a batch of two vs alone",
                (*both)[1].depth, (*only_y)[0].depth);
  }
}

TEST(PrecisionErrors, Fp16OnTheCpuAndBf16WithoutTheInstructions) {
  if (testing::TestDevice() != "cpu") GTEST_SKIP() << "CPU errors";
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
