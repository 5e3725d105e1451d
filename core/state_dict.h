// The weights of a checkpoint as read from disk, before any LibTorch object exists: names,
// dtypes, shapes and strides, with the bytes still in the file's memory mapping. Both file
// formats (torch.save zip, safetensors) read into this; the network loader, `convert` and
// `info` work from it.
#ifndef SM4DEPTH_CORE_STATE_DICT_H_
#define SM4DEPTH_CORE_STATE_DICT_H_

#include <cstdint>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "mapped_file.h"
#include "sm4depth/checkpoint.h"

namespace sm4depth {

enum class DType { kFloat32, kFloat64, kFloat16, kBFloat16, kInt64, kInt32, kInt16, kInt8, kUInt8,
                   kBool };

int DTypeSize(DType t);
bool DTypeIsFloating(DType t);
// safetensors spelling: F32, F64, F16, BF16, I64, I32, I16, I8, U8, BOOL.
const char* DTypeSafetensorsName(DType t);
std::optional<DType> DTypeFromSafetensorsName(absl::string_view name);

struct TensorRecord {
  DType dtype = DType::kFloat32;
  std::vector<int64_t> shape;
  std::vector<int64_t> strides;  // in elements
  int64_t storage_offset = 0;    // in elements
  const uint8_t* storage = nullptr;
  uint64_t storage_bytes = 0;

  int64_t numel() const;
  bool is_contiguous() const;
  // Copies the elements in row-major order into dst (numel() * DTypeSize(dtype) bytes).
  void CopyContiguous(uint8_t* dst) const;
};

std::string ShapeString(const std::vector<int64_t>& shape);

struct StateDict {
  WeightsFormat format = WeightsFormat::kSafetensors;
  std::shared_ptr<const MappedFile> file;  // keeps every TensorRecord's bytes alive
  std::vector<std::pair<std::string, TensorRecord>> tensors;  // in file order
  std::map<std::string, std::string> metadata;
  std::optional<int64_t> global_step;
  bool stripped_module_prefix = false;

  const TensorRecord* Find(const std::string& name) const;
  void BuildIndex();

 private:
  std::map<std::string, size_t> index_;
};

// Reads a checkpoint of either format, detected from its first bytes. Keys lose a leading
// "module." (DataParallel). Errors are InvalidArgument (bad file) or NotFound (no file).
absl::StatusOr<StateDict> ReadStateDict(const std::string& path);

// The torch.save zip reader (checkpoint_torch_zip.cc) and the safetensors reader and writer.
absl::StatusOr<StateDict> ReadTorchZipCheckpoint(std::shared_ptr<const MappedFile> file);
absl::StatusOr<StateDict> ReadSafetensors(std::shared_ptr<const MappedFile> file);
absl::Status WriteSafetensors(const StateDict& dict, const std::string& path,
                              const std::map<std::string, std::string>& metadata);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_STATE_DICT_H_
