#include "sm4depth/video_stabilizer.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <optional>

#include <opencv2/imgproc.hpp>

namespace sm4depth {
namespace {

// Centres below 1 mm (possible only with untrained weights: bin widths may be negative) are
// averaged as 1 mm: the average is in log-depth.
constexpr double kMinCenterM = 1e-3;

// Flicker's and MovingPixelChange's grey: of OpenCV's BGR frames, in a new Mat.
cv::Mat ToGrey(const cv::Mat& image) {
  cv::Mat grey;
  if (image.channels() == 3) {
    cv::cvtColor(image, grey, cv::COLOR_BGR2GRAY);
  } else if (image.channels() == 4) {
    cv::cvtColor(image, grey, cv::COLOR_BGRA2GRAY);
  } else {
    grey = image;
  }
  cv::Mat out;
  const bool unit = grey.depth() == CV_32F || grey.depth() == CV_64F;
  grey.convertTo(out, CV_32F, unit ? 255.0 : 1.0);
  return out;
}

// The stabiliser's grey (CV_32F, 0..255) of an RGB(A) or grey image, 8-bit or float in [0, 1],
// written into *grey's memory (a GreyBuffer of the image's size); scratch holds an 8-bit
// image's luma in between. The luma is OpenCV's RGB2GRAY, as GreyFromInput's.
void RgbToGrey(const cv::Mat& image, cv::Mat& scratch, cv::Mat* grey) {
  CV_Assert(image.depth() == CV_8U || image.depth() == CV_32F);
  const double scale = image.depth() == CV_32F ? 255.0 : 1.0;
  const int channels = image.channels();
  CV_Assert(channels == 1 || channels == 3 || channels == 4);
  if (channels == 1) {
    image.convertTo(*grey, CV_32F, scale);
    return;
  }
  const int code = channels == 3 ? cv::COLOR_RGB2GRAY : cv::COLOR_RGBA2GRAY;
  if (image.depth() == CV_32F) {
    cv::cvtColor(image, *grey, code);
    grey->convertTo(*grey, CV_32F, scale);  // in place: element by element
  } else {
    cv::cvtColor(image, scratch, code);
    scratch.convertTo(*grey, CV_32F);
  }
}

using GreyHistogram = std::array<double, VideoStabilizer::kHistogramBins>;

GreyHistogram Histogram(const cv::Mat& grey) {
  constexpr int bins = VideoStabilizer::kHistogramBins;
  GreyHistogram h{};
  for (int y = 0; y < grey.rows; ++y) {
    const float* row = grey.ptr<float>(y);
    for (int x = 0; x < grey.cols; ++x) {
      h[std::clamp(static_cast<int>(row[x] * bins / 256.0f), 0, bins - 1)] += 1;
    }
  }
  const double total = std::max(1.0, static_cast<double>(grey.total()));
  for (double& b : h) b /= total;
  return h;
}

double Hellinger(const GreyHistogram& p, const GreyHistogram& q) {
  double bc = 0;
  for (size_t i = 0; i < p.size(); ++i) bc += std::sqrt(p[i] * q[i]);
  return std::sqrt(std::max(0.0, 1.0 - bc));
}

double JensenShannon(const std::vector<float>& p, const std::vector<float>& q) {
  double js = 0;
  for (size_t i = 0; i < p.size(); ++i) {
    const double m = 0.5 * (p[i] + q[i]);
    if (p[i] > 0) js += 0.5 * p[i] * std::log(p[i] / m);
    if (q[i] > 0) js += 0.5 * q[i] * std::log(q[i] / m);
  }
  return js;
}

double Median(std::vector<float> v) {
  if (v.empty()) return 0;
  const size_t mid = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(mid), v.end());
  return v[mid];
}

}  // namespace

VideoStabilizer::VideoStabilizer(const StabilizerOptions& options)
    : options_(options),
      alpha_(1.0 - std::pow(0.5, 1.0 / std::max(1e-3, options.half_life_frames))) {}

cv::Mat VideoStabilizer::GreyBuffer(int rows, int cols) {
  cv::Mat* spare = nullptr;
  for (cv::Mat& m : grey_buffers_) {
    // One reference, the list's own: no pending frame, last_grey_ or caller holds it.
    if (m.u->refcount != 1) continue;
    if (m.rows == rows && m.cols == cols) return m;
    spare = &m;
  }
  if (spare != nullptr) {
    spare->create(rows, cols, CV_32F);  // the frames changed size: the old memory goes
    return *spare;
  }
  cv::Mat fresh(rows, cols, CV_32F);
  if (grey_buffers_.size() < kMaxGreyBuffers) grey_buffers_.push_back(fresh);
  return fresh;
}

std::vector<float> VideoStabilizer::StabilizeCenters(
    const std::vector<float>& raw, const std::vector<float>& domains, const cv::Mat& image,
    int64_t timestamp_us, StabilizerReport* report) {
  cv::Mat grey;
  if (!image.empty()) {
    grey = GreyBuffer(image.rows, image.cols);
    RgbToGrey(image, convert_scratch_, &grey);
  }
  return StabilizeCentersOnGrey(raw, domains, grey, timestamp_us, report);
}

// TRAP: a gap was any step over max_gap_us, and a stream whose frames are meant to be far apart
// (every 15th frame of a 10 fps video: --stride; the newest of a live camera each time a slow
// network is ready: --skip-to-latest; a time-lapse) reset at every frame, so that
// stabilisation did nothing at all. A gap is a step that is also far longer than the stream's
// usual one (the median of its recent steps); the first step sets the usual one.
bool VideoStabilizer::IsGap(int64_t timestamp_us) const {
  if (options_.max_gap_us <= 0 || timestamp_us <= 0 || last_timestamp_us_ <= 0) return false;
  if (recent_steps_us_.empty()) return false;
  const int64_t step = std::llabs(timestamp_us - last_timestamp_us_);
  std::vector<int64_t> steps(recent_steps_us_.begin(), recent_steps_us_.end());
  std::nth_element(steps.begin(), steps.begin() + steps.size() / 2, steps.end());
  const double usual = static_cast<double>(steps[steps.size() / 2]);
  return step > options_.max_gap_us && step > kGapStepFactor * usual;
}

std::vector<float> VideoStabilizer::StabilizeCentersOnGrey(
    const std::vector<float>& raw, const std::vector<float>& domains, const cv::Mat& grey,
    int64_t timestamp_us, StabilizerReport* report) {
  CV_Assert(grey.empty() || grey.type() == CV_32F);
  StabilizerReport r;
  r.raw_median_m = Median(raw);
  Pending frame;
  frame.grey = grey;
  frame.previous_grey = last_grey_;
  last_grey_ = frame.grey;
  std::optional<GreyHistogram> histogram;
  if (!frame.grey.empty()) histogram = Histogram(frame.grey);

  const char* reason = nullptr;
  const auto& o = options_;
  if (!have_state_ || log_centers_.size() != raw.size()) {
    reason = "first frame";
  } else if (IsGap(timestamp_us)) {
    reason = "gap";
  } else if (o.max_domain_divergence > 0 && domains.size() == last_domains_.size() &&
             JensenShannon(domains, last_domains_) > o.max_domain_divergence) {
    reason = "range domains";
  } else if (o.max_median_jump > 0 && r.raw_median_m > 0 && last_raw_median_ > 0 &&
             std::abs(std::log(r.raw_median_m / last_raw_median_)) > o.max_median_jump) {
    reason = "scale";
  } else if (o.max_histogram_distance > 0 && histogram && last_histogram_ &&
             Hellinger(*histogram, *last_histogram_) > o.max_histogram_distance) {
    reason = "image";
  }
  frame.reset = reason != nullptr;
  if (frame.reset) {
    r.reset = true;
    r.reset_reason = reason;
    log_centers_.assign(raw.size(), 0);
    for (size_t i = 0; i < raw.size(); ++i) {
      log_centers_[i] = std::log(std::max<double>(raw[i], kMinCenterM));
    }
  } else {
    for (size_t i = 0; i < raw.size(); ++i) {
      log_centers_[i] += alpha_ * (std::log(std::max<double>(raw[i], kMinCenterM)) - log_centers_[i]);
    }
  }
  have_state_ = true;
  last_domains_ = domains;
  last_raw_median_ = r.raw_median_m;
  last_histogram_ = histogram;
  if (timestamp_us > 0 && last_timestamp_us_ > 0) {
    recent_steps_us_.push_back(std::llabs(timestamp_us - last_timestamp_us_));
    if (recent_steps_us_.size() > kRecentSteps) recent_steps_us_.pop_front();
  }
  last_timestamp_us_ = timestamp_us;

  pending_.push_back(std::move(frame));
  std::vector<float> used = raw;
  if (o.scale && !r.reset) {
    for (size_t i = 0; i < raw.size(); ++i) used[i] = static_cast<float>(std::exp(log_centers_[i]));
    r.scale_applied = true;
  }
  r.used_median_m = Median(used);
  if (report != nullptr) *report = r;
  return used;
}

void VideoStabilizer::FilterDepth(cv::Mat& depth, StabilizerReport* report) {
  CV_Assert(depth.type() == CV_32F);
  CV_Assert(!pending_.empty());  // FilterDepth without StabilizeCenters: a caller's bug
  Pending frame = std::move(pending_.front());
  pending_.pop_front();
  if (frame.reset) have_last_depth_ = false;
  if (!options_.pixels) return;
  if (frame.reset || !have_last_depth_ || last_depth_.size() != depth.size() ||
      frame.grey.empty() || frame.previous_grey.empty() ||
      frame.grey.size() != frame.previous_grey.size()) {
    depth.copyTo(last_depth_);  // into its own memory, reused from frame to frame
    have_last_depth_ = true;
    return;
  }
  const cv::Mat* now = &frame.grey;
  const cv::Mat* before = &frame.previous_grey;
  if (now->size() != depth.size()) {
    cv::resize(frame.grey, resized_now_, depth.size(), 0, 0, cv::INTER_AREA);
    cv::resize(frame.previous_grey, resized_before_, depth.size(), 0, 0, cv::INTER_AREA);
    now = &resized_now_;
    before = &resized_before_;
  }
  const float blend = static_cast<float>(options_.blend);
  const float threshold = static_cast<float>(options_.motion_threshold);
  for (int y = 0; y < depth.rows; ++y) {
    const float* g = now->ptr<float>(y);
    const float* g0 = before->ptr<float>(y);
    const float* prev = last_depth_.ptr<float>(y);
    float* d = depth.ptr<float>(y);
    for (int x = 0; x < depth.cols; ++x) {
      // Moving pixels (and invalid ones) pass through exactly as the network gave them.
      if (std::abs(g[x] - g0[x]) < threshold && d[x] > 0 && prev[x] > 0) {
        d[x] = blend * prev[x] + (1 - blend) * d[x];
      }
    }
  }
  depth.copyTo(last_depth_);  // the caller owns `depth` and may write into it
  if (report != nullptr) report->pixels_applied = true;
}

double Flicker(const std::vector<cv::Mat>& images, const std::vector<cv::Mat>& depths,
               double static_grey) {
  double sum = 0;
  int frames = 0;
  cv::Mat previous_grey;
  for (size_t t = 0; t < images.size() && t < depths.size(); ++t) {
    cv::Mat grey = ToGrey(images[t]);
    if (t > 0) {
      std::vector<float> rel;
      for (int y = 0; y < grey.rows; ++y) {
        const float* g = grey.ptr<float>(y);
        const float* g0 = previous_grey.ptr<float>(y);
        const float* d = depths[t].ptr<float>(y);
        const float* d0 = depths[t - 1].ptr<float>(y);
        for (int x = 0; x < grey.cols; ++x) {
          if (std::abs(g[x] - g0[x]) < static_grey && d[x] > 0 && d0[x] > 0) {
            rel.push_back(std::abs(d[x] - d0[x]) / d0[x]);
          }
        }
      }
      if (!rel.empty()) {
        sum += Median(std::move(rel));
        ++frames;
      }
    }
    previous_grey = grey;
  }
  return frames > 0 ? sum / frames : 0;
}

double MovingPixelChange(const std::vector<cv::Mat>& images, const std::vector<cv::Mat>& raw,
                         const std::vector<cv::Mat>& stabilised, double moving_grey) {
  std::vector<float> rel;
  cv::Mat previous_grey;
  const size_t n = std::min({images.size(), raw.size(), stabilised.size()});
  for (size_t t = 0; t < n; ++t) {
    cv::Mat grey = ToGrey(images[t]);
    if (t > 0) {
      for (int y = 0; y < grey.rows; ++y) {
        const float* g = grey.ptr<float>(y);
        const float* g0 = previous_grey.ptr<float>(y);
        const float* r = raw[t].ptr<float>(y);
        const float* s = stabilised[t].ptr<float>(y);
        for (int x = 0; x < grey.cols; ++x) {
          if (std::abs(g[x] - g0[x]) > moving_grey && r[x] > 0 && s[x] > 0) {
            rel.push_back(std::abs(s[x] - r[x]) / r[x]);
          }
        }
      }
    }
    previous_grey = grey;
  }
  return rel.empty() ? 0.0 : Median(std::move(rel));
}

}  // namespace sm4depth
