// The architecture of an SM4Depth network: everything that differs between base07, large07
// and the fixture's tiny variant. Inferred from a checkpoint's tensor shapes (MODEL.md).
#ifndef SM4DEPTH_NETWORK_CONFIG_H_
#define SM4DEPTH_NETWORK_CONFIG_H_

#include <array>
#include <cstdint>
#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

struct NetworkConfig {
  // Swin-V1 backbone.
  int embed_dim = 128;
  std::array<int, 4> depths = {2, 2, 18, 2};
  std::array<int, 4> heads = {4, 8, 16, 32};
  int window = 7;
  // Pyramid scene transformer.
  int pst_dim = 128;
  int pst_heads = 4;  // not readable from shapes; always 4 in the authors' code
  int pst_layers = 3;
  int pst_ff = 1024;
  std::array<int, 3> pst_patch_sizes = {1, 2, 4};
  int reg_mid = 256;
  int bins = 256;          // N
  int range_domains = 4;   // K
  // HSC decoder.
  std::array<int, 4> decoder = {384, 192, 96, 48};  // d4, d3, d2, d1
  int decoder_last = 16;
  int refine_hidden = 36;                              // refine_out's RRM
  std::array<int, 4> stage_refine_hidden = {768, 384, 192, 96};  // refinenet4..1's RRM
  int pst_max_tokens = 500;  // rows of each stage's positional table

  bool operator==(const NetworkConfig& o) const;
  bool operator!=(const NetworkConfig& o) const { return !(*this == o); }
  std::string DebugString() const;
};

// "base07", "large07", "tiny"; the name of a config when it equals one of these, else "custom".
absl::StatusOr<NetworkConfig> NamedVariant(absl::string_view name);
std::string VariantName(const NetworkConfig& config);

// Input sizes: the grids every stage runs at, and whether the network accepts the size.
struct StageGrids {
  std::array<int, 4> h, w;  // backbone stages 1..4
};
StageGrids ComputeStageGrids(const NetworkConfig& config, int input_height, int input_width);
// The pyramid scene transformer's token reshape and positional table restrict input sizes
// (MODEL.md): this says which and why.
absl::Status CheckInputSize(const NetworkConfig& config, int input_height, int input_width);

}  // namespace sm4depth

#endif  // SM4DEPTH_NETWORK_CONFIG_H_
