// Helpers for the service tests: an in-process server with seeded tiny weights, synthetic
// frames, a stream client, and a /metrics scraper.
#ifndef SM4DEPTH_TESTS_SERVICE_TEST_SUPPORT_H_
#define SM4DEPTH_TESTS_SERVICE_TEST_SUPPORT_H_

#include <grpcpp/grpcpp.h>

#include <chrono>
#include <functional>
#include <map>
#include <memory>
#include <string>

#include <opencv2/core.hpp>

#include "depth_server.h"
#include "sm4depth/v1/depth_service.grpc.pb.h"

namespace sm4depth::testing {

inline constexpr char kTestWeights[] = "tiny:11";

server::ServerOptions TestServerOptions();
std::unique_ptr<server::DepthServer> StartTestServer(const server::ServerOptions& options);

std::shared_ptr<grpc::Channel> Channel(int port, int max_message_bytes = 64 << 20);

// A synthetic scene (gradient plus texture, differing per seed), as BGR.
cv::Mat SyntheticImage(int width, int height, int seed);
std::string EncodePng(const cv::Mat& bgr);
std::string EncodeJpeg(const cv::Mat& bgr);
v1::DepthRequest GoodRequest(uint64_t frame_id, const cv::Mat& bgr, double f = 500.0);

// A TCP connection to 127.0.0.1:port that has sent `bytes` (maybe an unfinished request); the
// caller closes it. -1 when it cannot connect.
int ConnectLoopback(int port, const std::string& bytes = "");

// GET http://127.0.0.1:port/path; returns the body (empty on failure).
std::string HttpGet(int port, const std::string& path, int* status_code = nullptr);
// "name" or "name{labels}" -> value.
std::map<std::string, double> ScrapeMetrics(int port);

// Polls until pred() or timeout; true if pred() held.
bool WaitFor(const std::function<bool()>& pred, std::chrono::milliseconds timeout);
// Frame and stream states created == released (the metrics' own counters).
bool NothingLeaked(server::DepthServer& server);

}  // namespace sm4depth::testing

#endif  // SM4DEPTH_TESTS_SERVICE_TEST_SUPPORT_H_
