#include "sm4depth_net.h"

#include <ATen/ATen.h>
#include <ATen/CPUGeneratorImpl.h>
#include <c10/core/GradMode.h>
#include <torch/nn/functional/padding.h>

#include <algorithm>
#include <map>
#include <set>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace sm4depth {
namespace F = torch::nn::functional;

Sm4DepthNetImpl::Sm4DepthNetImpl(const NetworkConfig& config) : config_(config) {
  backbone_ = register_module("backbone", SwinBackbone(config));
  pst_ = register_module("pst", SceneTransformer(config));
  decoder_ = register_module("decoder", HscDecoder(config));
}

void Sm4DepthNetImpl::PrepareForInput(int height, int width) {
  backbone_->PrepareForInput(height, width);
}

void Sm4DepthNetImpl::UseOnednnLinears() { backbone_->UseLowPrecision(torch::kFloat32); }

void Sm4DepthNetImpl::UseLowPrecision(c10::ScalarType type) {
  backbone_->UseLowPrecision(type);
  decoder_->UseLowPrecision(type);
  decoder_type_ = type;
}

NetworkOutput Sm4DepthNetImpl::forward(const torch::Tensor& images) {
  EncodedBatch encoded = Encode(images);
  const torch::Tensor centers = encoded.bin_centers;
  return Decode(encoded, centers);
}

EncodedBatch Sm4DepthNetImpl::Encode(const torch::Tensor& images) {
  auto feats = backbone_->forward(images);
  auto scene = pst_->forward(feats[3]);
  // Bin fusion (the paper's eq. 4, epsilon 0.01): per-domain edges are the cumulative sums of
  // [0.01, w_1..w_N]; fuse them with the domain probabilities; centres are edge midpoints.
  auto probs = scene.domain_logits.softmax(1);                                     // B, K
  auto edges = F::pad(scene.bin_widths, F::PadFuncOptions({1, 0}).value(0.01));   // K, B, N+1
  edges = edges.permute({1, 0, 2}).cumsum(2);                                      // B, K, N+1
  auto fused = (edges * probs.unsqueeze(-1)).sum(1);                               // B, N+1
  const int64_t n = fused.size(1) - 1;
  auto centers = 0.5 * (fused.slice(1, 0, n) + fused.slice(1, 1, n + 1));          // B, N
  feats[3] = scene.features;
  // The decoder runs channels-last: oneDNN's convolutions take half the time in that layout.
  for (auto& f : feats) f = f.to(decoder_type_).contiguous(torch::MemoryFormat::ChannelsLast);
  EncodedBatch out;
  out.features = std::move(feats);
  out.bin_centers = centers;
  out.domain_probabilities = probs;
  out.input_size = {images.size(2), images.size(3)};
  out.held = {scene.features, scene.domain_logits, scene.bin_widths, edges, fused};
  return out;
}

NetworkOutput Sm4DepthNetImpl::Decode(const EncodedBatch& encoded, const torch::Tensor& centers) {
  auto dec = decoder_->forward(encoded.features, centers, encoded.input_size);
  NetworkOutput out;
  out.depth = dec.depth;
  out.stage = dec.stage;
  out.bin_centers = centers;
  out.domain_probabilities = encoded.domain_probabilities;
  return out;
}

namespace {

std::map<std::string, torch::Tensor> NamedState(Sm4DepthNetImpl& net) {
  std::map<std::string, torch::Tensor> state;
  for (const auto& item : net.named_parameters(true)) state[item.key()] = item.value();
  for (const auto& item : net.named_buffers(true)) state[item.key()] = item.value();
  return state;
}

std::string FirstFew(const std::vector<std::string>& names) {
  const size_t shown = std::min<size_t>(names.size(), 4);
  std::string s = absl::StrJoin(names.begin(), names.begin() + shown, ", ");
  if (names.size() > shown) absl::StrAppend(&s, " (and ", names.size() - shown, " more)");
  return s;
}

c10::ScalarType ToScalarType(DType t) {
  switch (t) {
    case DType::kFloat32: return torch::kFloat32;
    case DType::kFloat64: return torch::kFloat64;
    case DType::kFloat16: return torch::kFloat16;
    case DType::kBFloat16: return torch::kBFloat16;
    case DType::kInt64: return torch::kInt64;
    case DType::kInt32: return torch::kInt32;
    case DType::kInt16: return torch::kInt16;
    case DType::kInt8: return torch::kInt8;
    case DType::kUInt8: return torch::kUInt8;
    case DType::kBool: return torch::kBool;
  }
  return torch::kFloat32;
}

}  // namespace

absl::Status CheckStateDictMatches(Sm4DepthNetImpl& net, const StateDict& dict) {
  auto state = NamedState(net);
  std::vector<std::string> missing, unexpected;
  for (const auto& [name, tensor] : state) {
    if (dict.Find(name) == nullptr) missing.push_back(name);
  }
  for (const auto& [name, record] : dict.tensors) {
    if (state.count(name) == 0) unexpected.push_back(name);
  }
  const std::string path = dict.file ? dict.file->path() : std::string("state dict");
  if (!missing.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": missing key(s) for the ", VariantName(net.config()),
                     " network: ", FirstFew(missing)));
  }
  if (!unexpected.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": unexpected key(s): ", FirstFew(unexpected)));
  }
  for (const auto& [name, record] : dict.tensors) {
    const torch::Tensor& dst = state[name];
    std::vector<int64_t> expected(dst.sizes().begin(), dst.sizes().end());
    if (record.shape != expected) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": shape mismatch for key ", name, ": checkpoint has ",
          ShapeString(record.shape), ", the network expects ", ShapeString(expected)));
    }
    const bool dst_floating = dst.is_floating_point();
    if (dst_floating != DTypeIsFloating(record.dtype)) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": key ", name, " has dtype ", DTypeSafetensorsName(record.dtype), ", expected ",
          dst_floating ? "a floating type" : "an integer type"));
    }
  }
  return absl::OkStatus();
}

absl::Status LoadStateDict(Sm4DepthNetImpl& net, const StateDict& dict) {
  if (absl::Status st = CheckStateDictMatches(net, dict); !st.ok()) return st;
  auto state = NamedState(net);
  torch::NoGradGuard no_grad;
  for (const auto& [name, record] : dict.tensors) {
    auto src = torch::from_blob(
        const_cast<uint8_t*>(record.storage) + record.storage_offset * DTypeSize(record.dtype),
        record.shape, record.strides, torch::TensorOptions().dtype(ToScalarType(record.dtype)));
    state[name].copy_(src);
  }
  return absl::OkStatus();
}

void InitializeRandomWeights(Sm4DepthNetImpl& net, uint64_t seed) {
  torch::NoGradGuard no_grad;
  auto gen = at::make_generator<at::CPUGeneratorImpl>(seed);
  for (auto& item : net.named_parameters(true)) {
    const std::string& name = item.key();
    torch::Tensor p = item.value();
    // Generated on the CPU in float64 and converted, so the values do not depend on the device.
    torch::Tensor v = torch::empty(p.sizes(), torch::kFloat64);
    if (absl::EndsWith(name, "positional_encodings")) {
      v.uniform_(0.0, 1.0, gen);  // torch.rand, as the authors initialise it
    } else if (absl::EndsWith(name, "relative_position_bias_table")) {
      v.normal_(0.0, 0.02, gen).clamp_(-0.04, 0.04);
    } else if (p.dim() == 1 && absl::EndsWith(name, ".bias")) {
      v.uniform_(-0.01, 0.01, gen);
    } else if (p.dim() == 1) {
      v.uniform_(0.9, 1.1, gen);  // LayerNorm and BatchNorm scales
    } else {
      // Fan-in scaled uniform (variance 1/fan_in) keeps activations of order one.
      const double fan_in = static_cast<double>(p.numel() / p.size(0));
      const double bound = std::sqrt(3.0 / fan_in);
      v.uniform_(-bound, bound, gen);
    }
    p.copy_(v);
  }
  for (auto& item : net.named_buffers(true)) {
    const std::string& name = item.key();
    if (absl::EndsWith(name, "running_mean")) item.value().zero_();
    if (absl::EndsWith(name, "running_var")) item.value().fill_(1.0);
  }
}

}  // namespace sm4depth
