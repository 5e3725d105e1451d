// A request's journey through the pixels: validation, decoding and FOV alignment before the
// network; mapping back, encoding and the response's fields after it. Pure functions over the
// wire types, shared by the streaming and the unary call (and the client library's tests).
#ifndef SM4DEPTH_SERVER_FRAME_PROCESSING_H_
#define SM4DEPTH_SERVER_FRAME_PROCESSING_H_

#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/model_input.h"
#include "sm4depth/video_stabilizer.h"
#include "sm4depth/v1/depth_service.pb.h"

namespace sm4depth::server {

struct PreparedFrame {
  // The network's input, sampled straight from the request's pixels (AlignImageToInput) into
  // a buffer of the pool: the one pass between the received bytes and the network.
  InputBuffer input;
  FovAlignment alignment;
  Intrinsics intrinsics;  // with the principal point resolved
};

// Every check a frame must pass, then decode and align into a buffer of `inputs` (whose size
// is the network's input size). INVALID_ARGUMENT names the problem; RESOURCE_EXHAUSTED for
// images over the pixel limit, and for a frame whose answer would not fit in
// `max_message_bytes` (0: no message limit, in process); both from the image header, before
// decoding allocates or the network runs. A stabilised frame is prepared as any other: its
// stabiliser looks at the input itself (PredictOptions::stabilizer).
// A raw image is read where it lies in the request; an encoded one is decoded into a buffer
// the calling thread keeps for its next frame of the same size (frames up to 3840 x 2160).
// input_sequence: the frame's place in the batches (ScheduledFrame::sequence), which picks its
// buffer in the pool's ring (InputPool::AcquireInSequence); without it, any pooled buffer.
absl::StatusOr<PreparedFrame> PrepareFrame(const v1::DepthRequest& request,
                                           int64_t max_frame_pixels, InputPool& inputs,
                                           int64_t max_message_bytes = 0,
                                           std::optional<uint64_t> input_sequence = {});

// How many decode buffers PrepareFrame's threads hold for their next frames (one at most per
// thread that has decoded a JPEG or PNG): what a count of live image buffers must allow for.
int64_t HeldDecodeBuffers();

// The bytes of the answer beside its depth map (range-domain probabilities, bin centres,
// timings, alignment, field tags), bounded from above.
inline constexpr int64_t kAnswerOverheadBytes = 64 * 1024;

// Fills depth (in the requested frame and encoding), probabilities, bounds, bin centres,
// alignment and the stabiliser's report. Status and timings are the caller's.
void FillDepthResponse(const DepthPrediction& prediction, const PreparedFrame& frame,
                       const v1::DepthRequest& request,
                       const std::vector<double>& range_domain_upper_bounds_m,
                       v1::DepthResponse* response);

// A stream's stabilisation options from the wire, checked: INVALID_ARGUMENT names the field.
absl::StatusOr<StabilizerOptions> StabilizerOptionsFromWire(const v1::StabilizationOptions& wire);

// The stabiliser of one stream (or unary call): made from the first request that carries
// options; a later request may carry the same options or none, and one with other options
// is refused. Thread-safe.
class StreamStabilization {
 public:
  // The stabiliser this request's frame runs with (null: the stream is not stabilised), or why
  // the request's options are refused (the frame then fails alone).
  absl::StatusOr<std::shared_ptr<VideoStabilizer>> ForRequest(const v1::DepthRequest& request);

 private:
  std::mutex mu_;
  std::string options_;  // the serialised options the stabiliser was made from
  std::shared_ptr<VideoStabilizer> stabilizer_;
};

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_FRAME_PROCESSING_H_
