// The network in this process as a DepthBackend: the same sessions and results as DepthClient,
// computed by the server's own pipeline (decode and FOV alignment on a worker pool overlapping
// the network, batching, in-order answers), without gRPC in between. Links LibTorch.
#ifndef SM4DEPTH_EMBEDDED_H_
#define SM4DEPTH_EMBEDDED_H_

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "sm4depth/client.h"
#include "sm4depth/depth_model.h"

namespace sm4depth {

struct EmbeddedOptions {
  std::string checkpoint;      // or
  std::string random_weights;  // VARIANT[:SEED]
  ModelOptions model;
  // One frame per network pass by default: on a CPU batching gains nothing for one stream.
  int max_batch_size = 1;
  int preprocess_threads = 2;
  int64_t max_frame_pixels = kDefaultMaxFramePixels;
};

absl::StatusOr<std::unique_ptr<DepthBackend>> CreateEmbeddedBackend(
    const EmbeddedOptions& options);
// Around a model already loaded (shared: e.g. by a plugin's instances).
absl::StatusOr<std::unique_ptr<DepthBackend>> CreateEmbeddedBackend(
    std::shared_ptr<DepthModel> model, const EmbeddedOptions& options);

}  // namespace sm4depth

#endif  // SM4DEPTH_EMBEDDED_H_
