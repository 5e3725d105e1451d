// MappedFile for the fuzz build: the same class as core/mapped_file.h, but Open(path) copies
// the bytes that SetInMemoryFile gave for the path into a heap allocation of exactly their size.
//
// Why not the real mmap: a mapping is rounded up to a page and is not AddressSanitizer memory,
// so a read a few bytes past the end of a file (the bug class these readers guard against)
// goes unnoticed unless it crosses into an unmapped page. On the heap, ASan reports the first
// byte out of bounds, on either side. The real Open refuses what is not a regular file and
// maps nothing for an empty file (data() == nullptr); the same here for an empty one.
#include "in_memory_file.h"

#include <cstring>
#include <map>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "mapped_file.h"

namespace sm4depth {
namespace {

std::map<std::string, std::vector<uint8_t>>& Files() {
  static auto* files = new std::map<std::string, std::vector<uint8_t>>();
  return *files;
}

}  // namespace

absl::StatusOr<std::shared_ptr<const MappedFile>> MappedFile::Open(const std::string& path) {
  auto it = Files().find(path);
  if (it == Files().end()) {
    return absl::NotFoundError(absl::StrCat("cannot open ", path, ": no such in-memory file"));
  }
  std::shared_ptr<MappedFile> file(new MappedFile());
  file->path_ = path;
  file->size_ = it->second.size();
  if (file->size_ > 0) {
    auto* bytes = new uint8_t[file->size_];
    std::memcpy(bytes, it->second.data(), file->size_);
    file->data_ = bytes;
  }
  return std::shared_ptr<const MappedFile>(std::move(file));
}

MappedFile::~MappedFile() { delete[] data_; }

namespace fuzz {

void SetInMemoryFile(const std::string& path, const uint8_t* data, size_t size) {
  Files()[path].assign(data, data + size);
}

std::shared_ptr<const MappedFile> OpenInMemoryFile(const std::string& path, const uint8_t* data,
                                                   size_t size) {
  SetInMemoryFile(path, data, size);
  return *MappedFile::Open(path);
}

}  // namespace fuzz
}  // namespace sm4depth
