// Checkpoint files: what is in one, and conversion to safetensors. No LibTorch here.
#ifndef SM4DEPTH_CHECKPOINT_H_
#define SM4DEPTH_CHECKPOINT_H_

#include <cstdint>
#include <optional>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "sm4depth/network_config.h"

namespace sm4depth {

enum class WeightsFormat { kTorchZip, kSafetensors };
const char* WeightsFormatName(WeightsFormat f);  // "torch-zip", "safetensors"

struct CheckpointSummary {
  std::string path;
  WeightsFormat format = WeightsFormat::kSafetensors;
  std::string variant;  // base07, large07, tiny or custom
  NetworkConfig config;
  int64_t parameters = 0;  // elements of floating tensors in the state dict
  int64_t tensors = 0;
  int64_t bytes = 0;       // of tensor data in the state dict
  std::optional<int64_t> global_step;
  bool stripped_module_prefix = false;
};

// Reads and checks a checkpoint (either format): the architecture from its shapes, then every
// key and shape against that network. The tensor data is not read. Errors are one line, naming
// the file and the problem.
absl::StatusOr<CheckpointSummary> InspectCheckpoint(const std::string& path);

// Writes the checkpoint's model weights (keys without "module.") as safetensors. Checks that
// the weights load into the network first, so a converted file is known to be usable.
absl::Status ConvertCheckpointToSafetensors(const std::string& in_path,
                                            const std::string& out_path);

}  // namespace sm4depth

#endif  // SM4DEPTH_CHECKPOINT_H_
