// Between the client library's values and the wire messages, both ways. Both back ends (the
// gRPC client and the in-process pipeline) speak v1::DepthRequest / v1::DepthResponse, so one
// conversion makes their results the same.
#ifndef SM4DEPTH_CLIENT_WIRE_CONVERSION_H_
#define SM4DEPTH_CLIENT_WIRE_CONVERSION_H_

#include <chrono>
#include <cstdint>

#include <opencv2/core/mat.hpp>

#include "absl/status/statusor.h"
#include "sm4depth/client.h"
#include "sm4depth/v1/depth_service.pb.h"

namespace sm4depth::client_internal {

using Clock = std::chrono::steady_clock;

// What a session remembers of a frame between Send and its answer.
struct FrameContext {
  uint64_t sequence = 0;
  int64_t index = 0;
  int64_t timestamp_us = 0;
  int image_width = 0;
  int image_height = 0;
  cv::Mat image;  // BGR as sent, when the frame came as pixels
  Clock::time_point sent_at;
};

// Checks the frame and builds its request (wire frame_id = the session's sequence number).
absl::StatusOr<v1::DepthRequest> BuildDepthRequest(const DepthFrame& frame,
                                                   const FrameRequestOptions& options,
                                                   uint64_t sequence, FrameContext* context);

// The answer as a result: CV_32F metres whatever the wire encoding, the validity mask from the
// frame's alignment (the same functions offline inference uses), probabilities, timings.
DepthResult ResultFromResponse(v1::DepthResponse response, const FrameContext& context,
                               int attempts);
// A result that carries only a status (cancelled, session failed, ...).
DepthResult ResultWithStatus(const FrameContext& context, absl::Status status, int attempts);

// A per-frame status as an absl::Status (gRPC and absl codes share their numbers).
absl::Status FromFrameStatus(const v1::FrameStatus& status);

}  // namespace sm4depth::client_internal

#endif  // SM4DEPTH_CLIENT_WIRE_CONVERSION_H_
