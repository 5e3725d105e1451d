// Where the network's weights come from, for every command that runs it in process.
#ifndef SM4DEPTH_CLIENT_CLI_WEIGHTS_FLAGS_H_
#define SM4DEPTH_CLIENT_CLI_WEIGHTS_FLAGS_H_

#include <CLI/CLI.hpp>

#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "sm4depth/depth_model.h"

namespace sm4depth::cli {

struct WeightsFlags {
  std::string checkpoint;
  std::string random_weights;
  std::string device = "cpu";
  std::string precision = "fp32";
  int threads = 0;
  bool cuda_graphs = false;

  // Adds --checkpoint, --random-weights, --device, --precision, --cuda-graphs, --threads; returns them (so a
  // command can make --server exclude them).
  std::vector<CLI::Option*> Add(CLI::App* cmd);
  // Loads the checkpoint (default $SM4DEPTH_CHECKPOINT or models/best_ckpt) or builds the
  // random network, warning on stderr that its depth means nothing.
  absl::StatusOr<std::unique_ptr<DepthModel>> Build() const;
};

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_WEIGHTS_FLAGS_H_
