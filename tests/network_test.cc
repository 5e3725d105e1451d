// Network-level behaviour with seeded random weights (no fixture needed): range domains,
// input-size rules, determinism, batching, flip-TTA fusion, device and precision errors.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include "sm4depth/depth_model.h"
#include "sm4depth/network_config.h"
#include "test_support.h"

namespace sm4depth {
namespace {

cv::Mat RandomImage(uint64_t seed) {
  cv::Mat m(kAlignedHeight, kAlignedWidth, CV_32FC3);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0.0, 1.0);
  return m;
}

std::unique_ptr<DepthModel> Tiny(const std::string& spec = "tiny:7") {
  auto m = DepthModel::CreateRandom(spec, ModelOptions{});
  EXPECT_TRUE(m.ok()) << m.status();
  return m.ok() ? std::move(*m) : nullptr;
}

TEST(RangeDomains, UpperBoundsFollowEquationFive) {
  EXPECT_EQ(RangeDomainUpperBounds(4), (std::vector<double>{8, 24, 48, 80}));
  EXPECT_EQ(RangeDomainUpperBounds(1), (std::vector<double>{80}));
  // K = 6: Z_min + sum_{i<=k} 2i (Z_max - Z_min) / (K (K + 1)).
  std::vector<double> b = RangeDomainUpperBounds(6, 1.0, 43.0);
  ASSERT_EQ(b.size(), 6u);
  double sum = 0;
  for (int k = 1; k <= 6; ++k) {
    sum += 2.0 * k * 42.0 / 42.0;
    EXPECT_NEAR(b[k - 1], 1.0 + sum, 1e-12);
  }
  EXPECT_NEAR(b.back(), 43.0, 1e-12);
}

TEST(InputSize, DefaultIsAcceptedAndUnsplittableSizesAreRefused) {
  NetworkConfig c = *NamedVariant("base07");
  EXPECT_TRUE(CheckInputSize(c, 424, 564).ok());
  // 480 x 640: the 15 x 20 grid's 2x2 stage has 7 x 10 = 70 tokens, which the authors'
  // reshape to ceil(15/2) = 8 rows cannot split (MODEL.md).
  absl::Status st = CheckInputSize(c, 480, 640);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(st.message().find("2x2 stage has 70 tokens"), std::string::npos) << st;
  // Too many cells for the positional table.
  EXPECT_FALSE(CheckInputSize(c, 1024, 1024).ok());
  ModelOptions o;
  o.input_height = 480;
  o.input_width = 640;
  EXPECT_FALSE(DepthModel::CreateRandom("tiny", o).ok());
}

TEST(InputSize, OtherSplittableSizesRun) {
  ModelOptions o;
  o.input_height = 384;
  o.input_width = 512;
  ASSERT_TRUE(CheckInputSize(*NamedVariant("tiny"), 384, 512).ok());
  auto m = DepthModel::CreateRandom("tiny:1", o);
  ASSERT_TRUE(m.ok()) << m.status();
  cv::Mat img(384, 512, CV_32FC3, cv::Scalar(0.4, 0.5, 0.6));
  auto p = (*m)->Predict({img});
  ASSERT_TRUE(p.ok()) << p.status();
  EXPECT_EQ((*p)[0].depth.size(), cv::Size(512, 384));
}

TEST(RandomWeights, SameSeedSameOutputOtherSeedOtherOutput) {
  auto a = Tiny("tiny:7"), b = Tiny("tiny:7"), c = Tiny("tiny:8");
  cv::Mat img = RandomImage(1);
  auto pa = a->Predict({img}), pb = b->Predict({img}), pc = c->Predict({img});
  ASSERT_TRUE(pa.ok() && pb.ok() && pc.ok());
  EXPECT_EQ(cv::norm((*pa)[0].depth, (*pb)[0].depth, cv::NORM_INF), 0.0);
  EXPECT_GT(cv::norm((*pa)[0].depth, (*pc)[0].depth, cv::NORM_INF), 1e-3);
  EXPECT_TRUE(a->info().random_weights);
  EXPECT_EQ(a->info().source, "random:tiny:7");
}

TEST(RandomWeights, OutputsAreFiniteAndPlausible) {
  auto m = Tiny();
  PredictOptions o;
  o.stage_depths = true;
  auto p = m->Predict({RandomImage(2)}, {o});
  ASSERT_TRUE(p.ok());
  double lo, hi;
  cv::minMaxLoc((*p)[0].depth, &lo, &hi);
  EXPECT_TRUE(std::isfinite(lo) && std::isfinite(hi));
  EXPECT_GT(hi, 0.0);
  EXPECT_LT(hi, 200.0);
  float sum = 0;
  for (float v : (*p)[0].range_domain_probabilities) sum += v;
  EXPECT_NEAR(sum, 1.0f, 1e-5);
  EXPECT_EQ((*p)[0].bin_centers.size(), 64u);
  EXPECT_EQ((*p)[0].stage_depths[0].size(), cv::Size(18, 14));
  EXPECT_EQ((*p)[0].stage_depths[3].size(), cv::Size(141, 106));
}

TEST(Batching, BatchOfThreeEqualsThreeSingleRuns) {
  auto m = Tiny();
  std::vector<cv::Mat> imgs = {RandomImage(3), RandomImage(4), RandomImage(5)};
  std::vector<PredictOptions> opts(3);
  opts[1].flip_tta = true;  // a flipped frame in the middle of the batch
  auto batch = m->Predict(imgs, opts);
  ASSERT_TRUE(batch.ok());
  for (int i = 0; i < 3; ++i) {
    auto single = m->Predict({imgs[i]}, {opts[i]});
    ASSERT_TRUE(single.ok());
    const cv::Mat& a = (*batch)[i].depth;
    const cv::Mat& b = (*single)[0].depth;
    auto e = testing::CompareRelative(a.ptr<float>(), b.ptr<float>(), a.total());
    EXPECT_LE(e.mean, 1e-6) << i;
    EXPECT_LE(e.max, 1e-4) << i;
  }
}

TEST(FlipTta, FusionWeightsFollowTheAuthorsMasks) {
  const int w = 564;
  cv::Mat d(2, w, CV_32F, cv::Scalar(1.0f)), back(2, w, CV_32F, cv::Scalar(3.0f));
  cv::Mat out = FuseFlipTta(d, back);
  // Left edge: m = 1, m_hat = 0 -> the flipped pass; right edge: the plain pass; middle: mean.
  EXPECT_FLOAT_EQ(out.at<float>(0, 0), 3.0f);
  EXPECT_FLOAT_EQ(out.at<float>(0, w - 1), 1.0f);
  EXPECT_FLOAT_EQ(out.at<float>(1, w / 2), 2.0f);
  // x = 0.075 of the width: m = 0.5 -> 0.5 * 3 + 0.5 * (1 + 3) / 2 = 2.5.
  const int x = static_cast<int>(std::lround(0.075 * (w - 1)));
  const double t = static_cast<double>(x) / (w - 1);
  const double m = 1.0 - std::clamp(20.0 * (t - 0.05), 0.0, 1.0);
  EXPECT_NEAR(out.at<float>(0, x), m * 3.0 + (1.0 - m) * 2.0, 1e-5);
}

TEST(ModelOptionsErrors, UnknownDeviceMissingCudaAndHalfPrecision) {
  ModelOptions o;
  o.device = "tpu:0";
  EXPECT_EQ(DepthModel::CreateRandom("tiny", o).status().code(),
            absl::StatusCode::kInvalidArgument);
  o.device = "cuda:0";
  auto cuda = DepthModel::CreateRandom("tiny", o);
  // On a machine with CUDA this succeeds; without it the error says so.
  if (!cuda.ok()) {
    EXPECT_NE(cuda.status().message().find("CUDA"), std::string::npos) << cuda.status();
  }
  o.device = "cpu";
  o.precision = Precision::kFloat16;
  // fp16 is for CUDA; bf16 on the CPU is precision_test's.
  EXPECT_EQ(DepthModel::CreateRandom("tiny", o).status().code(),
            absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(DepthModel::CreateRandom("tiny:notanumber", ModelOptions{}).ok());
  EXPECT_FALSE(DepthModel::CreateRandom("huge07", ModelOptions{}).ok());
}

TEST(ModelOptionsErrors, CudaGraphsNeedACudaDevice) {
  ModelOptions o;
  o.cuda_graphs = true;
  absl::Status st = CheckModelOptions(o);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(st.message().find("CUDA graphs need a CUDA device"), std::string::npos) << st;
  EXPECT_EQ(DepthModel::CreateRandom("tiny", o).status(), st);
  o.device = "cuda:0";
  // Without CUDA the device is refused first; with it (tests/gpu/run.sh) the model is built.
  auto cuda = DepthModel::CreateRandom("tiny", o);
  if (!cuda.ok()) {
    EXPECT_NE(cuda.status().message().find("CUDA"), std::string::npos) << cuda.status();
  } else {
    EXPECT_TRUE((*cuda)->info().cuda_graphs);
  }
  // A model without graphs reports none.
  auto plain = Tiny();
  ASSERT_NE(plain, nullptr);
  EXPECT_FALSE(plain->info().cuda_graphs);
  EXPECT_EQ(plain->captured_cuda_graphs(), 0);
  EXPECT_EQ(plain->cuda_graph_error(), "");
}

double MaxRelativeDifference(const cv::Mat& a, const cv::Mat& b) {
  cv::Mat diff, scale;
  cv::absdiff(a, b, diff);
  scale = cv::max(cv::abs(b), 1e-6);
  cv::Mat relative = diff / scale;
  double worst = 0;
  cv::minMaxLoc(relative, nullptr, &worst);
  return worst;
}

// On a CUDA device (tests/gpu/run.sh sets SM4DEPTH_TEST_DEVICE=cuda): Warmup captures one graph
// per batch size; replays, repeated and with other inputs, give what the eager forward gives;
// a flip-TTA frame uses the graph of its doubled batch; a stabilised batch runs eagerly.
TEST(CudaGraphs, ReplaysGiveTheEagerForwardsResults) {
  if (testing::TestDevice() == "cpu") {
    GTEST_SKIP() << "CUDA graphs: needs a GPU, SM4DEPTH_TEST_DEVICE=cuda (tests/gpu/run.sh)";
  }
  ModelOptions eager_options;
  eager_options.device = testing::TestDevice();
  ModelOptions graph_options = eager_options;
  graph_options.cuda_graphs = true;
  auto eager = DepthModel::CreateRandom("tiny:7", eager_options);
  auto graphs = DepthModel::CreateRandom("tiny:7", graph_options);
  ASSERT_TRUE(eager.ok()) << eager.status();
  ASSERT_TRUE(graphs.ok()) << graphs.status();
  ASSERT_TRUE((*graphs)->Warmup(2).ok());
  EXPECT_EQ((*graphs)->captured_cuda_graphs(), 2) << (*graphs)->cuda_graph_error();
  EXPECT_EQ((*graphs)->cuda_graph_error(), "");

  const cv::Mat a = RandomImage(1), b = RandomImage(2), c = RandomImage(3);
  PredictOptions flip, staged;
  flip.flip_tta = true;
  staged.stage_depths = true;
  struct Case {
    std::vector<cv::Mat> images;
    std::vector<PredictOptions> options;
  };
  const std::vector<Case> cases = {
      {{a}, {}}, {{a, b}, {}}, {{c}, {flip}}, {{b, c}, {staged, PredictOptions{}}}, {{b}, {}}};
  for (int round = 0; round < 2; ++round) {
    for (size_t k = 0; k < cases.size(); ++k) {
      auto want = (*eager)->Predict(cases[k].images, cases[k].options);
      auto got = (*graphs)->Predict(cases[k].images, cases[k].options);
      ASSERT_TRUE(want.ok() && got.ok()) << want.status() << got.status();
      for (size_t i = 0; i < want->size(); ++i) {
        const std::string where = "round " + std::to_string(round) + " case " +
                                  std::to_string(k) + " image " + std::to_string(i);
        EXPECT_LE(MaxRelativeDifference((*got)[i].depth, (*want)[i].depth), 1e-5) << where;
        EXPECT_EQ((*got)[i].range_domain_probabilities.size(),
                  (*want)[i].range_domain_probabilities.size());
        for (size_t j = 0; j < (*want)[i].bin_centers.size(); ++j) {
          EXPECT_NEAR((*got)[i].bin_centers[j], (*want)[i].bin_centers[j],
                      1e-5 * std::abs((*want)[i].bin_centers[j]) + 1e-6)
              << where;
        }
        for (int s = 0; s < 4; ++s) {
          EXPECT_EQ((*got)[i].stage_depths[s].empty(), (*want)[i].stage_depths[s].empty());
          if (!(*want)[i].stage_depths[s].empty()) {
            EXPECT_LE(MaxRelativeDifference((*got)[i].stage_depths[s], (*want)[i].stage_depths[s]),
                      1e-5)
                << where << " stage " << s;
          }
        }
      }
    }
  }
  // Batch sizes 1 and 2 only: the flip-TTA frame ran in the graph of 2.
  EXPECT_EQ((*graphs)->captured_cuda_graphs(), 2);

  // A stabilised frame: eagerly, the same as the eager model's.
  VideoStabilizer s1{StabilizerOptions{}}, s2{StabilizerOptions{}};
  PredictOptions p1, p2;
  p1.stabilizer = &s1;
  p2.stabilizer = &s2;
  for (const cv::Mat& image : {a, b}) {
    auto want = (*eager)->Predict({image}, {p1});
    auto got = (*graphs)->Predict({image}, {p2});
    ASSERT_TRUE(want.ok() && got.ok()) << want.status() << got.status();
    EXPECT_LE(MaxRelativeDifference((*got)[0].depth, (*want)[0].depth), 1e-5);
    ASSERT_TRUE((*got)[0].stabilization.has_value());
  }
  EXPECT_EQ((*graphs)->captured_cuda_graphs(), 2);
}

// The service's way in: inputs aligned straight into the model's buffers. A batch of one runs
// on the buffer itself, larger batches and flip-TTA mirrors are gathered: the same results.
TEST(PredictInputs, BufferedInputsGiveWhatAlignedImagesGive) {
  auto m = Tiny();
  const std::vector<cv::Mat> imgs = {RandomImage(3), RandomImage(4)};
  auto input = [&](const cv::Mat& img, bool mirror = false) {
    InputBuffer b = m->inputs().Acquire();
    NormalizeToChw(img, b.data(), mirror);
    return b;
  };
  auto same = [](const cv::Mat& a, const cv::Mat& b) {
    return a.size() == b.size() && std::memcmp(a.data, b.data, a.total() * sizeof(float)) == 0;
  };
  // Batch of one, no copy: bit for bit the single run over the aligned image.
  auto single = m->PredictInputs({input(imgs[0])});
  auto reference = m->Predict({imgs[0]});
  ASSERT_TRUE(single.ok() && reference.ok());
  EXPECT_TRUE(same((*single)[0].depth, (*reference)[0].depth));
  EXPECT_EQ((*single)[0].range_domain_probabilities, (*reference)[0].range_domain_probabilities);
  // Flip-TTA: the mirror is made from the input buffer; it must be the mirrored image's input.
  PredictOptions flip;
  flip.flip_tta = true;
  auto fused = m->PredictInputs({input(imgs[1])}, {flip});
  auto plain = m->PredictInputs({input(imgs[1]), input(imgs[1], /*mirror=*/true)});
  ASSERT_TRUE(fused.ok() && plain.ok());
  cv::Mat back;
  cv::flip((*plain)[1].depth, back, 1);
  EXPECT_TRUE(same((*fused)[0].depth, FuseFlipTta((*plain)[0].depth, back)));
  // A batch of two, gathered, twice (the gathered tensor is reused): as the batch of images.
  for (int round = 0; round < 2; ++round) {
    auto two = m->PredictInputs({input(imgs[0]), input(imgs[1])});
    auto two_images = m->Predict(imgs);
    ASSERT_TRUE(two.ok() && two_images.ok());
    for (int i = 0; i < 2; ++i) EXPECT_TRUE(same((*two)[i].depth, (*two_images)[i].depth)) << i;
  }
  // The inputs are the caller's: running does not change them.
  InputBuffer kept = input(imgs[0]);
  std::vector<float> copy(kept.data(), kept.data() + kept.size());
  ASSERT_TRUE(m->PredictInputs({kept}, {flip}).ok());
  EXPECT_EQ(std::memcmp(copy.data(), kept.data(), copy.size() * sizeof(float)), 0);
}

TEST(PredictInputs, NeighboursInTheRingRunAsTheyLieAndDepthMapsOwnTheOutput) {
  auto m = Tiny();
  m->inputs().UseRing(4);
  const std::vector<cv::Mat> imgs = {RandomImage(3), RandomImage(4), RandomImage(5)};
  auto in_ring = [&](uint64_t sequence, const cv::Mat& img) {
    InputBuffer b = m->inputs().AcquireInSequence(sequence);
    NormalizeToChw(img, b.data(), false);
    return b;
  };
  auto same = [](const cv::Mat& a, const cv::Mat& b) {
    return a.size() == b.size() && std::memcmp(a.data, b.data, a.total() * sizeof(float)) == 0;
  };
  auto reference = m->Predict(imgs);  // buffers from the pool's free list: gathered
  ASSERT_TRUE(reference.ok());
  const int64_t gathered = m->gathered_batches();
  EXPECT_GE(gathered, 1);
  // Sequences 0..2: slots 0..2, one block, no copy; bit for bit the gathered batch.
  auto ring = m->PredictInputs({in_ring(0, imgs[0]), in_ring(1, imgs[1]), in_ring(2, imgs[2])});
  ASSERT_TRUE(ring.ok());
  EXPECT_EQ(m->gathered_batches(), gathered) << "neighbours in the ring were copied";
  for (int i = 0; i < 3; ++i) {
    EXPECT_TRUE(same((*ring)[i].depth, (*reference)[i].depth)) << i;
    EXPECT_EQ((*ring)[i].range_domain_probabilities, (*reference)[i].range_domain_probabilities);
  }
  // Across the ring's end (slots 3, 0, 1): gathered, the same bits.
  auto wrapped = m->PredictInputs({in_ring(3, imgs[0]), in_ring(4, imgs[1]), in_ring(5, imgs[2])});
  ASSERT_TRUE(wrapped.ok());
  EXPECT_EQ(m->gathered_batches(), gathered + 1);
  for (int i = 0; i < 3; ++i) EXPECT_TRUE(same((*wrapped)[i].depth, (*reference)[i].depth)) << i;

  // The depth maps are views of the network's output that keep it alive: they outlive the
  // batch and later runs unchanged, and the frames of one batch do not share pixels.
  std::vector<cv::Mat> kept = {(*ring)[0].depth, (*ring)[1].depth};
  const cv::Mat copy0 = kept[0].clone(), copy1 = kept[1].clone();
  ring = absl::InternalError("dropped");
  reference = absl::InternalError("dropped");
  for (int i = 0; i < 2; ++i) ASSERT_TRUE(m->PredictInputs({in_ring(8, imgs[2])}).ok());
  EXPECT_TRUE(same(kept[0], copy0));
  EXPECT_TRUE(same(kept[1], copy1));
  kept[0].setTo(cv::Scalar(-1.0f));
  EXPECT_TRUE(same(kept[1], copy1));
  EXPECT_EQ(kept[0].type(), CV_32F);
  EXPECT_TRUE(kept[0].isContinuous());
  // Resizing such a Mat in place takes OpenCV's own memory.
  kept[0].create(10, 10, CV_32F);
  kept[0].setTo(cv::Scalar(1.0f));
  EXPECT_EQ(cv::sum(kept[0])[0], 100.0);
}

TEST(PredictInputs, RefusesBuffersOfAnotherSize) {
  auto m = Tiny();
  InputPool other(kAlignedWidth, kAlignedHeight - 32);
  auto r = m->PredictInputs({other.Acquire()});
  EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("564x392"), std::string::npos) << r.status();
  EXPECT_FALSE(m->PredictInputs({InputBuffer()}).ok());
  EXPECT_FALSE(m->PredictInputs({m->inputs().Acquire()}, {PredictOptions{}, PredictOptions{}}).ok());
}

TEST(Predict, RejectsWrongImageTypeOrSize) {
  auto m = Tiny();
  EXPECT_FALSE(m->Predict({cv::Mat(424, 564, CV_8UC3)}).ok());
  EXPECT_FALSE(m->Predict({cv::Mat(400, 564, CV_32FC3)}).ok());
  EXPECT_FALSE(m->Predict({RandomImage(1)}, {PredictOptions{}, PredictOptions{}}).ok());
  auto none = m->Predict({});
  ASSERT_TRUE(none.ok());
  EXPECT_TRUE(none->empty());
}

}  // namespace
}  // namespace sm4depth
