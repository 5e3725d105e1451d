// depth_of_one_frame ADDRESS: sends one grey 320x240 frame (fx = fy = 300) to the
// sm4depth-server at ADDRESS through the installed client library and prints its depth's size
// and median on one line. Exit 0 with depth, 1 otherwise.
#include <algorithm>
#include <iostream>
#include <vector>

#include <opencv2/core.hpp>

#include "sm4depth/client.h"

int main(int argc, char** argv) {
  if (argc != 2) {
    std::cerr << "usage: depth_of_one_frame ADDRESS\n";
    return 2;
  }
  sm4depth::ClientOptions options;
  options.targets = argv[1];
  auto client = sm4depth::DepthClient::Create(options);
  if (!client.ok()) {
    std::cerr << client.status() << "\n";
    return 1;
  }
  sm4depth::SessionOptions so;
  bool answered = false;
  so.on_result = [&](sm4depth::DepthResult r) {
    if (!r.ok()) {
      std::cerr << "frame " << r.index << ": " << r.status << "\n";
      return;
    }
    std::vector<float> values(r.depth.begin<float>(), r.depth.end<float>());
    std::nth_element(values.begin(), values.begin() + values.size() / 2, values.end());
    std::cout << "depth " << r.depth.cols << "x" << r.depth.rows << " median "
              << values[values.size() / 2] << " m\n";
    answered = true;
  };
  auto session = (*client)->OpenSession(so);
  if (!session.ok()) {
    std::cerr << session.status() << "\n";
    return 1;
  }
  sm4depth::DepthFrame frame;
  frame.image = cv::Mat(240, 320, CV_8UC3, cv::Scalar(90, 120, 150));
  frame.intrinsics = sm4depth::Intrinsics(300, 300, 160, 120);
  if (auto sent = (*session)->Send(frame); !sent.ok()) {
    std::cerr << sent.status() << "\n";
    return 1;
  }
  if (absl::Status st = (*session)->Close(); !st.ok()) {
    std::cerr << st << "\n";
    return 1;
  }
  return answered ? 0 : 1;
}
