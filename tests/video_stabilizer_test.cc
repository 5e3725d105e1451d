// The stabiliser's mechanism on synthetic sequences (no network, no trained weights): scale
// jitter removed, a real zoom followed, cuts and gaps reset, static pixels filtered and moving
// ones untouched, and everything off means the input back unchanged.
#include "sm4depth/video_stabilizer.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <set>

#include <opencv2/imgproc.hpp>

#include "sm4depth/fov_alignment.h"

namespace sm4depth {
namespace {

std::vector<float> BaseCenters(int n = 64) {
  std::vector<float> c(n);
  for (int i = 0; i < n; ++i) c[i] = 0.5f + 0.4f * static_cast<float>(i);  // 0.5 .. 25.7 m
  return c;
}

std::vector<float> Scaled(const std::vector<float>& c, double s) {
  std::vector<float> out(c.size());
  for (size_t i = 0; i < c.size(); ++i) out[i] = static_cast<float>(c[i] * s);
  return out;
}

const std::vector<float> kDomains = {0.7f, 0.2f, 0.07f, 0.03f};

cv::Mat StaticImage() {
  cv::Mat img(48, 64, CV_8UC3);
  for (int y = 0; y < img.rows; ++y) {
    for (int x = 0; x < img.cols; ++x) img.at<cv::Vec3b>(y, x) = cv::Vec3b(x * 4, y * 5, 90);
  }
  return img;
}

// Mean |ln(c_t[i] / c_{t-1}[i])| over bins and frames.
double Variation(const std::vector<std::vector<float>>& seq) {
  double sum = 0;
  int n = 0;
  for (size_t t = 1; t < seq.size(); ++t) {
    for (size_t i = 0; i < seq[t].size(); ++i) {
      sum += std::abs(std::log(seq[t][i] / seq[t - 1][i]));
      ++n;
    }
  }
  return sum / n;
}

TEST(VideoStabilizer, FivePercentScaleJitterIsReducedAtLeastFourTimes) {
  VideoStabilizer s(StabilizerOptions{});
  std::mt19937 rng(3);
  std::normal_distribution<double> jitter(0.0, 0.05);
  const cv::Mat img = StaticImage();
  std::vector<std::vector<float>> raw, used;
  for (int t = 0; t < 200; ++t) {
    raw.push_back(Scaled(BaseCenters(), 1.0 + jitter(rng)));
    StabilizerReport r;
    used.push_back(s.StabilizeCenters(raw.back(), kDomains, img, 0, &r));
    EXPECT_EQ(r.reset, t == 0) << t << " " << r.reset_reason;
    if (t > 0) {
      EXPECT_TRUE(r.scale_applied);
    }
  }
  const double ratio = Variation(raw) / Variation(used);
  EXPECT_GE(ratio, 4.0) << "raw " << Variation(raw) << ", used " << Variation(used);
}

TEST(VideoStabilizer, ASlowZoomIsFollowedWithinTheHalfLifesLag) {
  StabilizerOptions o;
  o.half_life_frames = 8;
  VideoStabilizer s(o);
  const cv::Mat img = StaticImage();
  // The scene's scale grows 1 % a frame for 120 frames.
  std::vector<double> raw_scale, used_scale;
  for (int t = 0; t < 120; ++t) {
    const double k = std::pow(1.01, t);
    StabilizerReport r;
    std::vector<float> used = s.StabilizeCenters(Scaled(BaseCenters(), k), kDomains, img, 0, &r);
    EXPECT_FALSE(t > 0 && r.reset) << t << " " << r.reset_reason;
    raw_scale.push_back(k);
    used_scale.push_back(used[10] / BaseCenters()[10]);
  }
  // An exponential average trails a ramp by (1 - alpha) / alpha frames: 11.05 for a half-life
  // of 8. After the transient the used scale is the raw scale of at most 1.5 half-lives ago.
  const int lag = static_cast<int>(std::ceil(1.5 * o.half_life_frames));
  for (int t = 60; t < 120; ++t) {
    EXPECT_LT(used_scale[t], raw_scale[t]);
    EXPECT_GE(used_scale[t], raw_scale[t - lag]) << t;
  }
}

TEST(VideoStabilizer, CutsAndGapsResetAndTheFrameAfterIsTheRawOne) {
  StabilizerOptions o;
  VideoStabilizer s(o);
  const cv::Mat img = StaticImage();
  cv::Mat other(48, 64, CV_8UC3, cv::Scalar(240, 240, 240));
  int64_t ts = 1'000'000;
  auto step = [&](const std::vector<float>& c, const std::vector<float>& d, const cv::Mat& im,
                  int64_t t) {
    StabilizerReport r;
    std::vector<float> used = s.StabilizeCenters(c, d, im, t, &r);
    return std::make_pair(r, used);
  };
  for (int t = 0; t < 10; ++t) step(Scaled(BaseCenters(), 1.0 + 0.01 * (t % 2)), kDomains, img, ts += 33'000);

  // The image changes completely (same scale, same domains).
  auto [r1, used1] = step(BaseCenters(), kDomains, other, ts += 33'000);
  EXPECT_TRUE(r1.reset);
  EXPECT_EQ(r1.reset_reason, "image");
  EXPECT_EQ(used1, BaseCenters());
  step(BaseCenters(), kDomains, other, ts += 33'000);
  // The range-domain distribution jumps (indoor to outdoor).
  auto [r2, used2] = step(Scaled(BaseCenters(), 1.2), {0.05f, 0.1f, 0.25f, 0.6f}, other, ts += 33'000);
  EXPECT_TRUE(r2.reset);
  EXPECT_EQ(r2.reset_reason, "range domains");
  EXPECT_EQ(used2, Scaled(BaseCenters(), 1.2));
  // The raw scale jumps by 2x.
  auto [r3, used3] = step(Scaled(BaseCenters(), 2.4), {0.05f, 0.1f, 0.25f, 0.6f}, other, ts += 33'000);
  EXPECT_TRUE(r3.reset);
  EXPECT_EQ(r3.reset_reason, "scale");
  EXPECT_EQ(used3, Scaled(BaseCenters(), 2.4));
  // A two-second gap.
  auto [r4, used4] = step(Scaled(BaseCenters(), 2.4), {0.05f, 0.1f, 0.25f, 0.6f}, other, ts += 2'000'000);
  EXPECT_TRUE(r4.reset);
  EXPECT_EQ(r4.reset_reason, "gap");
  // And then it stabilises again.
  auto [r5, used5] = step(Scaled(BaseCenters(), 2.5), {0.05f, 0.1f, 0.25f, 0.6f}, other, ts += 33'000);
  EXPECT_FALSE(r5.reset);
  EXPECT_TRUE(r5.scale_applied);
  EXPECT_NE(used5, Scaled(BaseCenters(), 2.5));
}

// Frames meant to be far apart (--stride 15 at 10 fps: 1.5 s; the newest frame of a live camera
// whenever a slow network is ready) are not gaps: every one of them reset, and stabilisation
// did nothing. A step far longer than the stream's usual one still is.
TEST(VideoStabilizer, FramesMeantToBeFarApartAreNotGapsButAPauseIs) {
  VideoStabilizer s(StabilizerOptions{});
  const cv::Mat img = StaticImage();
  int64_t ts = 1'000'000;
  StabilizerReport r;
  for (int t = 0; t < 10; ++t) {
    s.StabilizeCenters(Scaled(BaseCenters(), 1.0 + 0.01 * (t % 2)), kDomains, img,
                       ts += 1'500'000 + 100'000 * (t % 3), &r);  // 1.5 to 1.7 s apart
    EXPECT_EQ(r.reset, t == 0) << t << ": " << r.reset_reason;
  }
  EXPECT_TRUE(r.scale_applied);
  s.StabilizeCenters(BaseCenters(), kDomains, img, ts += 7'000'000, &r);  // over 4x the usual
  EXPECT_TRUE(r.reset);
  EXPECT_EQ(r.reset_reason, "gap");
  // Under max_gap_us, a step 4x the usual one is not a gap (a 30 fps stream dropping frames).
  VideoStabilizer fast(StabilizerOptions{});
  ts = 1'000'000;
  for (int t = 0; t < 5; ++t) fast.StabilizeCenters(BaseCenters(), kDomains, img, ts += 33'000, &r);
  fast.StabilizeCenters(BaseCenters(), kDomains, img, ts += 500'000, &r);
  EXPECT_FALSE(r.reset) << r.reset_reason;
}

TEST(VideoStabilizer, StaticPixelsAreFilteredAndMovingOnesPassThrough) {
  VideoStabilizer s(StabilizerOptions{});
  std::mt19937 rng(5);
  std::normal_distribution<float> noise(0.0f, 0.02f);
  std::vector<cv::Mat> images, raw, filtered;
  for (int t = 0; t < 60; ++t) {
    cv::Mat img = StaticImage();
    // A bright square moves across the left half.
    const int x0 = (t * 2) % 24;
    cv::rectangle(img, cv::Rect(x0, 10, 8, 8), cv::Scalar(255, 255, 255), cv::FILLED);
    cv::Mat depth(48, 64, CV_32F);
    for (int y = 0; y < 48; ++y) {
      for (int x = 0; x < 64; ++x) depth.at<float>(y, x) = 5.0f * (1.0f + noise(rng));
    }
    StabilizerReport r;
    s.StabilizeCenters(BaseCenters(), kDomains, img, 0, &r);
    cv::Mat out = depth.clone();
    s.FilterDepth(out, &r);  // in place
    EXPECT_EQ(r.pixels_applied, t > 0);
    // Where the image changed by more than 10 grey levels, the depth is the network's.
    if (t > 0) {
      cv::Mat g, g0, diff;
      cv::cvtColor(img, g, cv::COLOR_BGR2GRAY);
      cv::cvtColor(images.back(), g0, cv::COLOR_BGR2GRAY);
      cv::absdiff(g, g0, diff);
      int moving = 0;
      for (int y = 0; y < 48; ++y) {
        for (int x = 0; x < 64; ++x) {
          if (diff.at<uchar>(y, x) > 10) {
            ++moving;
            EXPECT_EQ(out.at<float>(y, x), depth.at<float>(y, x));
          }
        }
      }
      EXPECT_GT(moving, 0);
    }
    images.push_back(img);
    raw.push_back(depth);
    filtered.push_back(out);
  }
  const double f_raw = Flicker(images, raw), f_used = Flicker(images, filtered);
  EXPECT_LE(f_used, 0.5 * f_raw) << "raw " << f_raw << ", filtered " << f_used;
}

TEST(VideoStabilizer, BothPartsOffGiveTheInputBackUnchanged) {
  StabilizerOptions o;
  o.scale = false;
  o.pixels = false;
  VideoStabilizer s(o);
  std::mt19937 rng(9);
  for (int t = 0; t < 20; ++t) {
    std::vector<float> c = Scaled(BaseCenters(), 1.0 + 0.05 * (rng() % 3));
    cv::Mat depth(48, 64, CV_32F, cv::Scalar(3.0f + t));
    StabilizerReport r;
    EXPECT_EQ(s.StabilizeCenters(c, kDomains, StaticImage(), 0, &r), c);
    const cv::Mat before = depth.clone();
    s.FilterDepth(depth, &r);
    EXPECT_EQ(cv::norm(depth, before, cv::NORM_INF), 0);
    EXPECT_FALSE(r.scale_applied);
    EXPECT_FALSE(r.pixels_applied);
  }
}

// The service's stabiliser looks at the network's input (GreyFromInput into a GreyBuffer),
// a library caller's at the RGB image (StabilizeCenters): the same grey, so the same resets,
// the same filtered pixels and, to float rounding, the same depth.
TEST(VideoStabilizer, TheNetworksInputAndItsRgbImageAreTheSameToTheStabiliser) {
  VideoStabilizer from_image{StabilizerOptions{}}, from_input{StabilizerOptions{}};
  std::mt19937 rng(11);
  std::normal_distribution<float> noise(0.0f, 0.02f);
  for (int t = 0; t < 30; ++t) {
    cv::Mat img = StaticImage();
    cv::rectangle(img, cv::Rect((t * 3) % 40, 12, 10, 10), cv::Scalar(250, 30, 200), cv::FILLED);
    if (t == 20) img = cv::Scalar(240, 240, 240);  // a cut: the histogram test resets
    cv::Mat rgb;
    img.convertTo(rgb, CV_32FC3, 1 / 255.0);
    std::vector<float> chw(3 * rgb.total());
    NormalizeToChw(rgb, chw.data());
    cv::Mat depth(48, 64, CV_32F);
    for (int y = 0; y < 48; ++y) {
      for (int x = 0; x < 64; ++x) depth.at<float>(y, x) = 5.0f * (1.0f + noise(rng));
    }
    const std::vector<float> c = Scaled(BaseCenters(), 1.0 + 0.03 * std::sin(t));
    StabilizerReport r1, r2;
    const std::vector<float> u1 = from_image.StabilizeCenters(c, kDomains, rgb, 0, &r1);
    cv::Mat grey = from_input.GreyBuffer(48, 64);
    GreyFromInput(chw.data(), 48, 64, &grey);
    const std::vector<float> u2 = from_input.StabilizeCentersOnGrey(c, kDomains, grey, 0, &r2);
    cv::Mat d1 = depth.clone(), d2 = depth.clone();
    from_image.FilterDepth(d1, &r1);
    from_input.FilterDepth(d2, &r2);
    EXPECT_EQ(u1, u2) << t;
    EXPECT_EQ(r1.reset, r2.reset) << t;
    EXPECT_EQ(r1.reset_reason, r2.reset_reason) << t;
    EXPECT_EQ(r1.pixels_applied, r2.pixels_applied) << t;
    EXPECT_LE(cv::norm(d1, d2, cv::NORM_INF), 1e-5) << t;
    if (t == 20) {
      EXPECT_EQ(r2.reset_reason, "image");
    }
    if (t != 0 && t != 20 && t != 21) {
      EXPECT_TRUE(r2.pixels_applied) << t;  // 21: cut back
    }
  }
}

// Counts the buffers cv::Mat allocates while it is OpenCV's default allocator (delegating to
// OpenCV's own; static, since the Mats it made come back to it when they go).
class CountingMatAllocator : public cv::MatAllocator {
 public:
  cv::UMatData* allocate(int dims, const int* sizes, int type, void* data, size_t* step,
                         cv::AccessFlag flags, cv::UMatUsageFlags usage) const override {
    cv::UMatData* u = base_->allocate(dims, sizes, type, data, step, flags, usage);
    if (u != nullptr) {
      u->currAllocator = this;
      if (data == nullptr) ++allocations;
    }
    return u;
  }
  bool allocate(cv::UMatData* u, cv::AccessFlag flags, cv::UMatUsageFlags usage) const override {
    return base_->allocate(u, flags, usage);
  }
  void deallocate(cv::UMatData* u) const override { base_->deallocate(u); }
  void unmap(cv::UMatData* u) const override {
    if (u->urefcount == 0 && u->refcount == 0) deallocate(u);
  }
  mutable int64_t allocations = 0;

 private:
  const cv::MatAllocator* base_ = cv::Mat::getStdAllocator();
};

// Grey buffers are handed out again once no frame looks at them, and never while one does;
// with pixel filtering, a steady stream's frames allocate no image buffer (the depth is
// filtered in place and copied into the one kept for the next frame).
TEST(VideoStabilizer, GreyBuffersAreReusedOnlyWhenNoFrameHoldsThem) {
  static CountingMatAllocator* counting = new CountingMatAllocator;
  cv::MatAllocator* previous = cv::Mat::getDefaultAllocator();
  cv::Mat::setDefaultAllocator(counting);
  VideoStabilizer s{StabilizerOptions{}};
  std::set<const uchar*> seen;
  cv::Mat depth(48, 64, CV_32F, cv::Scalar(4.0f));
  int64_t warm = 0;
  for (int t = 0; t < 40; ++t) {
    if (t == 6) warm = counting->allocations;
    const int batch = 1 + t % 3;  // 1, 2 or 3 frames of the stream between the two steps
    std::vector<cv::Mat> held;
    std::vector<StabilizerReport> r(batch);
    for (int j = 0; j < batch; ++j) {
      cv::Mat grey = s.GreyBuffer(48, 64);
      for (const cv::Mat& h : held) EXPECT_NE(grey.data, h.data) << "a buffer still in use";
      grey = cv::Scalar(100 + j);
      s.StabilizeCentersOnGrey(BaseCenters(), kDomains, grey, 0, &r[j]);
      held.push_back(grey);
      seen.insert(grey.data);
    }
    held.clear();
    for (int j = 0; j < batch; ++j) s.FilterDepth(depth, &r[j]);
  }
  const int64_t steady = counting->allocations - warm;
  cv::Mat::setDefaultAllocator(previous);
  EXPECT_EQ(steady, 0) << "image buffers allocated by frames 6 to 39";
  EXPECT_LE(seen.size(), 5u) << "a steady stream cycles through a few buffers";
  // Frames of another size: the buffers follow.
  cv::Mat other = s.GreyBuffer(24, 32);
  EXPECT_EQ(other.rows, 24);
  EXPECT_EQ(other.cols, 32);
  EXPECT_EQ(other.type(), CV_32F);
}

}  // namespace
}  // namespace sm4depth
