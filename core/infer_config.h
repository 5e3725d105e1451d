#ifndef SM4DEPTH_CORE_INFER_CONFIG_H_
#define SM4DEPTH_CORE_INFER_CONFIG_H_

#include "absl/status/statusor.h"
#include "sm4depth/network_config.h"
#include "state_dict.h"

namespace sm4depth {

// Reads the architecture from the tensor shapes (MODEL.md lists which tensor gives what).
// Errors name the tensor that is missing or has an unexpected shape.
absl::StatusOr<NetworkConfig> InferNetworkConfig(const StateDict& dict);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_INFER_CONFIG_H_
