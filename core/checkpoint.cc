#include "sm4depth/checkpoint.h"

#include "absl/strings/str_cat.h"
#include "infer_config.h"
#include "sm4depth_net.h"
#include "state_dict.h"

namespace sm4depth {

absl::StatusOr<CheckpointSummary> InspectCheckpoint(const std::string& path) {
  auto dict = ReadStateDict(path);
  if (!dict.ok()) return dict.status();
  auto config = InferNetworkConfig(*dict);
  if (!config.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", config.status().message()));
  }
  {
    // Every name and shape must match the network the shapes describe.
    Sm4DepthNet net(*config);
    if (absl::Status st = CheckStateDictMatches(*net, *dict); !st.ok()) return st;
  }
  CheckpointSummary s;
  s.path = path;
  s.format = dict->format;
  s.config = *config;
  s.variant = VariantName(*config);
  s.global_step = dict->global_step;
  s.stripped_module_prefix = dict->stripped_module_prefix;
  s.tensors = static_cast<int64_t>(dict->tensors.size());
  for (const auto& [name, t] : dict->tensors) {
    if (DTypeIsFloating(t.dtype)) s.parameters += t.numel();
    s.bytes += t.numel() * DTypeSize(t.dtype);
  }
  return s;
}

absl::Status ConvertCheckpointToSafetensors(const std::string& in_path,
                                            const std::string& out_path) {
  auto dict = ReadStateDict(in_path);
  if (!dict.ok()) return dict.status();
  auto config = InferNetworkConfig(*dict);
  if (!config.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(in_path, ": ", config.status().message()));
  }
  {
    // Prove the weights load (names, shapes, dtypes) before writing anything.
    Sm4DepthNet net(*config);
    if (absl::Status st = LoadStateDict(*net, *dict); !st.ok()) return st;
  }
  // A safetensors file converted again keeps what its first conversion was made from.
  const auto from = dict->metadata.find("converted_from");
  std::map<std::string, std::string> metadata = {
      {"format", "pt"},
      {"sm4depth_variant", VariantName(*config)},
      {"converted_from", dict->format == WeightsFormat::kSafetensors && from != dict->metadata.end()
                             ? from->second
                             : WeightsFormatName(dict->format)},
  };
  if (dict->global_step) metadata["global_step"] = std::to_string(*dict->global_step);
  return WriteSafetensors(*dict, out_path, metadata);
}

}  // namespace sm4depth
