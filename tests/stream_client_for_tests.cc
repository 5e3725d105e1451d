// A client process for the service tests: streams frames to ADDRESS until it is killed.
#include <grpcpp/grpcpp.h>

#include <iostream>
#include <thread>

#include "service_test_support.h"

int main(int argc, char** argv) {
  if (argc != 2) {
    std::cerr << "usage: stream_client_for_tests HOST:PORT\n";
    return 2;
  }
  auto channel = grpc::CreateChannel(argv[1], grpc::InsecureChannelCredentials());
  auto stub = sm4depth::v1::DepthService::NewStub(channel);
  grpc::ClientContext ctx;
  auto stream = stub->StreamDepth(&ctx);
  std::thread reader([&] {
    sm4depth::v1::DepthResponse r;
    while (stream->Read(&r)) {
    }
  });
  for (uint64_t i = 0;; ++i) {
    if (!stream->Write(sm4depth::testing::GoodRequest(
            i, sm4depth::testing::SyntheticImage(640, 480, static_cast<int>(i % 7))))) {
      break;
    }
  }
  reader.join();
  return 0;
}
