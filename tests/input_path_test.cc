// The pixels' way into and out of the network, as the service takes it (issue 12): one pass
// between the request's bytes and the network's input, and in the steady state no allocation
// of a frame-sized buffer on the way in, and only the answer's own bytes on the way out.
//
// Allocations are counted by this binary's own malloc family, which hands every call on to
// glibc's and counts, per thread, those of at least kLarge bytes: the input at 564 x 424 is
// 2.9 MB, a 1920 x 1080 BGR image 6.2 MB, its FLOAT16 depth 4.1 MB; the buffers that stay
// (taps, one aligned row) are under 16 KB.
#include <gtest/gtest.h>

#include <malloc.h>

#include <cerrno>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>
#include <thread>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "frame_processing.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/image_decode.h"
#include "sm4depth/model_input.h"
#include "sm4depth/video_stabilizer.h"

extern "C" {
void* __libc_malloc(size_t);
void* __libc_calloc(size_t, size_t);
void* __libc_realloc(void*, size_t);
void* __libc_memalign(size_t, size_t);
}

namespace {
constexpr size_t kLarge = 256 * 1024;
thread_local int64_t large_allocations = 0;
inline void Count(size_t bytes) {
  if (bytes >= kLarge) ++large_allocations;
}
}  // namespace

// Sanitizer builds bring their own allocator: there the counting is off and the test says so.
#if !defined(__SANITIZE_ADDRESS__) && !defined(__SANITIZE_THREAD__)
#define SM4DEPTH_COUNTING_MALLOC 1
extern "C" {
void* malloc(size_t n) {
  Count(n);
  return __libc_malloc(n);
}
void* calloc(size_t n, size_t size) {
  Count(n * size);
  return __libc_calloc(n, size);
}
void* realloc(void* p, size_t n) {
  Count(n);
  return __libc_realloc(p, n);
}
void* memalign(size_t alignment, size_t n) {
  Count(n);
  return __libc_memalign(alignment, n);
}
void* aligned_alloc(size_t alignment, size_t n) {
  Count(n);
  return __libc_memalign(alignment, n);
}
int posix_memalign(void** out, size_t alignment, size_t n) {
  Count(n);
  void* p = __libc_memalign(alignment, n);
  if (p == nullptr) return ENOMEM;
  *out = p;
  return 0;
}
}
#endif

namespace sm4depth::server {
namespace {

struct Camera {
  const char* name;
  int width, height;
  double f;
};
// aloe at fx = 3740 pads far past the image; 1920 x 1080 crops inside it; vtest's size.
constexpr Camera kCameras[] = {
    {"aloe_fx3740", 1282, 1110, 3740}, {"fhd_fx1000", 1920, 1080, 1000}, {"vtest_fx700", 768, 576, 700}};

cv::Mat Picture(const Camera& c, uint64_t seed) {
  cv::Mat m(c.height, c.width, CV_8UC3);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0, 256);
  cv::GaussianBlur(m, m, cv::Size(9, 9), 3);  // something a JPEG encoder can compress
  return m;
}

v1::DepthRequest RawRequest(const cv::Mat& img, double f) {
  v1::DepthRequest r;
  v1::RawImage* raw = r.mutable_raw();
  raw->set_width(img.cols);
  raw->set_height(img.rows);
  raw->set_format(v1::BGR8);
  raw->set_data(std::string(reinterpret_cast<const char*>(img.data), img.total() * 3));
  r.mutable_intrinsics()->set_fx(f);
  r.mutable_intrinsics()->set_fy(f);
  r.set_depth_encoding(v1::FLOAT16);
  r.set_output_frame(v1::ORIGINAL);
  return r;
}

v1::DepthRequest JpegRequest(const cv::Mat& img, double f) {
  v1::DepthRequest r = RawRequest(img, f);
  std::vector<uchar> jpeg;
  EXPECT_TRUE(cv::imencode(".jpg", img, jpeg));
  r.set_encoded(std::string(jpeg.begin(), jpeg.end()));  // replaces raw (one of)
  return r;
}

TEST(InputPool, ReusesWhatIsGivenBackAndHoldsAtMostKeep) {
  InputPool pool(64, 32, nullptr, /*keep=*/2);
  const float* first = nullptr;
  for (int i = 0; i < 10; ++i) {
    InputBuffer b = pool.Acquire();
    ASSERT_FALSE(b.empty());
    EXPECT_EQ(b.width(), 64);
    EXPECT_EQ(b.height(), 32);
    EXPECT_EQ(b.size(), size_t{3} * 64 * 32);
    EXPECT_EQ(reinterpret_cast<uintptr_t>(b.data()) % 64, 0u);
    if (i == 0) first = b.data();
    EXPECT_EQ(b.data(), first) << "frame " << i << " got fresh memory";
  }
  EXPECT_EQ(pool.allocations(), 1);
  {
    std::vector<InputBuffer> held;
    for (int i = 0; i < 4; ++i) held.push_back(pool.Acquire());
    EXPECT_EQ(pool.allocations(), 4);  // 1 reused, 3 new
    InputBuffer copy = held[0];        // copies share the buffer
    EXPECT_EQ(copy.data(), held[0].data());
  }
  // Four given back, two kept (and counted as held for reuse): two acquires reuse, the third
  // allocates.
  EXPECT_EQ(pool.cached_bytes(), 2 * sizeof(float) * 3 * 64 * 32);
  std::vector<InputBuffer> again;
  for (int i = 0; i < 3; ++i) again.push_back(pool.Acquire());
  EXPECT_EQ(pool.allocations(), 5);
  EXPECT_EQ(pool.cached_bytes(), 0u) << "every buffer is out";
}

TEST(InputPool, RingGivesNeighboursInSequenceAndAnotherBufferWhileASlotIsOut) {
  InputPool pool(64, 32, nullptr, /*keep=*/2);
  // Without a ring: a pooled buffer, as Acquire.
  EXPECT_EQ(pool.ring_slots(), 0);
  EXPECT_FALSE(pool.AcquireInSequence(0).empty());
  pool.UseRing(4);
  const size_t floats = size_t{3} * 64 * 32;
  const int64_t allocations = pool.allocations();
  const float* base = nullptr;
  for (int round = 0; round < 3; ++round) {
    std::vector<InputBuffer> batch;
    for (uint64_t s = 4u * round; s < 4u * round + 4; ++s) batch.push_back(pool.AcquireInSequence(s));
    if (round == 0) base = batch[0].data();
    EXPECT_EQ(batch[0].data(), base) << "round " << round << ": sequence 4k is slot 0";
    EXPECT_TRUE(InputPool::Adjacent(batch)) << "round " << round;
    EXPECT_EQ(batch[3].data(), base + 3 * floats);
    EXPECT_EQ(batch[2].size(), floats);
    // A batch in another order, or with a gap, does not lie as one block.
    EXPECT_FALSE(InputPool::Adjacent({batch[1], batch[0]}));
    EXPECT_FALSE(InputPool::Adjacent({batch[0], batch[2]}));
    EXPECT_TRUE(InputPool::Adjacent({batch[1], batch[2]}));
  }
  EXPECT_EQ(pool.allocations(), allocations + 1) << "the ring is one allocation, reused";
  EXPECT_EQ(pool.ring_misses(), 0);
  {
    // Across the ring's end: slots 3, 0, 1. Each is a ring buffer; together they are no block.
    std::vector<InputBuffer> wrapped = {pool.AcquireInSequence(7), pool.AcquireInSequence(8),
                                        pool.AcquireInSequence(9)};
    EXPECT_EQ(wrapped[1].data(), base);
    EXPECT_FALSE(InputPool::Adjacent(wrapped));
    // Slot 0 is still out: sequence 12 takes another buffer (never the one in use) and says so.
    InputBuffer other = pool.AcquireInSequence(12);
    EXPECT_NE(other.data(), base);
    EXPECT_EQ(other.size(), floats);
    EXPECT_EQ(pool.ring_misses(), 1);
    InputBuffer copy = wrapped[1];
    wrapped.clear();
    EXPECT_NE(pool.AcquireInSequence(16).data(), base) << "a copy still holds slot 0";
    EXPECT_EQ(pool.ring_misses(), 2);
  }
  // Given back when the last copy went: slot 0 is free again.
  EXPECT_EQ(pool.AcquireInSequence(20).data(), base);
  // A ring of another size replaces it (a new allocation); buffers of the old one stay valid.
  InputBuffer old = pool.AcquireInSequence(1);
  old.data()[0] = 2.5f;
  pool.UseRing(2);
  InputBuffer fresh = pool.AcquireInSequence(1);
  EXPECT_NE(fresh.data(), old.data());
  EXPECT_EQ(old.data()[0], 2.5f);
  pool.UseRing(0);
  EXPECT_FALSE(pool.AcquireInSequence(5).empty());
}

TEST(InputPool, BuffersMayOutliveThePool) {
  InputBuffer kept;
  {
    InputPool pool(8, 8);
    kept = pool.Acquire();
    kept.data()[0] = 1.5f;
  }
  EXPECT_EQ(kept.data()[0], 1.5f);
  kept = InputBuffer();  // given back to a pool that is gone: freed, no crash
  EXPECT_TRUE(kept.empty());
}

TEST(InputPath, PreparedInputIsAlignThenNormaliseBitForBit) {
  InputPool pool(kAlignedWidth, kAlignedHeight);
  for (const Camera& c : kCameras) {
    const cv::Mat img = Picture(c, 1);
    auto prepared = PrepareFrame(RawRequest(img, c.f), kDefaultMaxFramePixels, pool);
    ASSERT_TRUE(prepared.ok()) << prepared.status();
    auto aligned = AlignImage(img, PixelOrder::kBgr, prepared->alignment);
    ASSERT_TRUE(aligned.ok());
    std::vector<float> expected(prepared->input.size());
    NormalizeToChw(*aligned, expected.data());
    EXPECT_EQ(std::memcmp(expected.data(), prepared->input.data(), expected.size() * 4), 0)
        << c.name;
    // What a stabiliser looks at, the grey of the input, is the aligned image's (RGB2GRAY).
    cv::Mat grey, want;
    GreyFromInput(prepared->input.data(), kAlignedHeight, kAlignedWidth, &grey);
    cv::cvtColor(*aligned, want, cv::COLOR_RGB2GRAY);
    want *= 255.0;
    EXPECT_LT(cv::norm(grey, want, cv::NORM_INF), 1e-3) << c.name;
  }
}

TEST(InputPath, SteadyStateAllocatesNoFrameSizedBufferBesideTheAnswer) {
#ifndef SM4DEPTH_COUNTING_MALLOC
  GTEST_SKIP() << "sanitizer build: its allocator cannot be counted here";
#else
  // The counter sees what it is there to see: an image-sized buffer, and an aligned image
  // (the path every frame took before the one-pass alignment).
  {
    const int64_t before = large_allocations;
    cv::Mat frame(1080, 1920, CV_8UC3);
    ASSERT_EQ(large_allocations - before, 1);
    InputPool warm(kAlignedWidth, kAlignedHeight);
    const cv::Mat img = Picture(kCameras[2], 1);
    auto p = PrepareFrame(RawRequest(img, kCameras[2].f), kDefaultMaxFramePixels, warm);
    ASSERT_TRUE(p.ok());
    const int64_t kept = large_allocations;
    ASSERT_TRUE(AlignImage(img, PixelOrder::kBgr, p->alignment).ok());
    ASSERT_EQ(large_allocations - kept, 1);
  }
  InputPool pool(kAlignedWidth, kAlignedHeight);
  DepthPrediction prediction;
  prediction.depth = cv::Mat(kAlignedHeight, kAlignedWidth, CV_32F, cv::Scalar(2.5f));
  prediction.range_domain_probabilities = {0.25f, 0.25f, 0.25f, 0.25f};
  const std::vector<double> bounds = {8, 24, 48, 80};
  for (const Camera& c : kCameras) {
    for (bool jpeg : {false, true}) {
      std::vector<v1::DepthRequest> requests;
      for (int i = 0; i < 6; ++i) {
        const cv::Mat img = Picture(c, 10 + i);
        requests.push_back(jpeg ? JpegRequest(img, c.f) : RawRequest(img, c.f));
      }
      const std::string what = std::string(c.name) + (jpeg ? " JPEG" : " raw");
      for (size_t i = 0; i < requests.size(); ++i) {
        // Two frames in flight, as a stream with a window of 2 has them.
        std::vector<PreparedFrame> in_flight;
        const int64_t before = large_allocations;
        for (size_t j = i; j < i + 2 && j < requests.size(); ++j) {
          auto p = PrepareFrame(requests[j], kDefaultMaxFramePixels, pool);
          ASSERT_TRUE(p.ok()) << p.status();
          in_flight.push_back(std::move(*p));
        }
        const int64_t preparing = large_allocations - before;
        v1::DepthResponse response;
        const int64_t before_answer = large_allocations;
        FillDepthResponse(prediction, in_flight[0], requests[i], bounds, &response);
        const int64_t answering = large_allocations - before_answer;
        ASSERT_EQ(response.depth().data().size(), size_t{2} * c.width * c.height) << what;
        if (i < 2) continue;  // the first frames fill the pool and the decoder's buffer
        EXPECT_EQ(preparing, 0) << what << ", frame " << i
                                << ": frame-sized allocations while preparing";
        EXPECT_EQ(answering, 1) << what << ", frame " << i
                                << ": the answer's bytes and nothing else frame-sized";
      }
      EXPECT_LE(pool.allocations(), 3) << what;
    }
  }
#endif
}

// A stabilised stream (issue 16) on top of the plain one: frames are prepared as any other,
// and the stabiliser's part of the network's pass (DepthModel::PredictInputs: the input's
// grey, the centres, the depth filtered in place and kept for the next frame) allocates no
// frame-sized buffer once its few grey buffers and its depth copy exist. Frames of the stream
// come alone and two to a batch (both step 1s, then both step 2s). The depth maps stand in
// for the network's output, made before counting.
TEST(InputPath, StabilisedStreamAllocatesNoFrameSizedBufferPerFrame) {
#ifndef SM4DEPTH_COUNTING_MALLOC
  GTEST_SKIP() << "sanitizer build: its allocator cannot be counted here";
#else
  InputPool pool(kAlignedWidth, kAlignedHeight);
  const Camera c = kCameras[2];
  std::vector<v1::DepthRequest> requests;
  // A static scene with sensor noise: the depth filter runs on most pixels every frame.
  const cv::Mat scene = Picture(c, 50);
  for (int i = 0; i < 12; ++i) {
    cv::Mat noisy;
    cv::RNG rng(60 + i);
    cv::Mat noise(scene.size(), CV_8SC3);
    rng.fill(noise, cv::RNG::UNIFORM, -1, 2);
    cv::add(scene, noise, noisy, cv::noArray(), CV_8UC3);
    requests.push_back(RawRequest(noisy, c.f));
  }
  std::vector<float> centers(64);
  for (size_t i = 0; i < centers.size(); ++i) centers[i] = 0.5f + 0.3f * static_cast<float>(i);
  const std::vector<float> domains = {0.7f, 0.2f, 0.07f, 0.03f};
  VideoStabilizer stabilizer{StabilizerOptions{}};
  int filtered = 0;
  size_t next = 0;
  for (int round = 0; next < requests.size(); ++round) {
    const size_t batch = round % 2 == 0 ? 1 : 2;
    std::vector<PreparedFrame> frames;
    std::vector<cv::Mat> depths;
    for (size_t j = 0; j < batch && next < requests.size(); ++j, ++next) {
      auto p = PrepareFrame(requests[next], kDefaultMaxFramePixels, pool);
      ASSERT_TRUE(p.ok()) << p.status();
      frames.push_back(std::move(*p));
      depths.emplace_back(kAlignedHeight, kAlignedWidth, CV_32F, cv::Scalar(3.0f + 0.01f * next));
    }
    std::vector<StabilizerReport> reports(frames.size());
    const int64_t before = large_allocations;
    for (size_t j = 0; j < frames.size(); ++j) {
      cv::Mat grey = stabilizer.GreyBuffer(kAlignedHeight, kAlignedWidth);
      GreyFromInput(frames[j].input.data(), kAlignedHeight, kAlignedWidth, &grey);
      stabilizer.StabilizeCentersOnGrey(centers, domains, grey, 0, &reports[j]);
    }
    for (size_t j = 0; j < frames.size(); ++j) stabilizer.FilterDepth(depths[j], &reports[j]);
    const int64_t stabilising = large_allocations - before;
    for (const StabilizerReport& r : reports) filtered += r.pixels_applied ? 1 : 0;
    if (round < 2) continue;  // the first frames make the grey buffers and the depth copy
    EXPECT_EQ(stabilising, 0) << "round " << round << " (" << frames.size()
                              << " frames): frame-sized allocations while stabilising";
  }
  EXPECT_EQ(filtered, static_cast<int>(requests.size()) - 1)
      << "the filter ran on every frame but the first";
  EXPECT_LE(pool.allocations(), 3);
#endif
}

TEST(InputPath, EachDecodingThreadHoldsOneBufferUntilItEnds) {
  InputPool pool(kAlignedWidth, kAlignedHeight);
  const v1::DepthRequest jpeg = JpegRequest(Picture(kCameras[2], 40), kCameras[2].f);
  const v1::DepthRequest raw = RawRequest(Picture(kCameras[2], 41), kCameras[2].f);
  const int64_t before = HeldDecodeBuffers();
  int64_t during = -1, after_raw = -1;
  std::thread t([&] {
    ASSERT_TRUE(PrepareFrame(raw, kDefaultMaxFramePixels, pool).ok());
    after_raw = HeldDecodeBuffers();  // raw frames are read in place: nothing held
    for (int i = 0; i < 3; ++i) ASSERT_TRUE(PrepareFrame(jpeg, kDefaultMaxFramePixels, pool).ok());
    during = HeldDecodeBuffers();
  });
  t.join();
  EXPECT_EQ(after_raw, before);
  EXPECT_EQ(during, before + 1);
  EXPECT_EQ(HeldDecodeBuffers(), before) << "the thread's buffer goes with it";
}

TEST(InputPath, ReusedDecodeBufferGivesTheSamePixels) {
  const Camera c = kCameras[2];
  cv::Mat reuse;
  const void* memory = nullptr;
  for (int i = 0; i < 3; ++i) {
    std::vector<uchar> jpeg;
    ASSERT_TRUE(cv::imencode(".jpg", Picture(c, 20 + i), jpeg));
    const std::string bytes(jpeg.begin(), jpeg.end());
    auto fresh = DecodeImage(bytes, kDefaultMaxFramePixels);
    auto reused = DecodeImage(bytes, kDefaultMaxFramePixels, &reuse);
    ASSERT_TRUE(fresh.ok() && reused.ok());
    EXPECT_EQ(cv::norm(*fresh, *reused, cv::NORM_INF), 0);
    EXPECT_EQ(reused->data, reuse.data);
    if (i == 0) memory = reuse.data;
    EXPECT_EQ(reuse.data, memory) << "decode " << i << " allocated afresh";
  }
  // A frame whose header the decoder cannot read, after a good one of its size (and after one
  // of another size): refused, never answered with the previous frame's pixels.
  for (const Camera& before : {kCameras[2], kCameras[0]}) {
    std::vector<uchar> good, png;
    ASSERT_TRUE(cv::imencode(".png", Picture(before, 30), good));
    ASSERT_TRUE(cv::imencode(".png", Picture(c, 31), png));
    std::string corrupt(png.begin(), png.end());
    for (size_t i = 40; i + 20 < corrupt.size(); ++i) corrupt[i] ^= 0x5a;
    ASSERT_FALSE(DecodeImage(corrupt, kDefaultMaxFramePixels).ok());
    ASSERT_TRUE(DecodeImage(std::string(good.begin(), good.end()), kDefaultMaxFramePixels, &reuse).ok());
    auto r = DecodeImage(corrupt, kDefaultMaxFramePixels, &reuse);
    EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << before.name;
    EXPECT_NE(r.status().message().find("PNG"), std::string::npos) << r.status();
  }
}

}  // namespace
}  // namespace sm4depth::server
