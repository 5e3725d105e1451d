// Per-stream stabilisation of video depth. DepthModel::Predict runs it inside the network's
// pass (PredictOptions::stabilizer); the service keeps one per stream (a stream's options come
// with its requests: StabilizationOptions in the proto, FrameRequestOptions::stabilize in the
// client library); docs/API.md, "Stable video depth".
//
// Two parts, each optional:
//  - scale: SM4Depth's depth is per-pixel bin probabilities times one set of N bin centres per
//    image, so the scene's scale lives in the centres. StabilizeCenters keeps an exponential
//    average of log(centre) per bin with a half-life in frames; the decoder runs with the
//    averaged centres (every stage's PredictHead, whose depth also feeds the next stage).
//  - pixels: FilterDepth blends the previous stabilised depth into the new one only where the
//    image did not change (|grey_t - grey_{t-1}| under the motion threshold), so moving objects
//    and a moving camera pass through unfiltered.
// A scene cut or gap resets both (the frame is then passed through as it came): a jump of the
// range-domain distribution (Jensen-Shannon divergence), of the raw centres' median (|log
// ratio|), of the image's grey histogram (Hellinger distance), or of the timestamp (a step far
// longer than the stream's usual one).
// Frames must be given in stream order; one object per stream; not thread-safe. Every
// StabilizeCenters (or StabilizeCentersOnGrey) is followed by one FilterDepth (or
// AbandonPending), and several frames may be in between the two steps (a batch holding more
// than one frame of the stream: all their StabilizeCenters, then all their FilterDepth, both in
// stream order).
#ifndef SM4DEPTH_VIDEO_STABILIZER_H_
#define SM4DEPTH_VIDEO_STABILIZER_H_

#include <array>
#include <cstdint>
#include <deque>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core/mat.hpp>

namespace sm4depth {

struct StabilizerOptions {
  bool scale = true;
  bool pixels = true;
  double half_life_frames = 8;     // of the centres' average (> 0)
  double blend = 0.7;              // weight of the previous stabilised depth on static pixels
  double motion_threshold = 2.0;   // grey levels (of 255) under which a pixel counts as static
  // Resets (a value <= 0 turns that test off).
  double max_domain_divergence = 0.15;  // Jensen-Shannon divergence, nats (at most ln 2)
  double max_median_jump = 0.5;         // |ln(median_t / median_{t-1})| of the raw centres
  double max_histogram_distance = 0.3;  // Hellinger distance of 32-bin grey histograms
  // A timestamp step over this and over 4x the stream's usual step (the median of its last 8;
  // the first step is never a gap), so that frames meant to be far apart (a stride, the
  // newest frame of a live camera, a time-lapse) are not. Timestamps <= 0: not checked.
  int64_t max_gap_us = 1'000'000;
};

struct StabilizerReport {
  bool scale_applied = false;
  bool pixels_applied = false;
  double raw_median_m = 0;   // median of the raw centres
  double used_median_m = 0;  // median of the centres returned
  bool reset = false;        // the state was reset at this frame (or this is the first frame)
  std::string reset_reason;  // "first frame", "range domains", "scale", "image", "gap"
};

class VideoStabilizer {
 public:
  static constexpr int kHistogramBins = 32;  // of the grey histograms the cut test compares
  explicit VideoStabilizer(const StabilizerOptions& options);

  // Step 1 of a frame: cut detection and the centres to decode with. `image` is the frame the
  // network saw, RGB (any size; 8-bit or float in [0, 1], 1, 3 or 4 channels), converted into
  // a grey buffer of the stabiliser's (GreyBuffer); `timestamp_us` <= 0 when unknown. With
  // scale off, returns raw_centers unchanged.
  std::vector<float> StabilizeCenters(const std::vector<float>& raw_centers,
                                      const std::vector<float>& range_domain_probabilities,
                                      const cv::Mat& image, int64_t timestamp_us,
                                      StabilizerReport* report);
  // The same over the frame's grey image (CV_32F, 0..255, or empty: no image tests), which
  // the stabiliser keeps, without a copy, while later steps look at it: write it into a
  // GreyBuffer and leave it alone afterwards.
  std::vector<float> StabilizeCentersOnGrey(const std::vector<float>& raw_centers,
                                            const std::vector<float>& range_domain_probabilities,
                                            const cv::Mat& grey, int64_t timestamp_us,
                                            StabilizerReport* report);
  // A rows x cols CV_32F buffer for the next frame's grey: one the stabiliser no longer looks
  // at when it has one (a steady stream cycles through a few and allocates none), else new.
  cv::Mat GreyBuffer(int rows, int cols);

  // Step 2 of the oldest frame that has had step 1 only: filters the depth map (CV_32F,
  // metres; 0 = invalid) after the decoder in place, and keeps a copy of the result for the
  // next frame (in one buffer, reused). With pixels off, or at a reset, `depth` is left as it
  // is.
  void FilterDepth(cv::Mat& depth, StabilizerReport* report);
  // The frames between the two steps will not get step 2 (their network pass failed).
  void AbandonPending() { pending_.clear(); }

 private:
  StabilizerOptions options_;
  double alpha_;  // per-frame weight of the new log-centres
  // What step 2 needs of a frame: its grey image, the previous frame's, and whether it reset.
  struct Pending {
    cv::Mat grey, previous_grey;
    bool reset = false;
  };
  bool have_state_ = false;
  std::deque<Pending> pending_;
  std::vector<double> log_centers_;
  std::vector<float> last_domains_;
  double last_raw_median_ = 0;
  std::optional<std::array<double, kHistogramBins>> last_histogram_;  // sums to 1
  int64_t last_timestamp_us_ = 0;
  static constexpr size_t kRecentSteps = 8;
  static constexpr double kGapStepFactor = 4;
  std::deque<int64_t> recent_steps_us_;  // the last steps between timestamps (both > 0)
  bool IsGap(int64_t timestamp_us) const;
  cv::Mat last_grey_;   // CV_32F, 0..255, at the image's own size
  cv::Mat last_depth_;  // the previous stabilised depth (when have_last_depth_)
  bool have_last_depth_ = false;
  // Buffers of GreyBuffer: each is free again when this list holds its only reference. At
  // most kMaxGreyBuffers (a stream's frames in flight at once are a few batches' worth).
  static constexpr size_t kMaxGreyBuffers = 16;
  std::vector<cv::Mat> grey_buffers_;
  // Scratch reused by StabilizeCenters's conversion and by FilterDepth where the grey and
  // the depth differ in size.
  cv::Mat convert_scratch_, resized_now_, resized_before_;
};

// Flicker of a depth sequence on a static camera: over consecutive frames, the median over
// static pixels (image change under `static_grey` grey levels, both depths valid) of
// |D_t - D_{t-1}| / D_{t-1}, averaged over frames. Images and depths must have one size.
double Flicker(const std::vector<cv::Mat>& images, const std::vector<cv::Mat>& depths,
               double static_grey = 2.0);

// Smear of stabilised depth on moving pixels: over the pixels whose image changed by more than
// `moving_grey` grey levels since the previous frame (both depths valid), pooled over all
// frames, the median of |stabilised - raw| / raw. 0 when no pixel moved.
double MovingPixelChange(const std::vector<cv::Mat>& images, const std::vector<cv::Mat>& raw,
                         const std::vector<cv::Mat>& stabilised, double moving_grey = 10.0);

}  // namespace sm4depth

#endif  // SM4DEPTH_VIDEO_STABILIZER_H_
