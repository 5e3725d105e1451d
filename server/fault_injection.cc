// Only in the test build of the service (SM4DEPTH_FAULT_INJECTION); see fault_injection.h.
#include "fault_injection.h"

#include <memory>
#include <mutex>

namespace sm4depth::server::fault {
namespace {

std::mutex mu;
std::shared_ptr<const Hook> current;  // copied out under mu: a hook may block for long

}  // namespace

void SetHook(Hook hook) {
  std::lock_guard<std::mutex> lock(mu);
  current = hook ? std::make_shared<const Hook>(std::move(hook)) : nullptr;
}

void Reached(Point point, uint64_t stream_id) {
  std::shared_ptr<const Hook> hook;
  {
    std::lock_guard<std::mutex> lock(mu);
    hook = current;
  }
  if (hook) (*hook)(point, stream_id);
}

}  // namespace sm4depth::server::fault
