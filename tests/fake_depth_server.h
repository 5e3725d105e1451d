// A stand-in for sm4depth-server in the client library's unit tests: the same gRPC service and
// health, no model. It answers each frame at once with a constant depth (frame_id + 1 metres)
// over the image, and can be told to hold its answers, break its first stream, or drain it.
#ifndef SM4DEPTH_TESTS_FAKE_DEPTH_SERVER_H_
#define SM4DEPTH_TESTS_FAKE_DEPTH_SERVER_H_

#include <grpcpp/grpcpp.h>

#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "sm4depth/v1/depth_service.grpc.pb.h"

namespace sm4depth::testing {

struct FakeBehaviour {
  // The first stream ends with UNAVAILABLE once it has answered this many frames (-1: never).
  int break_first_stream_after = -1;
  // The first stream answers UNAVAILABLE ("draining") once it has answered this many (-1: never).
  int drain_first_stream_after = -1;
  // Answers wait for Release().
  bool hold = false;
  // The message limit it takes and advertises in ModelInfo.limits (0: 64 MiB, not advertised).
  int max_message_bytes = 0;
  // The pixel limit it advertises in ModelInfo.limits (0: not advertised).
  int64_t max_frame_pixels = 0;
  // Each answer takes this long, one after another (a network that runs one frame at a time),
  // and its timings say so (inference and server time; batch 1).
  int network_ms = 0;
};

class FakeDepthServer {
 public:
  explicit FakeDepthServer(FakeBehaviour behaviour = {});
  ~FakeDepthServer();

  int port() const { return port_; }
  std::string address() const { return "127.0.0.1:" + std::to_string(port_); }
  void SetServing(bool serving);
  void Release(int answers);
  // Frame ids in arrival order, one list per stream.
  std::vector<std::vector<uint64_t>> received() const;
  int streams() const;
  // The "authorization" metadata each stream arrived with.
  std::vector<std::string> authorizations() const;
  void Shutdown();

  // The answer the fake gives a request.
  static v1::DepthResponse Answer(const v1::DepthRequest& request);

 private:
  class Service;
  std::unique_ptr<Service> service_;
  std::unique_ptr<grpc::Server> server_;
  int port_ = 0;
};

}  // namespace sm4depth::testing

#endif  // SM4DEPTH_TESTS_FAKE_DEPTH_SERVER_H_
