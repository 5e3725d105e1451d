// The client library: frames with intrinsics in, metric depth out, in order, from a server
// (DepthClient, over gRPC) or from the network in this process (CreateEmbeddedBackend in
// embedded.h). Both are DepthBackends with the same sessions and the same results: one pipeline,
// two back ends. No gRPC, protobuf or LibTorch types here (pimpl).
//
// A session is one stream of frames (a video, a camera). Send() never reorders and keeps at most
// `window` frames in flight (sent and not yet handed back); results come back in send order,
// through a callback or a blocking Next(), and every frame sent is answered exactly once: with
// depth, with its own error (a bad frame fails alone), or, when the session is cancelled or
// cannot go on, with that status. When a server dies or drains mid-stream, a remote session opens
// a new stream (on another target where there is one) and re-sends every frame that had no
// answer; the caller sees nothing of it but the `attempts` count.
#ifndef SM4DEPTH_CLIENT_H_
#define SM4DEPTH_CLIENT_H_

#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <opencv2/core/mat.hpp>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "sm4depth/depth_encoding.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/limits.h"
#include "sm4depth/point_cloud.h"
#include "sm4depth/video_stabilizer.h"

namespace grpc {
class ChannelCredentials;
}  // namespace grpc

namespace sm4depth {

// How a frame's pixels travel. Raw pixels and PNG are lossless; JPEG is an explicit opt-in for
// thin links (it changes the pixels, and so the depth).
enum class FrameTransport { kRaw, kPng, kJpeg };
absl::StatusOr<FrameTransport> ParseFrameTransport(const std::string& name);  // raw, png, jpeg

enum class OutputFrame {
  kOriginal,  // depth on the sent image's pixel grid, 0 outside the aligned field of view
  kAligned,   // the network's canonical frame (564 x 424)
};

// What to ask for each frame of a session (or of one Estimate call).
struct FrameRequestOptions {
  OutputFrame output_frame = OutputFrame::kOriginal;
  // The encoding on the wire; results are always CV_32F metres. FLOAT16 halves the bytes
  // (about 3 significant digits); UINT16_MM is millimetres.
  DepthEncoding wire_encoding = DepthEncoding::kFloat32;
  bool flip_tta = false;             // the authors' test-time augmentation (twice the compute)
  bool include_bin_centers = false;  // DepthResult::bin_centers_m
  FrameTransport transport = FrameTransport::kRaw;
  int jpeg_quality = 95;             // with kJpeg, 1..100
  // A frame that has not started running this long after the server received it is answered
  // DEADLINE_EXCEEDED instead of computed (stale frames of a live camera). 0: no limit.
  int64_t frame_timeout_us = 0;
  // Stable video depth (video_stabilizer.h, docs/API.md): the session's stream is stabilised
  // with these options (scale, pixels or both). The stream's, not the frame's: keep them the
  // same for every frame of a session. Unset: the plain network's depth, bit for bit.
  std::optional<StabilizerOptions> stabilize;
};

struct DepthFrame {
  // 8-bit BGR (as OpenCV decodes; grey and BGRA are converted). Or, instead:
  cv::Mat image;
  // JPEG or PNG file bytes, sent as they are (image must then be empty).
  std::string encoded;
  Intrinsics intrinsics;   // pixels of this image; no cx/cy: the image centre
  int64_t index = -1;      // the caller's number (e.g. the source frame); -1: the sequence number
  int64_t timestamp_us = 0;
};

struct DepthTimings {
  double preprocess_ms = 0;   // decode and FOV alignment
  double queue_ms = 0;        // admitted until its batch started
  double inference_ms = 0;    // the network's run of the frame's batch
  double postprocess_ms = 0;  // mapping back and encoding
  double server_ms = 0;       // received until answered, where it ran
  // Send() took the frame (its encoding included; not a wait for room in the window) until the
  // answer reached this process, re-sends included.
  double round_trip_ms = 0;
  int batch_size = 0;
};

struct DepthResult {
  uint64_t sequence = 0;  // 0, 1, 2, ... in send order
  int64_t index = 0;      // DepthFrame::index (or the sequence number)
  int64_t timestamp_us = 0;
  absl::Status status;    // OK, or why this frame has no depth
  cv::Mat depth;          // CV_32F metres; 0 = invalid (outside the field of view)
  cv::Mat valid_mask;     // CV_8U, 255 where the depth comes from the image
  OutputFrame frame = OutputFrame::kOriginal;
  PinholeIntrinsics intrinsics;  // of the depth map's own pixel grid (for back-projection)
  FovAlignment alignment;        // the frame's FOV alignment (source rectangle, scale)
  std::vector<float> range_domain_probabilities;   // K, sum to 1
  std::vector<float> range_domain_upper_bounds_m;  // 8, 24, 48, 80 for K = 4
  std::vector<float> bin_centers_m;                // when asked for (the centres used)
  std::optional<StabilizerReport> stabilization;   // on a stabilised session
  DepthTimings timings;
  int attempts = 0;  // times the frame was sent (more than 1 after a failover)
  cv::Mat image;     // the frame's pixels as sent (when given as DepthFrame::image)

  bool ok() const { return status.ok(); }
  // Median of the valid depth (0 when none).
  double MedianDepth() const;
};

enum class SendMode {
  kBlock,   // wait while the window is full
  kNoWait,  // return ResourceExhausted ("would block") instead; the frame is not taken
};

struct SessionOptions {
  int window = 4;  // frames in flight: sent and not yet handed back
  FrameRequestOptions request;
  // When set, results are handed to it in order on the session's own delivery thread (a slow
  // callback slows only this session, through its window); Next() is then not used. It may
  // call Send, Cancel and stats; Close (which then waits for every answer, and the callbacks
  // still due run after this one returns); or destroy the session (no callback follows).
  std::function<void(DepthResult)> on_result;
};

struct SessionStats {
  int64_t sent = 0;       // frames taken by Send
  int64_t answered = 0;   // results handed back
  int64_t resent = 0;     // frame re-sends after a failover
  int64_t reconnects = 0; // new streams opened after the first
  int64_t in_flight = 0;
};

bool IsWouldBlock(const absl::Status& status);

class DepthSession {
 public:
  virtual ~DepthSession() = default;  // cancels a session that was not closed
  // Queues a frame; returns its sequence number. Errors: would block (kNoWait, window full), a
  // frame that cannot be sent (no pixels, bad intrinsics, over the message limit), or the
  // session has ended (closed, cancelled, or failed: the status says why).
  virtual absl::StatusOr<uint64_t> Send(const DepthFrame& frame,
                                        SendMode mode = SendMode::kBlock) = 0;
  // Pull mode: the next result in send order, waiting for it; nullopt once the session has
  // ended and every result has been returned.
  virtual std::optional<DepthResult> Next() = 0;
  // The same, waiting at most `timeout`: nullopt also when no result came in time.
  virtual std::optional<DepthResult> Next(std::chrono::milliseconds timeout) = 0;
  // No more frames: waits until every frame is answered (with a callback: until every callback
  // has returned) and returns the session's status (OK, or why it could not go on).
  virtual absl::Status Close() = 0;
  // Stops now: frames without an answer are answered CANCELLED.
  virtual void Cancel() = 0;
  virtual SessionStats stats() const = 0;
};

// What serves depth, as a user would want it described.
struct BackendInfo {
  std::string where;  // "in process" or the server targets
  std::string variant;
  bool random_weights = false;
  std::string weights_source;
  std::string device;
  std::string precision;
  std::string server_version;
  int max_inflight_per_stream = 0;
  // The most pixels a frame, and its field-of-view window, may have (--max-frame-pixels);
  // 0: the server does not say.
  int64_t max_frame_pixels = 0;
  // The most frames run together, across streams (--max-batch-size; ModelInfo's
  // max_batch_size); 0: the server does not say.
  int max_batch_size = 0;
  std::vector<float> range_domain_upper_bounds_m;
};

// Where depth comes from: a server (DepthClient) or the network in this process.
class DepthBackend {
 public:
  virtual ~DepthBackend() = default;
  virtual absl::StatusOr<std::unique_ptr<DepthSession>> OpenSession(
      const SessionOptions& options) = 0;
  // One frame; a frame's own failure is the returned status.
  virtual absl::StatusOr<DepthResult> Estimate(const DepthFrame& frame,
                                               const FrameRequestOptions& options = {}) = 0;
  virtual absl::StatusOr<BackendInfo> Describe() = 0;
};

// Reconnection after UNAVAILABLE (and the other transient failures). The count starts again
// whenever a frame was answered.
struct RetryPolicy {
  int max_attempts = 6;
  std::chrono::milliseconds initial_backoff{100};
  double multiplier = 2.0;
  std::chrono::milliseconds max_backoff{5000};
};

struct ClientOptions {
  // "host:port", or several: "host:port,host:port" (each stream on the SERVING server with the
  // fewest of this client's streams), or one gRPC target URI (dns:///name:port: gRPC resolves it
  // and spreads streams with round_robin over servers whose health is SERVING).
  std::string targets;
  std::chrono::milliseconds call_timeout{60000};     // each unary call (Estimate, info)
  std::chrono::milliseconds connect_timeout{20000};  // waiting for a SERVING server
  bool wait_for_serving = true;  // grpc.health.v1 SERVING before the first frame
  // The largest gRPC message either way. 0 (the default): the server's own limit, as its
  // GetModelInfo advertises it, asked once (by Describe, or before the first frame is sent);
  // kDefaultMaxMessageBytes when it cannot be asked. With several servers, the first one asked
  // speaks for all (run them with one limit). Otherwise 1 MiB to 2 GiB - 1: this client's
  // limit whatever the server's (an answer over it fails, saying whose limit it is).
  int64_t max_message_bytes = 0;
  // Keepalive pings, matched to what the server permits (limits.h).
  int keepalive_time_ms = kClientKeepaliveTimeMs;
  int keepalive_timeout_ms = kKeepaliveTimeoutMs;
  RetryPolicy retry;
  // Transport security: TLS when `enabled` or any file is given (docs/SECURITY.md).
  struct Tls {
    bool enabled = false;     // TLS with the system's roots unless ca_file is given
    std::string ca_file;      // PEM roots the server's certificate must chain to
    std::string cert_file;    // PEM client certificate, with key_file (mTLS)
    std::string key_file;
    std::string server_name;  // the name the server's certificate must carry (default: host)
  } tls;
  // A bearer token (the file's first line that is not empty or a '#' comment), sent as
  // "authorization: Bearer <token>" with every call. Needs TLS: gRPC sends none in plain text.
  std::string token_file;
  // What the caller calls the settings above, for the errors and hints that name one: the
  // CLI's flags by default; the frei0r plugin, which has no flags, names its environment.
  struct SettingNames {
    std::string tls = "--tls";  // said as "or <tls> for the system's roots"
    std::string tls_ca = "--tls-ca";
    std::string tls_cert = "--tls-cert";
    std::string tls_key = "--tls-key";
    std::string token_file = "--token-file";
    std::string max_message_bytes = "--max-message-bytes";
  } names;
  // Channel credentials, instead of `tls` and `token_file` (tests, custom authentication).
  std::function<std::shared_ptr<grpc::ChannelCredentials>()> credentials;
  // Metadata sent with every call (e.g. {"authorization", "Bearer ..."}).
  std::vector<std::pair<std::string, std::string>> metadata;
};

// Drops gRPC's own log lines ("E1217 ... ssl_transport_security.cc:1501] Handshake failed",
// once per reconnection attempt) for the whole process unless GRPC_VERBOSITY is set: for
// programs whose errors already say why a server was not reached (the CLI, the frei0r plugin).
void DropGrpcLogLinesUnlessAsked();

class DepthClient : public DepthBackend {
 public:
  // Checks the targets and builds the channel; connects lazily.
  static absl::StatusOr<std::unique_ptr<DepthClient>> Create(const ClientOptions& options);
  // Sessions share the channels with the client: they go on after it is destroyed.
  ~DepthClient() override;

  // Until a server's grpc.health.v1 status for sm4depth.v1.DepthService is SERVING.
  absl::Status WaitForServing(std::chrono::milliseconds timeout);

  absl::StatusOr<std::unique_ptr<DepthSession>> OpenSession(
      const SessionOptions& options) override;
  absl::StatusOr<DepthResult> Estimate(const DepthFrame& frame,
                                       const FrameRequestOptions& options = {}) override;
  absl::StatusOr<BackendInfo> Describe() override;

  struct Shared;  // the channel and what sessions share with it (client/remote_backend.cc)

 private:
  explicit DepthClient(std::shared_ptr<Shared> shared);
  std::shared_ptr<Shared> shared_;
};

}  // namespace sm4depth

#endif  // SM4DEPTH_CLIENT_H_
