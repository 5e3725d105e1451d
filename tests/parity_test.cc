// Parity against ../shared/fixtures/parity-tiny: the fixture's sharpened tiny network, in the
// authors' torch.save layout and as safetensors, must reproduce the float64 reference outputs.
#include <gtest/gtest.h>

#include <cstring>
#include <iostream>
#include <map>
#include <memory>

#include <nlohmann/json.hpp>

#include "sm4depth/depth_model.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/image_decode.h"
#include "test_support.h"

namespace sm4depth {
namespace {

using ::sm4depth::testing::CompareRelative;
using ::sm4depth::testing::MaxAbsDiff;
using ::sm4depth::testing::ReadFloats;

constexpr double kMeanRel = 1e-5;
constexpr double kMaxRel = 5e-4;
constexpr double kMaxAbsImage = 1e-5;

void ExpectClose(const std::string& what, const cv::Mat& got, const std::vector<float>& ref) {
  auto e = CompareRelative(got, ref);
  std::cout << "  " << what << ": mean rel " << e.mean << ", max rel " << e.max << "\n";
  EXPECT_LE(e.mean, kMeanRel) << what;
  EXPECT_LE(e.max, kMaxRel) << what;
}

void ExpectClose(const std::string& what, const std::vector<float>& got,
                 const std::vector<float>& ref) {
  ASSERT_EQ(got.size(), ref.size()) << what;
  auto e = CompareRelative(got.data(), ref.data(), ref.size());
  std::cout << "  " << what << ": mean rel " << e.mean << ", max rel " << e.max << "\n";
  EXPECT_LE(e.mean, kMeanRel) << what;
  EXPECT_LE(e.max, kMaxRel) << what;
}

cv::Mat AlignedAloe(const std::string& dir) {
  auto image = ReadImageFile(dir + "/aloe_left.png", kDefaultMaxFramePixels);
  EXPECT_TRUE(image.ok()) << image.status();
  auto alignment = ComputeFovAlignment(image->cols, image->rows, Intrinsics{1000, 1000});
  EXPECT_TRUE(alignment.ok()) << alignment.status();
  auto aligned = AlignImage(*image, PixelOrder::kBgr, *alignment);
  EXPECT_TRUE(aligned.ok()) << aligned.status();
  return *aligned;
}

TEST(FixtureAlignment, AloeMatchesReferenceRectangleAndPixels) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  auto image = ReadImageFile(dir + "/aloe_left.png", kDefaultMaxFramePixels);
  ASSERT_TRUE(image.ok()) << image.status();
  auto a = ComputeFovAlignment(image->cols, image->rows, Intrinsics{1000, 1000});
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->source, (PixelRect{160, 217, 982, 738}));
  auto aligned = AlignImage(*image, PixelOrder::kBgr, *a);
  ASSERT_TRUE(aligned.ok());
  auto ref = ReadFloats(dir + "/aligned_rgb_hwc.f32");
  ASSERT_EQ(aligned->total() * 3, ref.size());
  double diff = MaxAbsDiff(aligned->ptr<float>(), ref.data(), ref.size());
  std::cout << "  aligned RGB max abs diff " << diff << "\n";
  EXPECT_LE(diff, kMaxAbsImage);

  std::vector<float> input(3 * kAlignedHeight * kAlignedWidth);
  NormalizeToChw(*aligned, input.data());
  auto ref_input = ReadFloats(dir + "/input_nchw.f32");
  ASSERT_EQ(input.size(), ref_input.size());
  double in_diff = MaxAbsDiff(input.data(), ref_input.data(), input.size());
  std::cout << "  normalised input max abs diff " << in_diff << "\n";
  EXPECT_LE(in_diff, kMaxAbsImage);

  // The service's one pass from the image to the input (no aligned image between): the same
  // bits as the two passes above.
  std::vector<float> direct(input.size(), -1.0f);
  ASSERT_TRUE(AlignImageToInput(*image, PixelOrder::kBgr, *a, direct.data()).ok());
  EXPECT_EQ(std::memcmp(direct.data(), input.data(), input.size() * sizeof(float)), 0);
  EXPECT_LE(MaxAbsDiff(direct.data(), ref_input.data(), direct.size()), kMaxAbsImage);
}

TEST(FixtureAlignment, BaboonPadsWhiteOnEverySide) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  auto image = ReadImageFile(dir + "/baboon.png", kDefaultMaxFramePixels);
  ASSERT_TRUE(image.ok()) << image.status();
  auto a = ComputeFovAlignment(image->cols, image->rows, Intrinsics{700, 700, 300.0, 200.0});
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->source, (PixelRect{-37, -36, 688, 516}));
  EXPECT_TRUE(a->needs_padding());
  auto aligned = AlignImage(*image, PixelOrder::kBgr, *a);
  ASSERT_TRUE(aligned.ok());
  auto ref = ReadFloats(dir + "/aligned_pad_rgb_hwc.f32");
  ASSERT_EQ(aligned->total() * 3, ref.size());
  double diff = MaxAbsDiff(aligned->ptr<float>(), ref.data(), ref.size());
  std::cout << "  padded aligned RGB max abs diff " << diff << "\n";
  EXPECT_LE(diff, kMaxAbsImage);
  // The corner is outside the image: white.
  EXPECT_FLOAT_EQ(aligned->at<cv::Vec3f>(0, 0)[0], 1.0f);
}

TEST(FixtureAlignment, AllTenCamerasMatchReferenceRectangles) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const auto cases =
      nlohmann::json::parse(testing::ReadFileBytes(dir + "/fov_cases.json"), nullptr, false);
  ASSERT_FALSE(cases.is_discarded());
  ASSERT_TRUE(cases.is_array());
  ASSERT_EQ(cases.size(), 10u);
  for (const nlohmann::json& c : cases) {
    Intrinsics k{c.at("fx").get<double>(), c.at("fy").get<double>()};
    if (!c.at("cx").is_null()) k.cx = c.at("cx").get<double>();
    if (!c.at("cy").is_null()) k.cy = c.at("cy").get<double>();
    const int w = c.at("width").get<int>();
    const int h = c.at("height").get<int>();
    auto a = ComputeFovAlignment(w, h, k);
    ASSERT_TRUE(a.ok()) << a.status();
    const auto& r = c.at("source_rect");
    EXPECT_EQ(a->source, (PixelRect{r.at(0).get<int64_t>(), r.at(1).get<int64_t>(),
                                    r.at(2).get<int64_t>(), r.at(3).get<int64_t>()}))
        << w << "x" << h << " fx=" << k.fx;
  }
}

class CheckpointParity : public ::testing::TestWithParam<std::string> {};

TEST_P(CheckpointParity, ReproducesEveryReferenceOutput) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  std::cout << GetParam() << ":\n";
  ModelOptions options;
  options.device = testing::TestDevice();
  std::cout << "device " << options.device << "\n";
  auto model = DepthModel::Load(dir + "/" + GetParam(), options);
  ASSERT_TRUE(model.ok()) << model.status();
  EXPECT_EQ((*model)->info().variant, "tiny");
  EXPECT_EQ((*model)->info().config.range_domains, 4);
  EXPECT_EQ((*model)->info().config.bins, 64);

  cv::Mat aligned = AlignedAloe(dir);
  PredictOptions with_stages;
  with_stages.stage_depths = true;
  auto pred = (*model)->Predict({aligned}, {with_stages});
  ASSERT_TRUE(pred.ok()) << pred.status();
  const DepthPrediction& p = (*pred)[0];
  ExpectClose("depth", p.depth, ReadFloats(dir + "/depth.f32"));
  ExpectClose("stage4", p.stage_depths[0], ReadFloats(dir + "/stage4.f32"));
  ExpectClose("stage3", p.stage_depths[1], ReadFloats(dir + "/stage3.f32"));
  ExpectClose("stage2", p.stage_depths[2], ReadFloats(dir + "/stage2.f32"));
  ExpectClose("stage1", p.stage_depths[3], ReadFloats(dir + "/stage1.f32"));
  ExpectClose("bin centres", p.bin_centers, ReadFloats(dir + "/centers.f32"));
  ExpectClose("range-domain probabilities", p.range_domain_probabilities,
              ReadFloats(dir + "/rd_probs.f32"));

  auto a = ComputeFovAlignment(1282, 1110, Intrinsics{1000, 1000});
  ASSERT_TRUE(a.ok());
  ExpectClose("depth on the original grid", MapToOriginal(p.depth, *a),
              ReadFloats(dir + "/depth_original.f32"));

  PredictOptions flip;
  flip.flip_tta = true;
  auto flipped = (*model)->Predict({aligned}, {flip});
  ASSERT_TRUE(flipped.ok()) << flipped.status();
  ExpectClose("flip-TTA depth", (*flipped)[0].depth, ReadFloats(dir + "/depth_flip_tta.f32"));
  // Probabilities and centres reported with flip TTA are those of the unflipped pass.
  ExpectClose("flip-TTA bin centres", (*flipped)[0].bin_centers, ReadFloats(dir + "/centers.f32"));
  ExpectClose("flip-TTA probabilities", (*flipped)[0].range_domain_probabilities,
              ReadFloats(dir + "/rd_probs.f32"));
}

INSTANTIATE_TEST_SUITE_P(BothFormats, CheckpointParity,
                         ::testing::Values("checkpoint.pth", "model.safetensors"),
                         [](const auto& info) {
                           return info.param == "checkpoint.pth" ? std::string("TorchZip")
                                                                 : std::string("Safetensors");
                         });

}  // namespace
}  // namespace sm4depth
