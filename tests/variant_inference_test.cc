// The published base07 and the large07 layouts: their state dicts (as the authors' network
// names and shapes them) infer the right architecture and load one-to-one without a flag.
// Weights are zeros from one buffer: names and shapes are what is under test, not values.
#include <gtest/gtest.h>

#include <cmath>
#include <vector>

#include "infer_config.h"
#include "sm4depth_net.h"
#include "state_dict.h"

namespace sm4depth {
namespace {

DType FromTorch(c10::ScalarType t) {
  return t == torch::kInt64 ? DType::kInt64 : DType::kFloat32;
}

StateDict StateDictOf(Sm4DepthNetImpl& net, const std::vector<uint8_t>& zeros) {
  StateDict d;
  auto add = [&](const std::string& name, const torch::Tensor& t) {
    TensorRecord r;
    r.dtype = FromTorch(t.scalar_type());
    r.shape.assign(t.sizes().begin(), t.sizes().end());
    r.strides.assign(t.strides().begin(), t.strides().end());
    r.storage = zeros.data();
    r.storage_bytes = zeros.size();
    d.tensors.emplace_back("module." + name, r);  // as DataParallel saved them
  };
  for (const auto& p : net.named_parameters(true)) add(p.key(), p.value());
  for (const auto& b : net.named_buffers(true)) add(b.key(), b.value());
  // ReadStateDict strips the prefix; do the same here.
  for (auto& [name, r] : d.tensors) name = name.substr(7);
  d.BuildIndex();
  return d;
}

class PublishedVariants : public ::testing::TestWithParam<std::string> {};

TEST_P(PublishedVariants, InferFromShapesAndLoadOneToOne) {
  const NetworkConfig expected = *NamedVariant(GetParam());
  Sm4DepthNet source(expected);
  std::vector<uint8_t> zeros(64 << 20, 0);  // larger than the largest tensor (38 MB)
  StateDict dict = StateDictOf(*source, zeros);
  auto inferred = InferNetworkConfig(dict);
  ASSERT_TRUE(inferred.ok()) << inferred.status();
  EXPECT_EQ(*inferred, expected) << inferred->DebugString();
  EXPECT_EQ(VariantName(*inferred), GetParam());
  Sm4DepthNet target(*inferred);
  absl::Status loaded = LoadStateDict(*target, dict);
  EXPECT_TRUE(loaded.ok()) << loaded;
  int64_t floats = 0;
  for (const auto& [name, r] : dict.tensors) {
    if (r.dtype == DType::kFloat32) floats += r.numel();
  }
  if (GetParam() == "base07") {
    // MODEL.md: 128.4 M parameters in the checkpoint (unused modules included).
    EXPECT_NEAR(floats / 1e6, 128.4, 0.05);
    EXPECT_EQ(CheckInputSize(*inferred, 424, 564).ok(), true);
  }
  EXPECT_GT(floats, 0);
}

INSTANTIATE_TEST_SUITE_P(Authors, PublishedVariants, ::testing::Values("base07", "large07"));

}  // namespace
}  // namespace sm4depth
