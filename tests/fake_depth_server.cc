#include "fake_depth_server.h"

#include <grpcpp/health_check_service_interface.h>

#include <chrono>
#include <cstring>
#include <thread>

namespace sm4depth::testing {

class FakeDepthServer::Service final : public v1::DepthService::Service {
 public:
  explicit Service(FakeBehaviour b) : behaviour_(b) {}

  grpc::Status StreamDepth(
      grpc::ServerContext* context,
      grpc::ServerReaderWriter<v1::DepthResponse, v1::DepthRequest>* stream) override {
    int index;
    {
      std::lock_guard<std::mutex> lock(mu_);
      index = static_cast<int>(received_.size());
      received_.emplace_back();
      auto auth = context->client_metadata().find("authorization");
      authorizations_.push_back(auth == context->client_metadata().end()
                                    ? ""
                                    : std::string(auth->second.data(), auth->second.size()));
    }
    v1::DepthRequest request;
    int answered = 0;
    while (stream->Read(&request)) {
      {
        std::unique_lock<std::mutex> lock(mu_);
        received_[index].push_back(request.frame_id());
        if (behaviour_.hold) {
          // Cancellation does not notify the condition variable: poll for it.
          while (!(permits_ > 0 || shutdown_ || context->IsCancelled())) {
            cv_.wait_for(lock, std::chrono::milliseconds(20));
          }
          if (permits_ > 0) --permits_;
          if (shutdown_ || context->IsCancelled()) break;
        }
      }
      if (index == 0 && behaviour_.break_first_stream_after >= 0 &&
          answered >= behaviour_.break_first_stream_after) {
        return grpc::Status(grpc::StatusCode::UNAVAILABLE, "the fake server went away");
      }
      if (behaviour_.network_ms > 0) {
        std::this_thread::sleep_for(std::chrono::milliseconds(behaviour_.network_ms));
      }
      v1::DepthResponse response = Answer(request);
      if (behaviour_.network_ms > 0) {
        response.mutable_timings()->set_inference_us(int64_t{1000} * behaviour_.network_ms);
        response.mutable_timings()->set_total_us(int64_t{1000} * behaviour_.network_ms);
      }
      if (index == 0 && behaviour_.drain_first_stream_after >= 0 &&
          answered >= behaviour_.drain_first_stream_after) {
        response.Clear();
        response.set_frame_id(request.frame_id());
        response.mutable_status()->set_code(static_cast<int>(grpc::StatusCode::UNAVAILABLE));
        response.mutable_status()->set_message("not serving: the server is shutting down");
      }
      if (!stream->Write(response)) break;
      ++answered;
    }
    return grpc::Status::OK;
  }

  grpc::Status EstimateDepth(grpc::ServerContext*, const v1::DepthRequest* request,
                             v1::DepthResponse* response) override {
    *response = Answer(*request);
    return grpc::Status::OK;
  }

  grpc::Status GetModelInfo(grpc::ServerContext*, const v1::GetModelInfoRequest*,
                            v1::ModelInfo* info) override {
    info->set_variant("fake");
    info->set_random_weights(true);
    for (float b : {8.f, 24.f, 48.f, 80.f}) info->add_range_domain_upper_bounds_m(b);
    if (behaviour_.max_message_bytes > 0) {
      info->mutable_limits()->set_max_message_bytes(behaviour_.max_message_bytes);
    }
    if (behaviour_.max_frame_pixels > 0) {
      info->mutable_limits()->set_max_frame_pixels(
          static_cast<uint64_t>(behaviour_.max_frame_pixels));
    }
    return grpc::Status::OK;
  }

  FakeBehaviour behaviour_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  std::vector<std::vector<uint64_t>> received_;
  std::vector<std::string> authorizations_;
  int permits_ = 0;
  bool shutdown_ = false;
};

v1::DepthResponse FakeDepthServer::Answer(const v1::DepthRequest& request) {
  v1::DepthResponse r;
  r.set_frame_id(request.frame_id());
  r.set_timestamp_us(request.timestamp_us());
  r.mutable_status()->set_code(0);
  const uint32_t w = request.raw().width(), h = request.raw().height();
  v1::DepthMap* d = r.mutable_depth();
  d->set_width(w);
  d->set_height(h);
  d->set_encoding(v1::FLOAT32);
  std::string data(static_cast<size_t>(w) * h * 4, '\0');
  const float value = static_cast<float>(request.frame_id() + 1);
  for (size_t i = 0; i < static_cast<size_t>(w) * h; ++i) std::memcpy(&data[i * 4], &value, 4);
  d->set_data(std::move(data));
  d->mutable_valid_rect()->set_width(static_cast<int>(w));
  d->mutable_valid_rect()->set_height(static_cast<int>(h));
  d->mutable_intrinsics()->set_fx(request.intrinsics().fx());
  d->mutable_intrinsics()->set_fy(request.intrinsics().fy());
  d->mutable_intrinsics()->set_cx(w / 2.0);
  d->mutable_intrinsics()->set_cy(h / 2.0);
  r.mutable_alignment()->mutable_source_rect()->set_width(static_cast<int>(w));
  r.mutable_alignment()->mutable_source_rect()->set_height(static_cast<int>(h));
  r.mutable_alignment()->set_scale_x(1.0);
  r.mutable_alignment()->set_scale_y(1.0);
  for (int k = 0; k < 4; ++k) r.add_range_domain_probabilities(0.25f);
  for (float b : {8.f, 24.f, 48.f, 80.f}) r.add_range_domain_upper_bounds_m(b);
  r.mutable_timings()->set_batch_size(1);
  return r;
}

FakeDepthServer::FakeDepthServer(FakeBehaviour behaviour)
    : service_(std::make_unique<Service>(behaviour)) {
  grpc::EnableDefaultHealthCheckService(true);
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port_);
  builder.RegisterService(service_.get());
  builder.SetMaxReceiveMessageSize(behaviour.max_message_bytes > 0 ? behaviour.max_message_bytes
                                                                   : 64 << 20);
  server_ = builder.BuildAndStart();
  SetServing(true);
}

FakeDepthServer::~FakeDepthServer() { Shutdown(); }

void FakeDepthServer::SetServing(bool serving) {
  if (auto* health = server_->GetHealthCheckService()) {
    health->SetServingStatus(serving);
    health->SetServingStatus("sm4depth.v1.DepthService", serving);
  }
}

void FakeDepthServer::Release(int answers) {
  {
    std::lock_guard<std::mutex> lock(service_->mu_);
    service_->permits_ += answers;
  }
  service_->cv_.notify_all();
}

std::vector<std::vector<uint64_t>> FakeDepthServer::received() const {
  std::lock_guard<std::mutex> lock(service_->mu_);
  return service_->received_;
}

std::vector<std::string> FakeDepthServer::authorizations() const {
  std::lock_guard<std::mutex> lock(service_->mu_);
  return service_->authorizations_;
}

int FakeDepthServer::streams() const {
  std::lock_guard<std::mutex> lock(service_->mu_);
  return static_cast<int>(service_->received_.size());
}

void FakeDepthServer::Shutdown() {
  if (!server_) return;
  {
    std::lock_guard<std::mutex> lock(service_->mu_);
    service_->shutdown_ = true;
  }
  service_->cv_.notify_all();
  server_->Shutdown(std::chrono::system_clock::now() + std::chrono::milliseconds(100));
  server_->Wait();
  server_.reset();
}

}  // namespace sm4depth::testing
