#include "wire_conversion.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "sm4depth/image_decode.h"

namespace sm4depth {

absl::StatusOr<FrameTransport> ParseFrameTransport(const std::string& name) {
  if (name == "raw") return FrameTransport::kRaw;
  if (name == "png") return FrameTransport::kPng;
  if (name == "jpeg" || name == "jpg") return FrameTransport::kJpeg;
  return absl::InvalidArgumentError(
      absl::StrCat("frame transport must be raw, png or jpeg, got '", name, "'"));
}

bool IsWouldBlock(const absl::Status& status) {
  return absl::IsResourceExhausted(status) && absl::StrContains(status.message(), "would block");
}

double DepthResult::MedianDepth() const { return SummarizeDepth(depth).median_m; }

namespace client_internal {
namespace {

v1::DepthEncoding ToWire(DepthEncoding e) {
  switch (e) {
    case DepthEncoding::kFloat16: return v1::FLOAT16;
    case DepthEncoding::kUint16Mm: return v1::UINT16_MM;
    case DepthEncoding::kFloat32: break;
  }
  return v1::FLOAT32;
}

DepthEncoding FromWire(v1::DepthEncoding e) {
  switch (e) {
    case v1::FLOAT16: return DepthEncoding::kFloat16;
    case v1::UINT16_MM: return DepthEncoding::kUint16Mm;
    default: return DepthEncoding::kFloat32;
  }
}

PixelRect FromWire(const v1::Rect& r) { return PixelRect{r.x(), r.y(), r.width(), r.height()}; }

absl::StatusOr<cv::Mat> AsBgr8(const cv::Mat& image) {
  if (image.depth() != CV_8U) {
    return absl::InvalidArgumentError(
        absl::StrCat("frame pixels must be 8-bit (got OpenCV depth ", image.depth(), ")"));
  }
  cv::Mat bgr;
  switch (image.channels()) {
    case 3: return image;
    case 1: cv::cvtColor(image, bgr, cv::COLOR_GRAY2BGR); return bgr;
    case 4: cv::cvtColor(image, bgr, cv::COLOR_BGRA2BGR); return bgr;
    default: break;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("frame must have 1, 3 or 4 channels, got ", image.channels()));
}

}  // namespace

absl::Status FromFrameStatus(const v1::FrameStatus& status) {
  if (status.code() == 0) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(status.code()), status.message());
}

absl::StatusOr<v1::DepthRequest> BuildDepthRequest(const DepthFrame& frame,
                                                   const FrameRequestOptions& options,
                                                   uint64_t sequence, FrameContext* context) {
  if (absl::Status st = ValidateIntrinsics(frame.intrinsics); !st.ok()) return st;
  if (frame.intrinsics.cx.has_value() != frame.intrinsics.cy.has_value()) {
    return absl::InvalidArgumentError("give both cx and cy, or neither (the image centre)");
  }
  v1::DepthRequest r;
  r.set_frame_id(sequence);
  r.set_timestamp_us(frame.timestamp_us);
  context->sequence = sequence;
  context->index = frame.index >= 0 ? frame.index : static_cast<int64_t>(sequence);
  context->timestamp_us = frame.timestamp_us;
  if (!frame.encoded.empty()) {
    if (!frame.image.empty()) {
      return absl::InvalidArgumentError("frame has both pixels and encoded bytes; give one");
    }
    auto header = ReadImageHeader(frame.encoded);
    if (!header.ok()) return header.status();
    context->image_width = header->width;
    context->image_height = header->height;
    r.set_encoded(frame.encoded);
  } else {
    if (frame.image.empty()) return absl::InvalidArgumentError("frame has no pixels");
    auto bgr = AsBgr8(frame.image);
    if (!bgr.ok()) return bgr.status();
    // TRAP: a caller that reads the next frame into the same cv::Mat (VideoCapture::read does)
    // overwrites its buffer in place, shared or not; keep a copy of our own.
    context->image = bgr->data == frame.image.data ? bgr->clone() : *bgr;
    context->image_width = bgr->cols;
    context->image_height = bgr->rows;
    std::vector<uchar> bytes;
    switch (options.transport) {
      case FrameTransport::kRaw: {
        v1::RawImage* raw = r.mutable_raw();
        raw->set_width(static_cast<uint32_t>(bgr->cols));
        raw->set_height(static_cast<uint32_t>(bgr->rows));
        raw->set_format(v1::BGR8);
        const size_t row = static_cast<size_t>(bgr->cols) * 3;
        std::string* data = raw->mutable_data();
        data->resize(row * bgr->rows);
        for (int y = 0; y < bgr->rows; ++y) {
          std::copy_n(bgr->ptr<char>(y), row, data->data() + y * row);
        }
        break;
      }
      case FrameTransport::kPng:
        // Level 1: most of the size reduction at a fraction of the default level's time.
        if (!cv::imencode(".png", *bgr, bytes, {cv::IMWRITE_PNG_COMPRESSION, 1})) {
          return absl::InternalError("PNG encoding of the frame failed");
        }
        r.set_encoded(std::string(bytes.begin(), bytes.end()));
        break;
      case FrameTransport::kJpeg:
        if (options.jpeg_quality < 1 || options.jpeg_quality > 100) {
          return absl::InvalidArgumentError(
              absl::StrCat("JPEG quality must be 1..100, got ", options.jpeg_quality));
        }
        if (!cv::imencode(".jpg", *bgr, bytes, {cv::IMWRITE_JPEG_QUALITY, options.jpeg_quality})) {
          return absl::InternalError("JPEG encoding of the frame failed");
        }
        r.set_encoded(std::string(bytes.begin(), bytes.end()));
        break;
    }
  }
  v1::Intrinsics* k = r.mutable_intrinsics();
  k->set_fx(frame.intrinsics.fx);
  k->set_fy(frame.intrinsics.fy);
  if (frame.intrinsics.cx) {
    k->set_cx(*frame.intrinsics.cx);
    k->set_cy(*frame.intrinsics.cy);
  }
  r.set_depth_encoding(ToWire(options.wire_encoding));
  r.set_output_frame(options.output_frame == OutputFrame::kAligned ? v1::ALIGNED : v1::ORIGINAL);
  r.set_flip_tta(options.flip_tta);
  r.set_include_bin_centers(options.include_bin_centers);
  r.set_timeout_us(std::max<int64_t>(0, options.frame_timeout_us));
  if (const auto& s = options.stabilize) {
    // Every field, on every request: a stream opened again after a failover starts with them.
    v1::StabilizationOptions* w = r.mutable_stabilization();
    w->set_scale(s->scale);
    w->set_pixels(s->pixels);
    w->set_half_life_frames(s->half_life_frames);
    w->set_blend(s->blend);
    w->set_motion_threshold(s->motion_threshold);
    w->set_max_domain_divergence(s->max_domain_divergence);
    w->set_max_median_jump(s->max_median_jump);
    w->set_max_histogram_distance(s->max_histogram_distance);
    w->set_max_gap_us(s->max_gap_us);
  }
  context->sent_at = Clock::now();
  return r;
}

DepthResult ResultWithStatus(const FrameContext& context, absl::Status status, int attempts) {
  DepthResult r;
  r.sequence = context.sequence;
  r.index = context.index;
  r.timestamp_us = context.timestamp_us;
  r.status = std::move(status);
  r.attempts = attempts;
  r.image = context.image;
  r.timings.round_trip_ms =
      std::chrono::duration<double, std::milli>(Clock::now() - context.sent_at).count();
  return r;
}

DepthResult ResultFromResponse(v1::DepthResponse response, const FrameContext& context,
                               int attempts) {
  DepthResult r = ResultWithStatus(context, FromFrameStatus(response.status()), attempts);
  const v1::FrameTimings& t = response.timings();
  r.timings.preprocess_ms = t.preprocess_us() / 1e3;
  r.timings.queue_ms = t.queue_us() / 1e3;
  r.timings.inference_ms = t.inference_us() / 1e3;
  r.timings.postprocess_ms = t.postprocess_us() / 1e3;
  r.timings.server_ms = t.total_us() / 1e3;
  r.timings.batch_size = static_cast<int>(t.batch_size());
  if (!r.status.ok()) return r;

  const v1::DepthMap& map = response.depth();
  auto depth = DecodeDepth(map.data(), static_cast<int>(map.width()),
                           static_cast<int>(map.height()), FromWire(map.encoding()));
  if (!depth.ok()) {
    r.status = absl::InternalError(
        absl::StrCat("the answer's depth map is malformed: ", depth.status().message()));
    return r;
  }
  r.depth = std::move(*depth);
  r.frame = map.frame() == v1::ALIGNED ? OutputFrame::kAligned : OutputFrame::kOriginal;
  r.intrinsics = PinholeIntrinsics{map.intrinsics().fx(), map.intrinsics().fy(),
                                   map.intrinsics().cx(), map.intrinsics().cy()};
  FovAlignment& a = r.alignment;
  a.image_width = context.image_width;
  a.image_height = context.image_height;
  a.source = FromWire(response.alignment().source_rect());
  a.aligned_width = static_cast<int>(std::lround(response.alignment().scale_x() * a.source.width));
  a.aligned_height =
      static_cast<int>(std::lround(response.alignment().scale_y() * a.source.height));
  if (r.frame == OutputFrame::kAligned) {
    a.aligned_width = r.depth.cols;
    a.aligned_height = r.depth.rows;
  }
  const bool original = r.frame == OutputFrame::kOriginal;
  if (a.source.empty() || a.aligned_width <= 0 || a.aligned_height <= 0 ||
      (original && (r.depth.cols != a.image_width || r.depth.rows != a.image_height))) {
    r.status = absl::InternalError("the answer's alignment does not match its depth map");
    r.depth.release();
    return r;
  }
  r.valid_mask = original ? ValidityMask(a) : AlignedValidityMask(a);
  r.range_domain_probabilities.assign(response.range_domain_probabilities().begin(),
                                      response.range_domain_probabilities().end());
  r.range_domain_upper_bounds_m.assign(response.range_domain_upper_bounds_m().begin(),
                                       response.range_domain_upper_bounds_m().end());
  r.bin_centers_m.assign(response.bin_centers_m().begin(), response.bin_centers_m().end());
  if (response.has_stabilization()) {
    const v1::StabilizationReport& w = response.stabilization();
    StabilizerReport& s = r.stabilization.emplace();
    s.scale_applied = w.scale_applied();
    s.pixels_applied = w.pixels_applied();
    s.raw_median_m = w.raw_median_m();
    s.used_median_m = w.used_median_m();
    s.reset = w.reset();
    s.reset_reason = w.reset_reason();
  }
  return r;
}

}  // namespace client_internal
}  // namespace sm4depth
