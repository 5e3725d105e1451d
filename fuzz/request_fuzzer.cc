// The request validator: bytes parsed as a v1::DepthRequest (what gRPC hands the service),
// then PrepareFrame (server/frame_processing.h) with small limits, then, for a frame it
// accepts, FillDepthResponse with a constant depth map standing in for the network.
//
// Contracts checked beyond "no crash, no sanitizer report":
// - stable-video stream options are refused with INVALID_ARGUMENT and a message, or give a
//   stabiliser (the same one for the same options again);
// - a refused frame is INVALID_ARGUMENT or RESOURCE_EXHAUSTED with a message (the service
//   answers it alone with that status);
// - an accepted frame is aligned into an input buffer of exactly the network's input size;
// - its answer fits in max_message_bytes: PrepareFrame refuses from the header any frame whose
//   answer would not (issue 14: an oversized answer used to fail the whole stream).
//
// Limits are small so that one input stays fast: 4 Mpx, a 64 x 48 aligned frame, 1 MiB
// messages (gRPC itself refuses a request over the limit before the service sees it, so larger
// inputs are skipped).
#include <cstddef>
#include <cstdint>

#include <opencv2/core/mat.hpp>

#include "absl/strings/str_cat.h"
#include "frame_processing.h"
#include "fuzz_check.h"
#include "sm4depth/v1/depth_service.pb.h"

namespace {

constexpr int64_t kMaxFramePixels = 4'000'000;
constexpr int kFuzzAlignedWidth = 64;
constexpr int kFuzzAlignedHeight = 48;
constexpr int64_t kMaxMessageBytes = 1 << 20;

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace sm4depth;
  if (size > static_cast<size_t>(kMaxMessageBytes)) return -1;  // gRPC refuses it first
  v1::DepthRequest request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) return 0;  // so does gRPC

  // A stream's stable-video options (the first request that carries them starts the stream's
  // stabiliser): refused with INVALID_ARGUMENT and a message, or a stabiliser that the same
  // options give back again.
  if (request.has_stabilization()) {
    server::StreamStabilization stabilization;
    auto stabilizer = stabilization.ForRequest(request);
    if (!stabilizer.ok()) {
      FuzzLog("stabilization", stabilizer.status());
      FUZZ_CHECK(stabilizer.status().code() == absl::StatusCode::kInvalidArgument);
      FUZZ_CHECK(!stabilizer.status().message().empty());
      return 0;
    }
    FUZZ_CHECK(*stabilizer != nullptr);
    auto again = stabilization.ForRequest(request);
    FUZZ_CHECK(again.ok() && *again == *stabilizer);
  }

  static InputPool inputs(kFuzzAlignedWidth, kFuzzAlignedHeight);
  auto frame = server::PrepareFrame(request, kMaxFramePixels, inputs, kMaxMessageBytes);
  if (!frame.ok()) {
    FuzzLog("request", frame.status());
    FUZZ_CHECK(frame.status().code() == absl::StatusCode::kInvalidArgument ||
               frame.status().code() == absl::StatusCode::kResourceExhausted);
    FUZZ_CHECK(!frame.status().message().empty());
    return 0;
  }
  FUZZ_CHECK(frame->input.width() == kFuzzAlignedWidth &&
             frame->input.height() == kFuzzAlignedHeight);
  FUZZ_CHECK(frame->intrinsics.cx.has_value() && frame->intrinsics.cy.has_value());

  // The network's part, faked: a constant depth on the aligned grid, 4 range domains, 64 bins
  // (the real network's counts, so the answer's overhead is realistic).
  DepthPrediction prediction;
  prediction.depth = cv::Mat(kFuzzAlignedHeight, kFuzzAlignedWidth, CV_32F, cv::Scalar(2.5f));
  prediction.range_domain_probabilities = {0.25f, 0.25f, 0.25f, 0.25f};
  prediction.bin_centers.assign(64, 1.0f);
  v1::DepthResponse response;
  server::FillDepthResponse(prediction, *frame, request, {1.0, 5.0, 20.0, 80.0}, &response);

  const v1::DepthMap& depth = response.depth();
  const size_t bpp = request.depth_encoding() == v1::FLOAT32 ? 4 : 2;
  FUZZ_CHECK(depth.data().size() == size_t{depth.width()} * depth.height() * bpp);
  if (request.output_frame() == v1::ALIGNED) {
    FUZZ_CHECK(depth.width() == kFuzzAlignedWidth && depth.height() == kFuzzAlignedHeight);
  } else {
    FUZZ_CHECK(static_cast<int>(depth.width()) == frame->alignment.image_width &&
               static_cast<int>(depth.height()) == frame->alignment.image_height);
  }
  FUZZ_CHECK(response.ByteSizeLong() <= static_cast<size_t>(kMaxMessageBytes));
  FuzzLog("request", absl::OkStatus(),
          absl::StrCat(frame->alignment.image_width, "x", frame->alignment.image_height,
                       " image, answer of ", response.ByteSizeLong(), " bytes"));
  return 0;
}
