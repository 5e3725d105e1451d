// The restricted unpickler (core/checkpoint_torch_zip.cc) on pickle bytes. The input is the
// `data.pkl` of a torch.save checkpoint: the harness wraps it in a stored zip archive laid out
// as torch.save lays one out ("archive/data.pkl", "archive/version", and eight storages
// "archive/data/0" ... "archive/data/7" of fixed sizes for the pickle's persistent ids to
// name), then reads it with ReadStateDict, the loader's own entry point: the unpickler, the
// state-dict extraction after it, and the extent check of every tensor against its storage.
// So the unpickler is fuzzed directly on pickle bytes, without a refactor of core/, and the
// zip layer (fuzzed on its own by zip_fuzzer) never gets in the way of a mutation.
//
// Contracts checked beyond "no crash, no sanitizer report":
// - errors are INVALID_ARGUMENT with a message (a hostile global is refused, never called);
// - every accepted tensor lies inside its storage: it is copied out with CopyContiguous, as
//   `sm4depth convert` does, so ASan sees every byte it addresses (storages are exactly sized
//   heap copies, see in_memory_file.cc).
#include <cstddef>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "absl/strings/string_view.h"
#include "fuzz_check.h"
#include "in_memory_file.h"
#include "state_dict.h"

namespace {

void Put16(std::string* out, uint32_t v) {
  out->push_back(static_cast<char>(v & 0xff));
  out->push_back(static_cast<char>((v >> 8) & 0xff));
}
void Put32(std::string* out, uint32_t v) {
  Put16(out, v & 0xffff);
  Put16(out, v >> 16);
}

// A stored (method 0) zip of these entries: local headers, data, central directory, end
// record. No CRC: the reader does not check it (torch.save's entries are used in place).
std::string StoredZip(const std::vector<std::pair<std::string, std::string>>& entries) {
  std::string out, central;
  for (const auto& [name, bytes] : entries) {
    const auto offset = static_cast<uint32_t>(out.size());
    Put32(&out, 0x04034b50);
    Put16(&out, 20);  // version needed
    Put16(&out, 0);   // flags
    Put16(&out, 0);   // method: stored
    Put32(&out, 0);   // time, date
    Put32(&out, 0);   // crc
    Put32(&out, static_cast<uint32_t>(bytes.size()));
    Put32(&out, static_cast<uint32_t>(bytes.size()));
    Put16(&out, static_cast<uint32_t>(name.size()));
    Put16(&out, 0);  // extra
    out += name;
    out += bytes;
    Put32(&central, 0x02014b50);
    Put16(&central, 20);  // version made by
    Put16(&central, 20);  // version needed
    Put16(&central, 0);
    Put16(&central, 0);
    Put32(&central, 0);
    Put32(&central, 0);
    Put32(&central, static_cast<uint32_t>(bytes.size()));
    Put32(&central, static_cast<uint32_t>(bytes.size()));
    Put16(&central, static_cast<uint32_t>(name.size()));
    Put16(&central, 0);  // extra
    Put16(&central, 0);  // comment
    Put16(&central, 0);  // disk
    Put16(&central, 0);  // internal attributes
    Put32(&central, 0);  // external attributes
    Put32(&central, offset);
    central += name;
  }
  const auto cd_offset = static_cast<uint32_t>(out.size());
  out += central;
  Put32(&out, 0x06054b50);
  Put16(&out, 0);
  Put16(&out, 0);
  Put16(&out, static_cast<uint32_t>(entries.size()));
  Put16(&out, static_cast<uint32_t>(entries.size()));
  Put32(&out, static_cast<uint32_t>(central.size()));
  Put32(&out, cd_offset);
  Put16(&out, 0);  // comment
  return out;
}

// Storage sizes in bytes: empty, odd and a few element sizes, the largest 4 KiB.
constexpr size_t kStorageBytes[8] = {0, 1, 3, 8, 64, 256, 1024, 4096};

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace sm4depth;
  std::vector<std::pair<std::string, std::string>> entries;
  entries.emplace_back("archive/data.pkl", std::string(reinterpret_cast<const char*>(data), size));
  for (int k = 0; k < 8; ++k) {
    std::string bytes(kStorageBytes[k], '\0');
    for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = static_cast<char>(i * 37 + k);
    entries.emplace_back("archive/data/" + std::to_string(k), std::move(bytes));
  }
  entries.emplace_back("archive/version", "3\n");
  const std::string zip = StoredZip(entries);
  fuzz::SetInMemoryFile("fuzz.pth", reinterpret_cast<const uint8_t*>(zip.data()), zip.size());

  auto dict = ReadStateDict("fuzz.pth");
  FuzzLog("pickle", dict.status(),
          dict.ok() ? std::to_string(dict->tensors.size()) + " tensors" : "");
  if (!dict.ok()) {
    FUZZ_CHECK(dict.status().code() == absl::StatusCode::kInvalidArgument);
    FUZZ_CHECK(!dict.status().message().empty());
    return 0;
  }
  FUZZ_CHECK(dict->format == WeightsFormat::kTorchZip);
  FUZZ_CHECK(!dict->tensors.empty());
  std::vector<uint8_t> buffer;
  for (const auto& [name, t] : dict->tensors) {
    FUZZ_CHECK(dict->Find(name) != nullptr);
    const int64_t numel = t.numel();
    FUZZ_CHECK(numel >= 0);
    // A zero stride lets a tensor of 2^40 elements view one; copy only what is small.
    const uint64_t bytes = static_cast<uint64_t>(numel) * DTypeSize(t.dtype);
    if (numel == 0 || bytes > (1u << 20)) continue;
    buffer.resize(bytes);
    t.CopyContiguous(buffer.data());
  }
  return 0;
}
