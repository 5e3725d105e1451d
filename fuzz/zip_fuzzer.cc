// The zip reader (core/zip_archive.h): ZipArchive::Open on the input as a whole file, then
// Read of every entry, over an exactly sized heap copy (in_memory_file.cc), so that ASan
// reports any read of the file past either end.
//
// Contracts checked beyond "no crash, no sanitizer report":
// - every entry lies inside the file (data_offset + size <= file size), so the views Read hands
//   out are in bounds: the first and last byte of each are read to prove it to ASan;
// - a stored entry's view has the entry's size, a compressed one is refused by Read;
// - errors are INVALID_ARGUMENT with a message.
#include <cstddef>
#include <cstdint>
#include <string>

#include "fuzz_check.h"
#include "in_memory_file.h"
#include "zip_archive.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace sm4depth;
  auto file = fuzz::OpenInMemoryFile("fuzz.zip", data, size);
  LooksLikeZip(file->view());
  auto archive = ZipArchive::Open(file);
  FuzzLog("zip", archive.status(),
          archive.ok() ? std::to_string(archive->entries().size()) + " entries" : "");
  if (!archive.ok()) {
    FUZZ_CHECK(archive.status().code() == absl::StatusCode::kInvalidArgument);
    FUZZ_CHECK(!archive.status().message().empty());
    return 0;
  }
  volatile uint8_t sink = 0;
  for (const auto& [name, entry] : archive->entries()) {
    FUZZ_CHECK(entry.data_offset <= file->size());
    FUZZ_CHECK(entry.size <= file->size() - entry.data_offset);
    FUZZ_CHECK(archive->Contains(name));
    auto bytes = archive->Read(name);
    if (!bytes.ok()) {
      FUZZ_CHECK(entry.method != 0);
      continue;
    }
    FUZZ_CHECK(bytes->size() == entry.size);
    if (!bytes->empty()) sink = sink + bytes->front() + bytes->back();
  }
  (void)sink;
  return 0;
}
