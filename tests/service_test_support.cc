#include "service_test_support.h"

#include <gtest/gtest.h>
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <sstream>
#include <thread>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace sm4depth::testing {

server::ServerOptions TestServerOptions() {
  server::ServerOptions o;
  o.listen = "127.0.0.1:0";
  o.metrics_listen = "127.0.0.1:0";
  o.random_weights = kTestWeights;
  o.max_batch_size = 4;
  o.max_queue_delay_us = 20000;
  o.preprocess_threads = 2;
  o.shutdown_grace_ms = 10000;
  return o;
}

std::unique_ptr<server::DepthServer> StartTestServer(const server::ServerOptions& options) {
  auto server = server::DepthServer::Start(options);
  EXPECT_TRUE(server.ok()) << server.status();
  if (!server.ok()) return nullptr;
  absl::Status st = (*server)->WaitUntilServing(std::chrono::seconds(120));
  EXPECT_TRUE(st.ok()) << st;
  return std::move(*server);
}

std::shared_ptr<grpc::Channel> Channel(int port, int max_message_bytes) {
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(max_message_bytes);
  args.SetMaxSendMessageSize(max_message_bytes);
  return grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port),
                                   grpc::InsecureChannelCredentials(), args);
}

cv::Mat SyntheticImage(int width, int height, int seed) {
  cv::Mat img(height, width, CV_8UC3);
  cv::RNG rng(static_cast<uint64_t>(seed) * 7919 + 1);
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      img.at<cv::Vec3b>(y, x) = cv::Vec3b(static_cast<uchar>((x * 255) / width),
                                          static_cast<uchar>((y * 255) / height),
                                          static_cast<uchar>((seed * 37) & 255));
    }
  }
  for (int i = 0; i < 12; ++i) {
    cv::circle(img, cv::Point(rng.uniform(0, width), rng.uniform(0, height)),
               rng.uniform(5, width / 4),
               cv::Scalar(rng.uniform(0, 255), rng.uniform(0, 255), rng.uniform(0, 255)), -1);
  }
  return img;
}

std::string EncodePng(const cv::Mat& bgr) {
  std::vector<uchar> buf;
  cv::imencode(".png", bgr, buf);
  return std::string(buf.begin(), buf.end());
}

std::string EncodeJpeg(const cv::Mat& bgr) {
  std::vector<uchar> buf;
  cv::imencode(".jpg", bgr, buf);
  return std::string(buf.begin(), buf.end());
}

v1::DepthRequest GoodRequest(uint64_t frame_id, const cv::Mat& bgr, double f) {
  v1::DepthRequest r;
  r.set_frame_id(frame_id);
  r.set_timestamp_us(static_cast<int64_t>(frame_id) * 33333);
  r.set_encoded(EncodePng(bgr));
  r.mutable_intrinsics()->set_fx(f);
  r.mutable_intrinsics()->set_fy(f);
  return r;
}

int ConnectLoopback(int port, const std::string& bytes) {
  int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    ::close(fd);
    return -1;
  }
  if (!bytes.empty()) ::send(fd, bytes.data(), bytes.size(), MSG_NOSIGNAL);
  return fd;
}

std::string HttpGet(int port, const std::string& path, int* status_code) {
  const int fd = ConnectLoopback(port, "GET " + path + " HTTP/1.1\r\nHost: localhost\r\n\r\n");
  if (fd < 0) return "";
  std::string resp;
  char buf[4096];
  ssize_t n;
  while ((n = ::recv(fd, buf, sizeof(buf), 0)) > 0) resp.append(buf, static_cast<size_t>(n));
  ::close(fd);
  if (status_code) *status_code = resp.size() > 12 ? std::stoi(resp.substr(9, 3)) : 0;
  size_t body = resp.find("\r\n\r\n");
  return body == std::string::npos ? "" : resp.substr(body + 4);
}

std::map<std::string, double> ScrapeMetrics(int port) {
  std::map<std::string, double> m;
  std::istringstream in(HttpGet(port, "/metrics"));
  std::string line;
  while (std::getline(in, line)) {
    if (line.empty() || line[0] == '#') continue;
    size_t sp = line.rfind(' ');
    if (sp == std::string::npos) continue;
    m[line.substr(0, sp)] = std::stod(line.substr(sp + 1));
  }
  return m;
}

bool WaitFor(const std::function<bool()>& pred, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < end) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return pred();
}

bool NothingLeaked(server::DepthServer& server) {
  auto& m = server.metrics();
  return m.frame_states_created.value() == m.frame_states_released.value() &&
         m.stream_states_created.value() == m.stream_states_released.value() &&
         m.frames_in_flight.value() == 0;
}

}  // namespace sm4depth::testing
