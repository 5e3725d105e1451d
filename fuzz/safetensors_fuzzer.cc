// The safetensors reader (ReadSafetensors in core/state_dict.cc): the 8-byte header length, the
// JSON header and every tensor's dtype, shape and data_offsets, over an exactly sized heap copy
// of the input (in_memory_file.cc). Then ReadStateDict on the same bytes, the loader's entry
// point: format detection by the first bytes, the extent check of every tensor, the "module."
// prefix and duplicate keys.
//
// Contracts checked beyond "no crash, no sanitizer report":
// - errors are INVALID_ARGUMENT with a message;
// - every accepted tensor's bytes lie inside the file's data section, and hold exactly
//   numel x dtype size bytes; tensors are copied out with CopyContiguous (as `sm4depth convert`
//   does) so ASan sees every byte.
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "fuzz_check.h"
#include "in_memory_file.h"
#include "state_dict.h"

namespace {

void CheckTensors(const sm4depth::StateDict& dict, const sm4depth::MappedFile& file) {
  using namespace sm4depth;
  std::vector<uint8_t> buffer;
  for (const auto& [name, t] : dict.tensors) {
    const int64_t numel = t.numel();
    FUZZ_CHECK(numel >= 0);
    FUZZ_CHECK(t.storage >= file.data() &&
               t.storage_bytes <= static_cast<uint64_t>(file.data() + file.size() - t.storage));
    const uint64_t bytes = static_cast<uint64_t>(numel) * DTypeSize(t.dtype);
    if (numel == 0 || bytes > (1u << 20)) continue;
    buffer.resize(bytes);
    t.CopyContiguous(buffer.data());
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace sm4depth;
  auto file = fuzz::OpenInMemoryFile("fuzz.safetensors", data, size);
  auto dict = ReadSafetensors(file);
  FuzzLog("safetensors", dict.status(),
          dict.ok() ? std::to_string(dict->tensors.size()) + " tensors" : "");
  if (!dict.ok()) {
    FUZZ_CHECK(dict.status().code() == absl::StatusCode::kInvalidArgument);
    FUZZ_CHECK(!dict.status().message().empty());
  } else {
    FUZZ_CHECK(dict->format == WeightsFormat::kSafetensors);
    for (const auto& [name, t] : dict->tensors) {
      FUZZ_CHECK(t.storage_bytes == static_cast<uint64_t>(t.numel()) * DTypeSize(t.dtype));
    }
    CheckTensors(*dict, *file);
  }

  auto whole = ReadStateDict("fuzz.safetensors");
  FuzzLog("safetensors (ReadStateDict)", whole.status());
  if (!whole.ok()) {
    FUZZ_CHECK(whole.status().code() == absl::StatusCode::kInvalidArgument);
    FUZZ_CHECK(!whole.status().message().empty());
    return 0;
  }
  FUZZ_CHECK(!whole->tensors.empty());
  for (const auto& [name, t] : whole->tensors) FUZZ_CHECK(whole->Find(name) != nullptr);
  CheckTensors(*whole, *whole->file);
  return 0;
}
