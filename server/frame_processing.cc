#include "frame_processing.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <string>
#include <utility>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "sm4depth/depth_encoding.h"
#include "sm4depth/image_decode.h"

namespace sm4depth::server {
namespace {

DepthEncoding ToEncoding(v1::DepthEncoding e) {
  switch (e) {
    case v1::FLOAT16: return DepthEncoding::kFloat16;
    case v1::UINT16_MM: return DepthEncoding::kUint16Mm;
    default: return DepthEncoding::kFloat32;
  }
}

void SetRect(const PixelRect& r, v1::Rect* out) {
  out->set_x(static_cast<int32_t>(r.x));
  out->set_y(static_cast<int32_t>(r.y));
  out->set_width(static_cast<int32_t>(r.width));
  out->set_height(static_cast<int32_t>(r.height));
}

absl::StatusOr<cv::Mat> RawImageMat(const v1::RawImage& raw, int64_t max_frame_pixels,
                                    PixelOrder* order) {
  if (raw.width() == 0 || raw.height() == 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("raw image is empty (", raw.width(), "x", raw.height(), ")"));
  }
  const uint64_t pixels = uint64_t{raw.width()} * raw.height();
  if (pixels > static_cast<uint64_t>(max_frame_pixels)) {
    return absl::ResourceExhaustedError(absl::StrCat(
        "raw image of ", raw.width(), "x", raw.height(), " = ", pixels, " pixels is over the ",
        max_frame_pixels, "-pixel limit"));
  }
  if (raw.format() == v1::RGB8) {
    *order = PixelOrder::kRgb;
  } else if (raw.format() == v1::BGR8) {
    *order = PixelOrder::kBgr;
  } else {
    return absl::InvalidArgumentError(absl::StrCat(
        "raw image pixel format ", static_cast<int>(raw.format()), " is not RGB8 or BGR8"));
  }
  const uint64_t row = uint64_t{raw.width()} * 3;
  const uint64_t stride = raw.row_stride() == 0 ? row : raw.row_stride();
  if (stride < row) {
    return absl::InvalidArgumentError(absl::StrCat("raw image row_stride ", stride,
                                                   " is less than width x 3 = ", row));
  }
  if (raw.data().size() != stride * raw.height()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "raw image data has ", raw.data().size(), " bytes; ", raw.width(), "x", raw.height(),
        " with row_stride ", stride, " needs ", stride * raw.height()));
  }
  // A header over the request's bytes: alignment copies only the rectangle it needs.
  return cv::Mat(static_cast<int>(raw.height()), static_cast<int>(raw.width()), CV_8UC3,
                 const_cast<char*>(raw.data().data()), static_cast<size_t>(stride));
}

std::string Megabytes(int64_t bytes) { return absl::StrFormat("%.1f", bytes / 1e6); }

std::atomic<int64_t> held_decode_buffers{0};

// A preparation thread's decode buffer, reused while frames keep their size; counted while it
// holds memory (HeldDecodeBuffers), until the thread ends.
struct DecodeBuffer {
  cv::Mat image;
  bool counted = false;
  void Recount() {
    if (counted != !image.empty()) {
      counted = !image.empty();
      held_decode_buffers.fetch_add(counted ? 1 : -1);
    }
  }
  ~DecodeBuffer() {
    image.release();
    Recount();
  }
};

// Tried as a new user would: one 7680 x 4320 JPEG asking for FLOAT32 depth on its own grid made
// a 132 MB answer; gRPC failed the whole stream ("Sent message larger than max") and the good
// frames behind it were lost. Refused here instead, alone, from the header, saying what fits.
absl::Status CheckAnswerFits(const v1::DepthRequest& request, int64_t max_frame_pixels,
                             int aligned_width, int aligned_height, int64_t max_message_bytes) {
  if (max_message_bytes <= 0) return absl::OkStatus();
  int64_t width = aligned_width, height = aligned_height;
  if (request.output_frame() == v1::ORIGINAL) {
    if (request.image_case() == v1::DepthRequest::kEncoded) {
      auto header = ReadImageHeader(request.encoded());
      if (!header.ok()) return absl::OkStatus();  // decoding says what is wrong
      width = header->width;
      height = header->height;
    } else if (request.image_case() == v1::DepthRequest::kRaw) {
      width = request.raw().width();
      height = request.raw().height();
    }
  }
  // Each side first: two raw uint32 sides multiply past int64 (undefined behaviour).
  if (width > max_frame_pixels || height > max_frame_pixels) return absl::OkStatus();
  const int64_t pixels = width * height;
  if (pixels > max_frame_pixels) return absl::OkStatus();  // the pixel limit says so, next
  auto answer_bytes = [&](int bytes_per_pixel) {
    return pixels * bytes_per_pixel + kAnswerOverheadBytes;
  };
  const int bpp = request.depth_encoding() == v1::FLOAT32 ? 4 : 2;
  if (answer_bytes(bpp) <= max_message_bytes) return absl::OkStatus();
  std::vector<std::string> fits;
  if (bpp == 4 && answer_bytes(2) <= max_message_bytes) {
    fits.push_back(absl::StrCat("FLOAT16 or UINT16_MM depth (", Megabytes(answer_bytes(2)),
                                " MB)"));
  }
  if (request.output_frame() == v1::ORIGINAL) {
    fits.push_back(absl::StrCat("the ALIGNED output frame (", aligned_width, " x ",
                                aligned_height, ")"));
  }
  fits.push_back("a higher --max-message-bytes on the server and the client");
  return absl::ResourceExhaustedError(absl::StrCat(
      "the answer would be ", Megabytes(answer_bytes(bpp)), " MB (", width, " x ", height, " ",
      v1::DepthEncoding_Name(request.depth_encoding()), " depth), over the ",
      max_message_bytes, "-byte message limit; ask for ", absl::StrJoin(fits, ", or ")));
}

}  // namespace

int64_t HeldDecodeBuffers() { return held_decode_buffers.load(); }

absl::StatusOr<PreparedFrame> PrepareFrame(const v1::DepthRequest& request,
                                           int64_t max_frame_pixels, InputPool& inputs,
                                           int64_t max_message_bytes,
                                           std::optional<uint64_t> input_sequence) {
  const int aligned_width = inputs.width(), aligned_height = inputs.height();
  if (!v1::DepthEncoding_IsValid(request.depth_encoding())) {
    return absl::InvalidArgumentError(
        absl::StrCat("unknown depth_encoding value ", request.depth_encoding()));
  }
  if (!v1::OutputFrame_IsValid(request.output_frame())) {
    return absl::InvalidArgumentError(
        absl::StrCat("unknown output_frame value ", request.output_frame()));
  }
  if (!request.has_intrinsics()) {
    return absl::InvalidArgumentError("intrinsics are missing (fx, fy in pixels are required)");
  }
  const v1::Intrinsics& in = request.intrinsics();
  PreparedFrame out;
  out.intrinsics = Intrinsics(in.fx(), in.fy());
  if (in.cx() != 0 || in.cy() != 0) {
    out.intrinsics.cx = in.cx();
    out.intrinsics.cy = in.cy();
  }
  if (absl::Status st = ValidateIntrinsics(out.intrinsics); !st.ok()) return st;
  if (absl::Status st = CheckAnswerFits(request, max_frame_pixels, aligned_width, aligned_height,
                                        max_message_bytes);
      !st.ok()) {
    return st;
  }

  cv::Mat image;
  PixelOrder order = PixelOrder::kBgr;
  switch (request.image_case()) {
    case v1::DepthRequest::kEncoded: {
      // Decoded into this thread's buffer, reused while frames keep their size: a stream of
      // JPEGs allocates no image-sized memory per frame. Only the aligned input outlives this
      // call. Above 4K UHD the buffer is let go rather than held for good.
      thread_local DecodeBuffer buffer;
      auto decoded = DecodeImage(request.encoded(), max_frame_pixels, &buffer.image);
      if (buffer.image.total() > int64_t{3840} * 2160) buffer.image.release();
      buffer.Recount();
      if (!decoded.ok()) return decoded.status();
      image = std::move(*decoded);
      break;
    }
    case v1::DepthRequest::kRaw: {
      auto raw = RawImageMat(request.raw(), max_frame_pixels, &order);
      if (!raw.ok()) return raw.status();
      image = *raw;
      break;
    }
    default:
      return absl::InvalidArgumentError("no image: set encoded (JPEG/PNG bytes) or raw");
  }
  auto alignment = ComputeFovAlignment(image.cols, image.rows, out.intrinsics, max_frame_pixels,
                                       aligned_width, aligned_height);
  if (!alignment.ok()) return alignment.status();
  out.alignment = *alignment;
  if (!out.intrinsics.cx) {
    out.intrinsics.cx = image.cols / 2.0;
    out.intrinsics.cy = image.rows / 2.0;
  }
  out.input = input_sequence ? inputs.AcquireInSequence(*input_sequence) : inputs.Acquire();
  if (absl::Status st = AlignImageToInput(image, order, out.alignment, out.input.data());
      !st.ok()) {
    return st;
  }
  return out;
}

void FillDepthResponse(const DepthPrediction& prediction, const PreparedFrame& frame,
                       const v1::DepthRequest& request,
                       const std::vector<double>& range_domain_upper_bounds_m,
                       v1::DepthResponse* response) {
  const FovAlignment& a = frame.alignment;
  v1::DepthMap* depth = response->mutable_depth();
  const bool aligned = request.output_frame() == v1::ALIGNED;
  const DepthEncoding encoding = ToEncoding(request.depth_encoding());
  depth->set_encoding(request.depth_encoding());
  depth->set_frame(request.output_frame());
  // Encoded straight into the response's bytes: on the ORIGINAL grid row by row, without an
  // image-sized float map in between.
  if (aligned) {
    depth->set_width(static_cast<uint32_t>(prediction.depth.cols));
    depth->set_height(static_cast<uint32_t>(prediction.depth.rows));
    EncodeDepthInto(prediction.depth, encoding, depth->mutable_data());
  } else {
    depth->set_width(static_cast<uint32_t>(a.image_width));
    depth->set_height(static_cast<uint32_t>(a.image_height));
    EncodeDepthOnOriginal(prediction.depth, a, encoding, depth->mutable_data());
  }
  v1::Intrinsics* k = depth->mutable_intrinsics();
  PinholeIntrinsics grid;
  if (aligned) {
    // The image's part of the aligned frame.
    const PixelRect in = a.valid_region();
    const int64_t x0 = static_cast<int64_t>(std::floor((in.x - a.source.x) * a.scale_x()));
    const int64_t y0 = static_cast<int64_t>(std::floor((in.y - a.source.y) * a.scale_y()));
    const int64_t x1 = static_cast<int64_t>(std::ceil((in.right() - a.source.x) * a.scale_x()));
    const int64_t y1 = static_cast<int64_t>(std::ceil((in.bottom() - a.source.y) * a.scale_y()));
    PixelRect r{std::max<int64_t>(0, x0), std::max<int64_t>(0, y0), 0, 0};
    r.width = std::min<int64_t>(a.aligned_width, x1) - r.x;
    r.height = std::min<int64_t>(a.aligned_height, y1) - r.y;
    SetRect(r, depth->mutable_valid_rect());
    grid = AlignedFrameIntrinsics(a, frame.intrinsics);
  } else {
    SetRect(a.valid_region(), depth->mutable_valid_rect());
    grid = ImageIntrinsics(a, frame.intrinsics);
  }
  k->set_fx(grid.fx);
  k->set_fy(grid.fy);
  k->set_cx(grid.cx);
  k->set_cy(grid.cy);
  for (float p : prediction.range_domain_probabilities) {
    response->add_range_domain_probabilities(p);
  }
  for (double b : range_domain_upper_bounds_m) {
    response->add_range_domain_upper_bounds_m(static_cast<float>(b));
  }
  if (request.include_bin_centers()) {
    for (float c : prediction.bin_centers) response->add_bin_centers_m(c);
  }
  v1::Alignment* al = response->mutable_alignment();
  SetRect(a.source, al->mutable_source_rect());
  al->set_scale_x(a.scale_x());
  al->set_scale_y(a.scale_y());
  if (const auto& s = prediction.stabilization) {
    v1::StabilizationReport* r = response->mutable_stabilization();
    r->set_scale_applied(s->scale_applied);
    r->set_pixels_applied(s->pixels_applied);
    r->set_raw_median_m(static_cast<float>(s->raw_median_m));
    r->set_used_median_m(static_cast<float>(s->used_median_m));
    r->set_reset(s->reset);
    r->set_reset_reason(s->reset_reason);
  }
}

absl::StatusOr<StabilizerOptions> StabilizerOptionsFromWire(const v1::StabilizationOptions& w) {
  StabilizerOptions o;
  o.scale = w.scale();
  o.pixels = w.pixels();
  if (!o.scale && !o.pixels) {
    return absl::InvalidArgumentError(
        "stabilization: neither scale nor pixels is on (set one, or leave the field out)");
  }
  if (w.has_half_life_frames()) o.half_life_frames = w.half_life_frames();
  if (w.has_blend()) o.blend = w.blend();
  if (w.has_motion_threshold()) o.motion_threshold = w.motion_threshold();
  if (w.has_max_domain_divergence()) o.max_domain_divergence = w.max_domain_divergence();
  if (w.has_max_median_jump()) o.max_median_jump = w.max_median_jump();
  if (w.has_max_histogram_distance()) o.max_histogram_distance = w.max_histogram_distance();
  if (w.has_max_gap_us()) o.max_gap_us = w.max_gap_us();
  // NaN fails every comparison below: written so that it is refused too.
  if (!(o.half_life_frames > 0 && o.half_life_frames <= 1e6)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "stabilization: half_life_frames must be in (0, 1e6], got ", o.half_life_frames));
  }
  if (!(o.blend >= 0 && o.blend < 1)) {
    return absl::InvalidArgumentError(
        absl::StrCat("stabilization: blend must be in [0, 1), got ", o.blend));
  }
  if (!(o.motion_threshold > 0 && o.motion_threshold <= 255)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "stabilization: motion_threshold must be in (0, 255] grey levels, got ",
        o.motion_threshold));
  }
  for (const auto& [name, v] : {std::pair<const char*, double>{"max_domain_divergence",
                                                               o.max_domain_divergence},
                                {"max_median_jump", o.max_median_jump},
                                {"max_histogram_distance", o.max_histogram_distance}}) {
    if (std::isnan(v)) {
      return absl::InvalidArgumentError(absl::StrCat("stabilization: ", name, " is NaN"));
    }
  }
  return o;
}

absl::StatusOr<std::shared_ptr<VideoStabilizer>> StreamStabilization::ForRequest(
    const v1::DepthRequest& request) {
  std::lock_guard<std::mutex> lock(mu_);
  if (!request.has_stabilization()) return stabilizer_;
  std::string bytes = request.stabilization().SerializeAsString();
  if (stabilizer_) {
    if (bytes != options_) {
      return absl::InvalidArgumentError(
          "stabilization options differ from the ones this stream started with (they are the "
          "stream's: open a new stream to change them)");
    }
    return stabilizer_;
  }
  auto options = StabilizerOptionsFromWire(request.stabilization());
  if (!options.ok()) return options.status();
  stabilizer_ = std::make_shared<VideoStabilizer>(*options);
  options_ = std::move(bytes);
  return stabilizer_;
}

}  // namespace sm4depth::server
